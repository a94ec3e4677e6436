"""The launcher's fork server (``RunOptions.fork``): the same run, byte for byte, as with
processes started as new programs; every child its own PID, a child of the server, ended."""

from __future__ import annotations

import json
import sys
import uuid
from pathlib import Path

import pytest

from common.config import load_scenario
from experiments.run.launcher import RunOptions, launch

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork server: Linux only")


def _run(tmp: Path, fork: bool) -> Path:
    sc = load_scenario(SMALL).with_overrides(agents=3, targets=2, steps=25, seed=13)
    run = f"t-fork{int(fork)}-{uuid.uuid4().hex[:8]}"
    out = tmp / run
    launch(RunOptions(scenario=sc, run=run, out_dir=out, progress=False, plots=False, fork=fork))
    return out


def _ppid(log: Path) -> int:
    """The parent a node took its parent-death signal from (its log's lifecycle line)."""
    for line in log.read_text().splitlines():
        if "stops when its parent (pid " in line:
            return int(line.split("stops when its parent (pid ", 1)[1].split(")", 1)[0])
    raise AssertionError(f"no lifecycle line in {log}")


@pytest.mark.processes
def test_a_lockstep_run_through_the_fork_server_is_the_run_without_it(tmp_path):
    forked, spawned = _run(tmp_path, True), _run(tmp_path, False)
    assert (forked / "metrics.csv").read_bytes() == (spawned / "metrics.csv").read_bytes()
    summary = json.loads((forked / "summary.json").read_text())
    assert summary["exact"] is True
    # the launcher's CPU split by thread: Zenoh's pools (numbers dropped), the run loop, Python's threads
    threads = summary["cpu"]["launcher_threads_ms_per_step"]
    assert "loop" in threads and "rx" in threads and min(threads.values()) >= 0, threads
    assert not any(name.rsplit("-", 1)[-1].isdigit() for name in threads), threads
    info = json.loads((forked / "logs" / "launch.json").read_text())
    server = info["forkserver"]["pid"]
    assert "forkserver" not in json.loads((spawned / "logs" / "launch.json").read_text())
    pids = json.loads((forked / "logs" / "pids.json").read_text())
    assert set(pids) == {"uav_0", "uav_1", "uav_2", "world"} and len(set(pids.values())) == 4
    for who, pid in pids.items():
        assert pid != server and _ppid(forked / "logs" / f"{who}.log") == server, who
        assert not Path(f"/proc/{pid}").exists(), f"{who} (pid {pid}) still running"
        # the command line a user would type to start it again by hand
        assert info["commands"][who][1:3] == ["-m", "world" if who == "world" else "agent"]
    assert not Path(f"/proc/{server}").exists()
    assert json.loads((forked / "logs" / "exits.json").read_text()) == dict.fromkeys(pids, 0)


def test_the_launcher_threads_split_is_never_negative():
    from experiments.run.procstats import thread_split

    before = {"1": ("loop", 1.0), "2": ("net", 5.0), "3": ("net", 2.0), "4": ("rx", 3.0)}
    # 2 ended (its use after `before` unknown: left out), 5 appeared (all of it inside the window),
    # 4's id now names a thread of another group (a new thread: all of it counts)
    after = {"1": ("loop", 1.5), "3": ("net", 2.25), "4": ("tx", 0.5), "5": ("net", 0.125)}
    assert thread_split(before, after) == {"loop": 0.5, "net": 0.375, "tx": 0.5}
    assert thread_split(after, before) == {"loop": 0.0, "net": 5.0, "rx": 3.0}
