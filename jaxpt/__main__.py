"""``python -m jaxpt``: the command line (see :mod:`jaxpt.cli`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
