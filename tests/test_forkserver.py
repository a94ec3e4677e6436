"""``experiments.run.forkserver``: pre-imported children that are still processes of their own.

Each test starts its own server (never in the test process's own tree of sessions: the server
opens no Zenoh session, and neither does this file before forking); every wait is bounded and
whatever a test started is ended by PID.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import pytest
from conftest import pid_gone, wait_for

from common.lifecycle import PARENT_PID_ENV
from experiments.run.forkserver import ForkServer, ForkServerError

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork server: Linux only")

# a stand-in node: says its pid, parent, whether numpy was imported before its own code ran and
# what the server's warm-up hook left in its module, then waits for its stop event as the nodes do and writes argv[1] when it is set
NODE = """
import json, os, sys
preimported = "numpy" in sys.modules
import common.lifecycle as lc
stop = lc.stop_event(True)
print(json.dumps({"pid": os.getpid(), "ppid": os.getppid(), "preimported": preimported,
                  "parent_env": os.environ.get(lc.PARENT_PID_ENV), "extra": os.environ.get("H9_EXTRA"),
                  "set": stop.is_set(), "argv": sys.argv[1:],
                  "warmed": getattr(sys.modules.get("fswarm_" + __file__.rsplit("_", 1)[1][:-3]), "WARMED", None)}),
      flush=True)
stop.wait(60)
# written whole, then renamed: a test that sees the file sees what it says
open(sys.argv[1] + ".part", "w").write("stopped" if stop.is_set() else "timed out")
os.replace(sys.argv[1] + ".part", sys.argv[1])
"""


def _said(log: Path) -> dict:
    assert wait_for(lambda: log.exists() and log.read_text().strip().startswith("{"), 30), log.read_text()
    return json.loads(log.read_text().splitlines()[0])


@pytest.fixture
def node_module(tmp_path, monkeypatch):
    """A module ``fsnode_<tag>`` (the stand-in node) and ``fswarm_<tag>`` (a warm-up hook),
    importable by the server and its children."""
    tag = uuid.uuid4().hex[:8]
    name = f"fsnode_{tag}"
    (tmp_path / f"{name}.py").write_text(NODE)
    # a warm-up hook: what it computes in the server, every child has without computing it
    (tmp_path / f"fswarm_{tag}.py").write_text("WARMED = None\ndef warm(arg):\n    global WARMED\n    WARMED = arg\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]),
               OPENBLAS_NUM_THREADS="1", **{PARENT_PID_ENV: str(os.getpid())})
    return name, env


@pytest.mark.processes
def test_children_are_processes_of_their_own_ended_by_pid(tmp_path, node_module):
    name, env = node_module
    warm = name.replace("fsnode_", "fswarm_")
    server = ForkServer(["numpy"], env, tmp_path / "server.log", calls=[(f"{warm}:warm", "cached once")])
    try:
        assert server.info["threads"] == 1
        kids = [server.spawn(name, [str(tmp_path / f"stopped{i}")], tmp_path / f"n{i}.log", dict(env, H9_EXTRA=str(i)))
                for i in range(3)]
        said = [_said(tmp_path / f"n{i}.log") for i in range(3)]
        pids = {s["pid"] for s in said}
        assert pids == {k.pid for k in kids} and len(pids) == 3
        assert os.getpid() not in pids and server.proc.pid not in pids
        for i, s in enumerate(said):
            assert s["ppid"] == server.proc.pid and s["parent_env"] == str(server.proc.pid)
            assert s["preimported"] is True and s["set"] is False
            assert s["extra"] == str(i) and s["argv"] == [str(tmp_path / f"stopped{i}")]
            assert s["warmed"] == "cached once"
        assert kids[0].args[1:3] == ["-m", name]
        # one ended by its PID, the others still running
        kids[0].send_signal(signal.SIGTERM)
        assert kids[0].wait(timeout=20) == 0
        assert (tmp_path / "stopped0").read_text() == "stopped"
        assert kids[1].poll() is None and kids[2].poll() is None
        kids[1].kill()
        assert kids[1].wait(timeout=20) == -signal.SIGKILL
        with pytest.raises(subprocess.TimeoutExpired):
            kids[2].wait(timeout=0.1)
    finally:
        server.close()
    # closing the server ends what is left
    assert wait_for(lambda: pid_gone(kids[2].pid), 15)
    assert (tmp_path / "stopped2").read_text() == "stopped"
    assert server.proc.returncode == 0


def _comm(pid: int) -> str:
    return Path(f"/proc/{pid}/comm").read_text().rstrip("\n")


@pytest.mark.processes
def test_each_child_and_the_server_have_their_own_name_in_ps(tmp_path, node_module):
    """Not ``python3`` N times: ``ps`` and ``top`` show whose process it is (the kernel keeps 15 bytes)."""
    name, env = node_module
    server = ForkServer([], env, tmp_path / "server.log")
    try:
        named = server.spawn(name, [str(tmp_path / "s0")], tmp_path / "n0.log", env, name="st-uav_3")
        long = server.spawn(name, [str(tmp_path / "s1")], tmp_path / "n1.log", env, name="st-sim_uav_123456")
        default = server.spawn(name, [str(tmp_path / "s2")], tmp_path / "n2.log", env)
        for i in range(3):
            _said(tmp_path / f"n{i}.log")
        assert _comm(named.pid) == "st-uav_3"
        assert _comm(long.pid) == "st-sim_uav_1234"
        assert _comm(default.pid) == name[:15]
        assert _comm(server.proc.pid) == "st-forkserver"
        for kid in (named, long, default):
            kid.terminate()
            assert kid.wait(timeout=20) == 0
    finally:
        server.close()


@pytest.mark.processes
def test_a_childs_exit_code_and_a_bad_module_are_reported(tmp_path, node_module):
    _, env = node_module
    server = ForkServer([], env, tmp_path / "server.log")
    try:
        assert server.spawn("json.tool", ["--no-such-flag"], tmp_path / "a.log", env).wait(timeout=20) == 2
        assert "unrecognized arguments" in (tmp_path / "a.log").read_text()
        assert server.spawn("no_such_module_h9", [], tmp_path / "b.log", env).wait(timeout=20) == 1
        assert "No module named" in (tmp_path / "b.log").read_text()
    finally:
        server.close()


@pytest.mark.processes
def test_an_exit_event_is_set_by_each_childs_exit_and_by_the_servers_end(tmp_path, node_module):
    """The launcher's run loop waits on this event instead of polling its children."""
    name, env = node_module
    server = ForkServer([], env, tmp_path / "server.log")
    woke = threading.Event()
    try:
        server.wake_on_exit(woke)
        kid = server.spawn(name, [str(tmp_path / "stopped")], tmp_path / "node.log", env)
        _said(tmp_path / "node.log")
        assert not woke.wait(0.5) and kid.poll() is None  # a live child sets nothing
        kid.kill()
        assert woke.wait(20) and kid.wait(timeout=20) == -signal.SIGKILL
        woke.clear()
    finally:
        server.close()
    assert woke.is_set()  # the server is gone: whatever a waiter polls next may have changed
    late = threading.Event()
    server.wake_on_exit(late)
    assert late.is_set()


