"""``python -m agent``: one UAV's agent process."""

import sys

from agent.node import main

if __name__ == "__main__":
    sys.exit(main())
