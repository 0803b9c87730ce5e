"""``python -m jaxpt``: the command line (see :mod:`jaxpt.cli.main`)."""

import sys

from .cli.main import main

if __name__ == "__main__":
    sys.exit(main())
