"""Shared test fixtures: processes a test starts in the background, ended by PID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

import pytest

from common.session import MeshConfig, open_session

# a recording this large holds several steps of a small run: the run is under way
STARTED_BYTES = 20000

# A shell's background job (``pytest &`` in a script) starts with SIGINT ignored, and an ignored
# signal stays ignored across exec: the processes of the Ctrl-C tests would never see theirs.
# A handled one is reset to the default at exec, so every child starts as from a terminal.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def _processes_are_marked(request, monkeypatch):
    """A test that starts an OS process must be marked ``processes`` (or ``install``), so that
    ``-m 'not processes'`` really is the quick part: elsewhere starting one fails the test."""
    if request.node.get_closest_marker("processes") or request.node.get_closest_marker("install"):
        yield
        return
    real_init = subprocess.Popen.__init__

    def refused(self, args, *a, **kw):
        raise AssertionError(f"{request.node.nodeid} starts a process ({args!r}): mark it processes")

    monkeypatch.setattr(subprocess.Popen, "__init__", refused)
    yield
    monkeypatch.setattr(subprocess.Popen, "__init__", real_init)


class Processes:
    """What a test started: its ``swarmtrack`` commands and the PIDs of their children."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self.pids: dict[str, int] = {}

    def swarmtrack(self, *args: str, **popen: object) -> subprocess.Popen:
        """``python -m experiments ARGS`` in the background (stdin closed)."""
        proc = subprocess.Popen([sys.executable, "-m", "experiments", *args], stdin=subprocess.DEVNULL, **popen)
        self.procs.append(proc)
        return proc

    def wait_started(self, proc: subprocess.Popen, recordings: Callable[[], Iterable[Path]],
                     timeout_s: float = 60.0, ready: Callable[[], bool] = lambda: True) -> None:
        """Until one of ``recordings()`` holds ``STARTED_BYTES`` and ``ready()``; fails if
        ``proc`` ends first or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while not (ready() and any(p.exists() and p.stat().st_size >= STARTED_BYTES for p in recordings())):
            assert time.monotonic() < deadline and proc.poll() is None, "the run did not start"
            time.sleep(0.1)

    def children_of(self, run_dirs: Iterable[Path]) -> dict[str, int]:
        """The PIDs in each run folder's ``logs/pids.json``, as ``"<folder>/<name>"``; kept for the end."""
        found = {}
        for d in run_dirs:
            f = d / "logs" / "pids.json"
            if f.exists():
                found.update({f"{d.name}/{k}": v for k, v in json.loads(f.read_text()).items()})
        self.pids.update(found)
        return found

    def end(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        for pid in self.pids.values():
            if Path(f"/proc/{pid}").exists():
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def processes():
    """Start background processes through this; whatever is still running when the test ends
    (its commands, and the children whose PIDs it read) is killed by PID."""
    procs = Processes()
    try:
        yield procs
    finally:
        procs.end()


def run_world_and_agent(python: str | Path, common: list[str], endpoint: str, linger_s: float,
                        agent_timeout_s: float, cwd: Path | None = None
                        ) -> tuple[subprocess.Popen, str, subprocess.Popen, str]:
    """A world and one agent (``uav_0``) started by hand with ``python``, as a user would,
    over a router this process opens on ``endpoint``: both ended (by PID) when this returns.
    Returns ``(world, world_log, agent, agent_log)``; nobody sends SIGTERM: the agent ends
    by itself about ``linger_s`` after the run's final step."""
    with open_session(MeshConfig(mode="router", listen=(endpoint,))):
        agent = subprocess.Popen([str(python), "-m", "agent", "--id", "uav_0", "--linger-s", str(linger_s), *common],
                                 cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        world = subprocess.Popen([str(python), "-m", "world", *common], cwd=cwd, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True)
        try:
            world_log, _ = world.communicate(timeout=60)
            agent_log, _ = agent.communicate(timeout=agent_timeout_s)
        finally:
            for proc in (agent, world):
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    return world, world_log, agent, agent_log


def slowdown(window_s: float = 0.2) -> float:
    """How much slower than when idle this machine runs a process now (>= 1): the larger of
    the run queue per core (1-minute load average) and, measured over ``window_s``, the wall
    time a busy loop takes per second of CPU it gets (2 where another job shares its core).
    Realtime tests scale their leads and timeouts by it, so that a busy machine gives them
    the margins an idle one does."""
    wall0, cpu0 = time.perf_counter(), time.thread_time()
    while time.perf_counter() - wall0 < window_s:
        pass
    share = (time.thread_time() - cpu0) / (time.perf_counter() - wall0)
    queued = os.getloadavg()[0] / (os.cpu_count() or 1)
    return max(1.0, queued, 1.0 / max(share, 0.05))


def wait_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``predicate`` every 50 ms until it holds (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def pid_gone(pid: int) -> bool:
    """Ended (no such process, or a zombie nobody has reaped yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True
