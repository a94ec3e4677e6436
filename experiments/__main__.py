"""``python -m experiments``: the same CLI as ``swarmtrack``."""

import sys

from experiments.cli import main

if __name__ == "__main__":
    sys.exit(main())
