"""``python -m world``: the world process."""

import sys

from world.node import main

if __name__ == "__main__":
    sys.exit(main())
