"""`python -m vfo_rt.cli`: the same as the `vfo-rt` console script."""

import sys

from vfo_rt.cli import main

sys.exit(main())
