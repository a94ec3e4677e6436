"""How a node process stops: signals and, when asked, the end of the process that started it.

A run's launcher starts the world and the agents in sessions of their own (so that a
terminal's Ctrl-C reaches the launcher, which then ends them by PID). If the launcher
itself is killed outright (SIGKILL, a crash), nobody ends them: with ``--exit-with-parent``
a node notices that it was re-parented and stops as on SIGTERM. Off by default: a node
started by hand or by a service manager keeps running whatever happens to its starter.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading

log = logging.getLogger("swarmtrack.lifecycle")

PARENT_POLL_S = 0.5


def add_lifecycle_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--exit-with-parent``."""
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this one ends (the launcher passes it)")


def stop_event(exit_with_parent: bool) -> threading.Event:
    """An event set by SIGTERM and SIGINT and, with ``exit_with_parent``, when this process's
    parent ends (polled every ``PARENT_POLL_S`` on a daemon thread). Call from the main thread."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if exit_with_parent:
        parent = os.getppid()

        def watch() -> None:
            while not stop.wait(PARENT_POLL_S):
                if os.getppid() != parent:
                    log.warning("parent process %d ended: stopping", parent)
                    stop.set()

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return stop
