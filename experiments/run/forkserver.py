"""A pre-imported fork server: N node processes without paying their imports N times.

``python -m experiments.run.forkserver --preload agent.node --preload world.node`` imports the
named modules once (numpy, scipy's parts, msgspec, zenoh's Python module, the cores), opens
NO Zenoh session (docs/zenoh.md: never fork after a session is open; importing ``zenoh`` and
building a ``zenoh.Config`` start no runtime and no thread, checked at start-up: the server
refuses to fork with more than one thread), freezes the garbage collector's view of what it
imported (``gc.freeze``: the children's collections then never write to those shared pages),
and then forks one child per request. Each child is its own process with its own PID and its
own session (``os.setsid``, as ``start_new_session`` does for the launcher's other children),
stdin from ``/dev/null``, stdout and stderr to its log, its environment as requested, and runs
``runpy.run_module(module, run_name="__main__")`` with ``sys.argv`` as ``python -m module
ARGS`` would: the same code path and arguments as a spawned process, only the imports are
already done (and, with ``--call MODULE:FUNCTION ARG``, whatever per-process caches that
function fills, e.g. ``agent.node.warm_up``: the same for every child, so computed once). A
fork costs a small part of the imports it saves (docs/benchmarks.md).

Protocol (JSON lines; requests on the server's stdin, replies and events on its stdout):

- ``{"id": n, "module": "agent", "args": [...], "log": PATH, "env": {...}, "name": "st-uav_3"}`` ->
  ``{"id": n, "pid": PID}`` or ``{"id": n, "error": "..."}``;
- whenever a child ends: ``{"exit": PID, "code": C}`` (``C`` as ``Popen.returncode``:
  negative for a signal).

The server is single-threaded: one ``select`` on its stdin and the SIGCHLD wake-up pipe, no
polling. Lifetimes: the server takes ``PR_SET_PDEATHSIG`` (SIGTERM) relative to its starter
and checks ``SWARMTRACK_PARENT_PID`` once (``common.lifecycle``); when its stdin closes (the
launcher ended, or died: the kernel closes the pipe) or it gets SIGTERM, it sends SIGTERM to
every live child, waits ``STOP_GRACE_S`` for them, SIGKILLs the rest and exits. Each child gets
``SWARMTRACK_PARENT_PID`` set to the server's PID, so a node started with
``--exit-with-parent`` takes its parent-death signal relative to the server: the launcher dies
-> the server ends -> its children end, even if the server itself is SIGKILLed.

Client: :class:`ForkServer` (used by ``experiments.run.launcher``) and :class:`ForkedProcess`, a
``subprocess.Popen``-like handle (``pid``, ``args``, ``poll``, ``wait``, ``send_signal``,
``terminate``, ``kill``, ``returncode``) so the launcher ends each child by its PID as before.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.lifecycle import PARENT_PID_ENV, parent_death_signal, set_process_name

STOP_GRACE_S = 5.0
READY = "ready"
SERVER_NAME = "st-forkserver"  # its name in ps (each child is named by its request)


# ------------------------------------------------------------------ server side

def _child(module: str, args: list[str], log: str, env: dict[str, str], close_fds: list[int], name: str) -> None:
    """In the forked child: become a fresh node process named ``name`` and run ``module`` as
    ``__main__``; never returns."""
    code = 1
    try:
        os.setsid()
        set_process_name(name)
        for sig in (signal.SIGCHLD, signal.SIGTERM, signal.SIGINT, signal.SIGPIPE):
            signal.signal(sig, signal.SIG_DFL)
        signal.set_wakeup_fd(-1)
        signal.pthread_sigmask(signal.SIG_SETMASK, set())
        null = os.open(os.devnull, os.O_RDONLY)
        out = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(null, 0)
        os.dup2(out, 1)
        os.dup2(out, 2)
        for fd in {null, out, *close_fds} - {0, 1, 2}:
            os.close(fd)
        os.environ.clear()
        os.environ.update(env)
        gc.enable()
        import runpy

        sys.argv = [module, *args]
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as exc:
            c = exc.code
            code = c if isinstance(c, int) else (0 if c is None else 1)
            if c is not None and not isinstance(c, int):
                print(c, file=sys.stderr)
    except BaseException:  # noqa: BLE001 - a child must never return into the server's loop
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
            import logging

            logging.shutdown()
        finally:
            os._exit(code)


class _Server:
    def __init__(self, out_fd: int):
        self.out_fd = out_fd
        self.children: set[int] = set()
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_w, False)
        os.set_blocking(self.wake_r, False)
        signal.set_wakeup_fd(self.wake_w, warn_on_full_buffer=False)
        self.stopping = False
        signal.signal(signal.SIGCHLD, lambda *_: None)  # only to write the wake-up pipe
        signal.signal(signal.SIGTERM, self._on_term)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the launcher's to handle

    def _on_term(self, *_: object) -> None:
        self.stopping = True

    def say(self, obj: dict) -> None:
        data = (json.dumps(obj) + "\n").encode()
        try:
            while data:
                data = data[os.write(self.out_fd, data):]
        except OSError:  # the launcher is gone: nobody to serve
            self.stopping = True

    def reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            self.children.discard(pid)
            self.say({"exit": pid, "code": os.waitstatus_to_exitcode(status)})

    def spawn(self, req: dict) -> None:
        rid = req.get("id")
        try:
            module, args, log, env = req["module"], list(req["args"]), str(req["log"]), dict(req["env"])
            name = str(req.get("name") or module)
        except (KeyError, TypeError, ValueError) as exc:
            self.say({"id": rid, "error": f"bad request: {exc!r}"})
            return
        if threading.active_count() != 1:  # a fork with other threads copies their locks mid-use
            self.say({"id": rid, "error": f"the fork server has {threading.active_count()} threads: refusing to fork"})
            return
        env[PARENT_PID_ENV] = str(os.getpid())
        try:
            pid = os.fork()
        except OSError as exc:  # e.g. EAGAIN: out of processes or memory
            self.say({"id": rid, "error": f"fork failed: {exc}"})
            return
        if pid == 0:
            _child(module, args, log, env, [self.out_fd, self.wake_r, self.wake_w], name)
        self.children.add(pid)
        self.say({"id": rid, "pid": pid})

    def serve(self, in_fd: int) -> int:
        buf = b""
        while not self.stopping:
            try:
                ready, _, _ = select.select([in_fd, self.wake_r], [], [])
            except InterruptedError:
                continue
            if self.wake_r in ready:
                try:
                    os.read(self.wake_r, 4096)
                except BlockingIOError:
                    pass
                self.reap()
            if in_fd in ready:
                chunk = os.read(in_fd, 65536)
                if not chunk:  # the launcher closed the pipe, or died
                    break
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    if line.strip():
                        try:
                            req = json.loads(line)
                        except ValueError:
                            self.say({"error": f"not JSON: {line[:80]!r}"})
                            continue
                        self.spawn(req if isinstance(req, dict) else {})
        self.end_children()
        return 0

    def end_children(self) -> None:
        for pid in list(self.children):
            _signal(pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        while self.children and time.monotonic() < deadline:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                time.sleep(0.02)  # shutdown only, never on a step's path
                continue
            self.children.discard(pid)
        for pid in list(self.children):
            _signal(pid, signal.SIGKILL)


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def serve(preload: list[str], calls: list[tuple[str, str]] = ()) -> int:
    """The server's main: parent-death signal, imports, the warm-up ``calls`` (``("module:function",
    argument)``: e.g. a node's per-process caches that every child would build alike), one
    ``ready`` line, then the loop."""
    starter = os.environ.get(PARENT_PID_ENV, "")
    parent_death_signal(signal.SIGTERM)
    set_process_name(SERVER_NAME)
    if starter.isdigit() and os.getppid() != int(starter):
        return 0  # the launcher ended before the server was ready
    out_fd = os.dup(1)
    os.dup2(2, 1)  # a stray print of an imported module goes to the server's log, not the protocol
    t0 = time.perf_counter()
    for name in preload:
        importlib.import_module(name)
    for target, arg in calls:
        module, _, function = target.partition(":")
        getattr(importlib.import_module(module), function)(arg)
    gc.collect()
    gc.freeze()
    server = _Server(out_fd)
    server.say({READY: True, "pid": os.getpid(), "import_s": round(time.perf_counter() - t0, 3),
                "threads": threading.active_count()})
    return server.serve(0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.run.forkserver", description=__doc__.split("\n\n")[0],
                                allow_abbrev=False)
    p.add_argument("--preload", action="append", default=[], metavar="MODULE", help="import before forking")
    p.add_argument("--call", action="append", nargs=2, default=[], metavar=("MODULE:FUNCTION", "ARG"),
                   help="call FUNCTION(ARG) of MODULE before forking (warm-up; opens no session)")
    args = p.parse_args(argv)
    return serve(args.preload, [tuple(c) for c in args.call])


# ------------------------------------------------------------------ client side (the launcher's)

class ForkServerError(RuntimeError):
    """The fork server could not start, or refused a request; the message says why."""


class ForkedProcess:
    """A ``subprocess.Popen``-like handle on a child of the fork server (not of this process:
    its exit status comes from the server's ``exit`` event). ``args`` is the equivalent
    command line (``python -m module ARGS``), for a user who starts it again by hand."""

    def __init__(self, server: "ForkServer", pid: int, args: list[str]):
        self._server, self.pid, self.args = server, pid, args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._server._exit_code(self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        code = self._server._wait_exit(self.pid, timeout)
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        self.returncode = code
        return code

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:  # not reported ended: the PID is still this child's
            _signal(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkServer:
    """Start the server (``python -m experiments.run.forkserver``) and ask it for children.

    Start it before this process opens a Zenoh session? Not needed: the server is a new
    program (fork + exec); what matters is that the SERVER never opens one. ``env`` is the
    server's environment (set the BLAS and Zenoh thread variables there: numpy reads them at
    import). With ``wait=False`` the constructor returns as soon as the server is started, so
    that the caller can do its own start-up (open its session, import what it needs later)
    while the server imports; :meth:`wait_ready` then waits for it (``spawn`` does too).
    ``spawn`` blocks until the server names the child's PID. ``close`` closes the server's
    stdin (it ends whatever children are left, see the module docstring) and waits.
    """

    def __init__(self, preload: list[str], env: dict[str, str], log_path: Path, start_timeout_s: float = 60.0,
                 calls: list[tuple[str, str]] = (), wait: bool = True):
        log = open(log_path, "wb")
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "experiments.run.forkserver", *(f"--preload={m}" for m in preload),
                 *(a for target, arg in calls for a in ("--call", target, arg))],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env, start_new_session=True)
        finally:
            log.close()
        self._cond = threading.Condition()
        self._replies: dict[int, dict] = {}
        self._exits: dict[int, int] = {}
        self._next = 0
        self._write_lock = threading.Lock()
        self._closed = False
        self._ready: dict | None = None
        self._exit_events: list[threading.Event] = []
        self._log_path, self._start_timeout_s = log_path, start_timeout_s
        self.info: dict = {}
        self._reader = threading.Thread(target=self._read, name="forkserver-reader", daemon=True)
        self._reader.start()
        if wait:
            self.wait_ready()

    def wait_ready(self) -> dict:
        """Wait until the server has imported its modules (at most the start timeout from now);
        its ``ready`` line (``pid``, ``import_s``, ``threads``). Raises ForkServerError (the
        server closed) if it does not get there."""
        with self._cond:
            self._cond.wait_for(lambda: self._ready is not None or self._closed, timeout=self._start_timeout_s)
            ready = self._ready
        if ready is None:
            self.close()
            raise ForkServerError(f"the fork server did not start (log {self._log_path})")
        self.info = ready
        return ready

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self._cond:
                if READY in msg:
                    self._ready = msg
                elif "exit" in msg:
                    self._exits[int(msg["exit"])] = int(msg["code"])
                    for event in self._exit_events:
                        event.set()
                elif "id" in msg:
                    self._replies[msg["id"]] = msg
                self._cond.notify_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
            for event in self._exit_events:  # every child's exit code may now be "unknown"
                event.set()

    def wake_on_exit(self, event: threading.Event) -> None:
        """Set ``event`` whenever a child's exit is reported, and when the server is gone (so a
        caller can wait on the event instead of polling its children)."""
        with self._cond:
            self._exit_events.append(event)
            if self._closed:
                event.set()

    def spawn(self, module: str, args: list[str], log_path: Path, env: dict[str, str],
              timeout_s: float = 30.0, name: str | None = None) -> ForkedProcess:
        """Fork a child running ``python -m module args``, named ``name`` in ``ps`` (at most
        ``common.lifecycle.PROCESS_NAME_MAX`` bytes are kept; default: the module's name)."""
        if not self.info:
            self.wait_ready()
        with self._cond:
            rid, self._next = self._next, self._next + 1
        req = json.dumps({"id": rid, "module": module, "args": list(args), "log": str(log_path), "env": env,
                          "name": name or module})
        try:
            with self._write_lock:
                self.proc.stdin.write((req + "\n").encode())
                self.proc.stdin.flush()
        except (BrokenPipeError, ValueError) as exc:
            raise ForkServerError(f"the fork server is gone: {exc}") from None
        with self._cond:
            self._cond.wait_for(lambda: rid in self._replies or self._closed, timeout=timeout_s)
            reply = self._replies.pop(rid, None)
        if reply is None:
            raise ForkServerError(f"the fork server did not start {module} within {timeout_s} s")
        if "error" in reply:
            raise ForkServerError(f"the fork server refused to start {module}: {reply['error']}")
        return ForkedProcess(self, int(reply["pid"]), [sys.executable, "-m", module, *args])

    def _exit_code(self, pid: int) -> int | None:
        with self._cond:
            code = self._exits.get(pid)
            if code is None and self._closed and not _alive(pid):
                code = self._exits[pid] = -signal.SIGKILL  # the server died before it could say (unknown)
            return code

    def _wait_exit(self, pid: int, timeout: float | None) -> int | None:
        with self._cond:
            self._cond.wait_for(lambda: pid in self._exits or self._closed, timeout=timeout)
        return self._exit_code(pid)

    def close(self, timeout_s: float = STOP_GRACE_S + 5.0) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=5.0)


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


if __name__ == "__main__":
    sys.exit(main())
