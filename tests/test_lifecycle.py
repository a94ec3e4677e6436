"""``common.lifecycle``: a node started with ``--exit-with-parent`` stops when its parent ends.

Each test builds a small process tree (a parent that starts a stand-in node, which calls
``stop_event(True)`` as the nodes do) so that the test process itself never gets a parent-death
signal or stray handlers; every wait is bounded.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import pid_gone, wait_for

from common.lifecycle import PARENT_PID_ENV, STOP_GRACE_S

# the stand-in node: argv[1] "kernel" or "poll" (prctl made unavailable), argv[2] the file it
# writes once its stop event is set; prints its threads and whether the event was set at once
NODE = """
import json, sys, threading
from pathlib import Path
import common.lifecycle as lc
if sys.argv[1] == "poll":
    lc.parent_death_signal = lambda sig: False
stop = lc.stop_event(True)
print(json.dumps({"threads": sorted(t.name for t in threading.enumerate()), "set": stop.is_set()}), flush=True)
stop.wait(60)
# written whole, then renamed: a test that sees the file sees what it says
Path(sys.argv[2] + ".part").write_text("stopped" if stop.is_set() else "timed out")
Path(sys.argv[2] + ".part").replace(sys.argv[2])
"""

# the parent: starts the node from its main thread, says the node's PID, then sleeps until killed
PARENT = """
import subprocess, sys, time
node = subprocess.Popen([sys.executable, "-c", sys.argv[1], *sys.argv[2:4]], stdout=open(sys.argv[4], "w"))
print(node.pid, flush=True)
time.sleep(120)
"""


@pytest.mark.processes
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("how", ["kernel", "poll"])
def test_a_node_stops_as_on_sigterm_when_its_parent_is_killed(tmp_path, how):
    if how == "kernel" and not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux only")
    ready, stopped = tmp_path / "ready.json", tmp_path / "stopped"
    env = {k: v for k, v in os.environ.items() if k != PARENT_PID_ENV}
    parent = subprocess.Popen([sys.executable, "-c", PARENT, NODE, how, str(stopped), str(ready)],
                              stdout=subprocess.PIPE, text=True, env=env)
    try:
        node_pid = int(parent.stdout.readline())
        assert wait_for(lambda: ready.exists() and ready.read_text().endswith("\n"), 60), "node not ready"
        said = json.loads(ready.read_text())
        assert said["set"] is False
        # the kernel's signal needs no thread; only the fallback polls
        assert ("parent-watch" in said["threads"]) == (how == "poll"), said["threads"]
    finally:
        parent.kill()
        parent.wait()
    assert wait_for(lambda: stopped.exists(), 15), "the node did not notice its parent's end"
    assert stopped.read_text() == "stopped"
    assert wait_for(lambda: pid_gone(node_pid), 15)


@pytest.mark.processes
def test_a_node_whose_starter_ended_before_it_was_ready_stops_at_once(tmp_path):
    # the starter's PID (here one that is not the node's parent: as if the starter had died and
    # the node been re-parented before it called stop_event)
    stopped = tmp_path / "stopped"
    env = dict(os.environ, **{PARENT_PID_ENV: str(os.getppid())})
    out = subprocess.run([sys.executable, "-c", NODE, "kernel", str(stopped)], capture_output=True, text=True,
                         env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["set"] is True
    assert "ended before this one was ready" in out.stderr
    assert stopped.read_text() == "stopped"


@pytest.mark.processes
def test_without_exit_with_parent_nothing_watches_the_parent():
    code = ("import json, threading, common.lifecycle as lc; s = lc.stop_event(False); "
            "print(json.dumps([s.is_set(), [t.name for t in threading.enumerate()]]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env=dict(os.environ, **{PARENT_PID_ENV: "1"}))
    # the signals' own thread, and no parent-watch
    assert json.loads(out.stdout) == [False, ["MainThread", "stop-signals"]]


@pytest.mark.processes
def test_sigterm_sets_the_stop_event():
    code = ("import os, signal, common.lifecycle as lc; s = lc.stop_event(False); "
            "os.kill(os.getpid(), signal.SIGTERM); print(s.wait(10))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "True", out.stderr


@pytest.mark.processes
def test_the_parent_death_signal_is_set_on_linux():
    if not sys.platform.startswith("linux"):
        pytest.skip("Linux only")
    # PR_GET_PDEATHSIG (2) reads back what PR_SET_PDEATHSIG set
    code = ("import ctypes, signal, common.lifecycle as lc; assert lc.parent_death_signal(signal.SIGTERM); "
            "v = ctypes.c_int(); ctypes.CDLL(None).prctl(2, ctypes.byref(v), 0, 0, 0); print(v.value)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == str(int(signal.SIGTERM)), out.stderr


@pytest.mark.processes
def test_a_node_whose_shutdown_hangs_exits_after_the_grace():
    """Asked to stop, a node whose close never returns (here: a long sleep after the stop)
    ends by itself STOP_GRACE_S later, with code 0 and a warning, instead of outliving its run."""
    code = ("import logging, os, signal, time, common.lifecycle as lc; logging.basicConfig(); "
            "s = lc.stop_event(False); os.kill(os.getpid(), signal.SIGTERM); s.wait(10); time.sleep(60)")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    took = time.monotonic() - t0
    assert out.returncode == 0 and "exiting now" in out.stderr, out.stderr
    assert STOP_GRACE_S <= took < STOP_GRACE_S + 20


@pytest.mark.processes
def test_sigterm_from_outside_stops_a_node_with_threads_older_than_its_stop_event():
    """A thread started before ``stop_event`` (OpenBLAS starts its own at the numpy import)
    does not block the stop signals, so the kernel may give SIGTERM to it: the node must still
    stop cleanly (code 0, its event set), not die of the signal's default action (code -15)."""
    code = ("import threading, time, common.lifecycle as lc; "
            "[threading.Thread(target=time.sleep, args=(30,), daemon=True).start() for _ in range(3)]; "
            "s = lc.stop_event(False); print('ready', flush=True); print(s.wait(20), flush=True)")
    node = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert node.stdout.readline().strip() == "ready"
        node.send_signal(signal.SIGTERM)
        out, err = node.communicate(timeout=30)
    finally:
        if node.poll() is None:
            node.kill()
            node.wait(10)
    assert node.returncode == 0 and out.strip() == "True", (node.returncode, out, err)
