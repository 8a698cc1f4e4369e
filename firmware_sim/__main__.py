"""`python -m firmware_sim` = `vfo-sim`."""

import sys

from firmware_sim.cli import main

sys.exit(main())