@pytest.mark.processes
def test_a_server_that_cannot_import_its_preload_fails_to_start(tmp_path, node_module):
    _, env = node_module
    with pytest.raises(ForkServerError, match="did not start"):
        ForkServer(["no_such_module_h9"], env, tmp_path / "server.log", start_timeout_s=30)
    assert "No module named" in (tmp_path / "server.log").read_text()


@pytest.mark.processes
def test_a_server_started_without_waiting_is_ready_when_asked_or_at_the_first_spawn(tmp_path, node_module):
    """The launcher opens its router while the server imports (``wait=False``)."""
    name, env = node_module
    server = ForkServer(["numpy"], env, tmp_path / "server.log", wait=False)
    try:
        assert server.info == {}  # not waited for yet
        kid = server.spawn(name, [str(tmp_path / "stopped")], tmp_path / "node.log", env)  # waits for ready
        assert server.info["ready"] and _said(tmp_path / "node.log")["preimported"] is True
        assert server.wait_ready() == server.info
        kid.terminate()
        assert kid.wait(timeout=20) == 0
    finally:
        server.close()
    bad = ForkServer(["no_such_module_h9"], env, tmp_path / "bad.log", start_timeout_s=30, wait=False)
    with pytest.raises(ForkServerError, match="did not start"):
        bad.wait_ready()


# the launcher: starts a server and one child through it, says both PIDs, then sleeps until killed
LAUNCHER = """
import json, os, sys, time
from pathlib import Path
from experiments.run.forkserver import ForkServer
env = dict(os.environ, SWARMTRACK_PARENT_PID=str(os.getpid()))
server = ForkServer(["numpy"], env, Path(sys.argv[2]) / "server.log")
kid = server.spawn(sys.argv[1], [str(Path(sys.argv[2]) / "stopped")], Path(sys.argv[2]) / "node.log", env)
print(json.dumps({"server": server.proc.pid, "node": kid.pid}), flush=True)
time.sleep(120)
"""


@pytest.mark.processes
@pytest.mark.parametrize("victim", ["launcher", "server"])
def test_children_stop_when_the_launcher_or_the_server_is_killed_outright(tmp_path, node_module, victim):
    name, env = node_module
    env = {k: v for k, v in env.items() if k != PARENT_PID_ENV}
    launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER, name, str(tmp_path)], stdout=subprocess.PIPE,
                                text=True, env=env)
    pids = {}
    try:
        pids = json.loads(launcher.stdout.readline())
        said = _said(tmp_path / "node.log")
        assert said["pid"] == pids["node"] and said["ppid"] == pids["server"]
        os.kill(pids[victim] if victim == "server" else launcher.pid, signal.SIGKILL)
        assert wait_for(lambda: (tmp_path / "stopped").exists(), 20), "the node did not notice"
        assert (tmp_path / "stopped").read_text() == "stopped"
        assert wait_for(lambda: pid_gone(pids["node"]), 15)
        assert wait_for(lambda: pid_gone(pids["server"]), 15)
    finally:
        for pid in (*pids.values(), launcher.pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        launcher.wait()
