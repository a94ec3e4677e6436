"""How a node process stops: signals and, when asked, the end of the process that started it.

A run's launcher starts the world and the agents in sessions of their own (so that a
terminal's Ctrl-C reaches the launcher, which then ends them by PID). If the launcher
itself is killed outright (SIGKILL, a crash), nobody ends them: with ``--exit-with-parent``
a node stops as on SIGTERM when its parent ends. Off by default: a node started by hand or
by a service manager keeps running whatever happens to its starter.

How the node learns it: on Linux the kernel sends it SIGTERM when its parent ends
(``prctl(PR_SET_PDEATHSIG, SIGTERM)``: no thread, no wake-ups). Where that call is
unavailable a daemon thread polls ``os.getppid()`` every ``PARENT_POLL_S``. Either way the
parent may have died before the node got there (the node re-parented already): the node
then compares ``os.getppid()`` once with the parent it was started by, which the starter
names in ``PARENT_PID_ENV`` (the launcher does; without it the parent at the call is taken,
and a parent gone before then goes unnoticed).

PR_SET_PDEATHSIG fires when the parent THREAD that forked the node ends, not only the
parent process. The launcher starts every child (and every restarted agent) from the thread
that runs ``experiments.run.launcher.launch`` -- the main thread of a ``swarmtrack run`` process,
also in a sweep, whose worker threads start whole launcher processes, not nodes -- and that
thread ends the children before ``launch`` returns, so no node outlives its starting thread
while the launcher lives. With the launcher's fork server (``experiments.run.forkserver``) a node's
parent is the server, a single-threaded process that the launcher started the same way: the
server takes the parent-death signal relative to the launcher and names itself in
``PARENT_PID_ENV`` for its children, so the chain launcher -> server -> node ends as one.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import sys
import threading

log = logging.getLogger("swarmtrack.lifecycle")

PARENT_POLL_S = 0.5
STOP_GRACE_S = 5.0    # asked to stop, a process still running this much later exits at once
PARENT_PID_ENV = "SWARMTRACK_PARENT_PID"  # set by a starter to its own PID (closes the start-up race)
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
PR_SET_NAME = 15
PROCESS_NAME_MAX = 15  # a task's comm: 16 bytes with the final NUL


def add_lifecycle_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--exit-with-parent``."""
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this one ends (the launcher passes it)")


def _prctl():
    """libc's ``prctl`` with its argument types, or None (not Linux, or no libc)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.restype = ctypes.c_int
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    return prctl


def parent_death_signal(sig: int) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent (thread) ends; False
    where that is unavailable (not Linux, no libc, or the call failed)."""
    prctl = _prctl()
    if prctl is None:
        return False
    if prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0) != 0:
        log.warning("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
        return False
    return True


def set_process_name(name: str) -> bool:
    """Name the calling thread (the main thread: the process) ``name`` in ``ps``, ``top`` and
    ``/proc/PID/comm`` (``prctl(PR_SET_NAME)``; the kernel keeps the first
    :data:`PROCESS_NAME_MAX` bytes); False where that is unavailable."""
    prctl = _prctl()
    if prctl is None:
        return False
    buf = ctypes.create_string_buffer(name.encode()[:PROCESS_NAME_MAX])
    return prctl(PR_SET_NAME, ctypes.cast(buf, ctypes.c_void_p).value, 0, 0, 0) == 0


def _starter_pid() -> int:
    """The PID of the process that started this one: ``PARENT_PID_ENV`` if set to a PID, else
    the current parent."""
    given = os.environ.get(PARENT_PID_ENV, "")
    return int(given) if given.isdigit() and int(given) > 0 else os.getppid()


_STOP_LOCK = threading.Lock()


def _asked_to_stop(stop: threading.Event) -> None:
    """Set ``stop`` and, the first time, start the grace timer: a node finishes its step and
    closes its session, but Zenoh's close can hang when the router went away at the same
    moment (seen: a launcher killed outright, its nodes told at once by the kernel, one of
    them still closing long after, until its link lease ran out). After ``STOP_GRACE_S`` the
    process exits at once (code 0: it was asked to stop) instead of outliving its run."""
    with _STOP_LOCK:
        if stop.is_set():
            return
        stop.set()
    timer = threading.Timer(STOP_GRACE_S, _exit_now)
    timer.daemon = True
    timer.name = "stop-grace"
    timer.start()


def _exit_now() -> None:
    log.warning("still running %.0f s after it was asked to stop (a hung Zenoh close): exiting now", STOP_GRACE_S)
    logging.shutdown()
    os._exit(0)


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _take_stop_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT stop the node even when its main thread is stuck in a call into
    Zenoh: a Python signal handler runs only when the main thread returns to Python (seen: a
    node killed as its router died, blocked in a put and never told). So the two signals are
    blocked in the main thread (threads started later, Zenoh's, inherit the mask) and one
    thread, ``stop-signals``, takes them: it alone unblocks them and waits on the signal
    wake-up pipe (no wake-ups). Python's handlers are installed too, so a signal that the
    kernel gives to a thread started before this call (OpenBLAS starts its threads at the
    numpy import) runs Python's C-level handler, which writes the same pipe, instead of the
    default action (seen: a stand-in started by hand without ``OPENBLAS_NUM_THREADS=1`` died
    on SIGTERM with code 143). Off the main thread, plain handlers only."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda *_: _asked_to_stop(stop))
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)

    def take() -> None:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        while True:
            for number in os.read(read_fd, 64):
                if number in STOP_SIGNALS:
                    log.info("%s: stopping", signal.Signals(number).name)
                    _asked_to_stop(stop)

    threading.Thread(target=take, name="stop-signals", daemon=True).start()


def stop_event(exit_with_parent: bool) -> threading.Event:
    """An event set by SIGTERM and SIGINT (taken by the thread ``stop-signals``: see
    :func:`_take_stop_signals`) and, with ``exit_with_parent``, when this process's parent ends
    (module docstring: the kernel's parent-death signal, or a daemon thread ``parent-watch``
    polling every ``PARENT_POLL_S`` where that is unavailable). Returned already set if the
    parent ended before the call. Call from the main thread of a node process, before any
    other thread starts (it blocks the two signals there, and children it would start later
    would inherit that)."""
    stop = threading.Event()
    _take_stop_signals(stop)
    if not exit_with_parent:
        return stop
    parent = _starter_pid()
    kernel = parent_death_signal(signal.SIGTERM)
    # after the call: a parent that ended before it sent no signal and will send none
    if os.getppid() != parent:
        log.warning("parent process %d ended before this one was ready: stopping", parent)
        _asked_to_stop(stop)
        return stop
    if kernel:
        log.info("stops when its parent (pid %d) ends: PR_SET_PDEATHSIG", parent)
        return stop
    log.info("stops when its parent (pid %d) ends: polled every %.1f s", parent, PARENT_POLL_S)

    def watch() -> None:
        while not stop.wait(PARENT_POLL_S):
            if os.getppid() != parent:
                log.warning("parent process %d ended: stopping", parent)
                _asked_to_stop(stop)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    return stop
