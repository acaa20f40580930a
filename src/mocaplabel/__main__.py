"""``python -m mocaplabel``: the same as the ``mocaplabel`` command."""

import sys

from mocaplabel.cli import main

if __name__ == "__main__":
    sys.exit(main())
