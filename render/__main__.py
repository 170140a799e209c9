"""``python -m render``: see :mod:`render.cli`."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
