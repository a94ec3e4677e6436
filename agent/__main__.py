"""``python -m agent``: one UAV's agent process (``--print-systemd-unit``: its service unit)."""

import sys

from agent.ports.service import print_unit, split_flag

if __name__ == "__main__":
    options = split_flag(sys.argv[1:])
    if options is not None:
        sys.exit(print_unit(options))
    from agent.node import main

    sys.exit(main())
