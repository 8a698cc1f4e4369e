"""`python -m tools.reliability`: the reliability report."""

import sys

from tools.reliability.report import main

if __name__ == "__main__":
    sys.exit(main())
