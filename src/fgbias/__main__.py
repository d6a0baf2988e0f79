"""``python -m fgbias``: the same as the ``fgbias`` command."""

import sys

from fgbias.cli import main

if __name__ == "__main__":
    sys.exit(main())
