"""``python -m tests.netns_router --listen ENDPOINT``: a bare Zenoh router as its own process.

The launcher's router is a session inside the launcher; a test that puts the router on
another "host" (a network namespace) needs it as a process it can start there and end by
PID. It listens on the given endpoints only (scouting off, the project's session defaults),
says ``router listening on ...`` once open, and exits 0 on SIGTERM or SIGINT after closing
its session.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from common.session import MeshConfig, node_exit_code, open_session

READY = "router listening on"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.netns_router", description=__doc__.splitlines()[0])
    p.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    p.add_argument("--lease-ms", type=int, default=None, metavar="MS")
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    def body() -> int:
        mc = MeshConfig(mode="router", listen=tuple(args.listen), lease_ms=args.lease_ms)
        with open_session(mc):
            print(f"{READY} {', '.join(args.listen)}", flush=True)
            # a timed wait: the signal handler runs on the main thread between waits
            while not stop.wait(0.2):
                pass
        print("router closed", flush=True)
        return 0

    return node_exit_code("python -m tests.netns_router", body)


if __name__ == "__main__":
    sys.exit(main())
