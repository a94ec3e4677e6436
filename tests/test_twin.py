"""The in-process twin (experiments/run/twin.py) against the mesh run, and on its own.

Mesh runs are real world and agent processes over Zenoh on loopback (the launcher opens
its router on a free 127.0.0.1 port, every run has its own key prefix, every wait is
bounded, every child is ended by PID; the tests check the PIDs are gone).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common import codec, keys, recording
from common.config import Crash, load_scenario
from common.edges import unpack_edges
from experiments.cli import main as swarmtrack
from experiments.run.launcher import RunOptions, launch
from experiments.run.recorder import TIMING_KEY, TIMING_KEY_SUFFIX
from experiments.run.twin import TwinUnsupported, run_in_process

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"
TIMING = ("wall_s", "steps_per_s", "launch_s", "killed", "restarted", "cpu")


def scenario(**overrides):
    values = dict(agents=3, targets=2, steps=40, seed=13)
    values.update(overrides)
    return load_scenario(SMALL).with_overrides(**values)


def options(tmp: Path, name: str, sc, **kw) -> RunOptions:
    run = f"t-{name}-{uuid.uuid4().hex[:8]}"
    return RunOptions(scenario=sc, run=run, out_dir=tmp / run, progress=False, plots=False, **kw)


def mesh(tmp: Path, name: str, sc) -> tuple[dict, Path]:
    opts = options(tmp, name, sc)
    summary = launch(opts)
    for who, pid in json.loads((opts.out_dir / "logs" / "pids.json").read_text()).items():
        assert not Path(f"/proc/{pid}").exists(), f"{who} (pid {pid}) still running"
    return summary, opts.out_dir


def twin(tmp: Path, name: str, sc, **kw) -> tuple[dict, Path]:
    opts = options(tmp, name, sc, **kw)
    return run_in_process(opts), opts.out_dir


def without_timing(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMING}


def payloads(out: Path) -> Counter:
    """Every recorded (key without the run prefix, payload) but the timing record."""
    prefix = keys.run_prefix(out.name)
    return Counter((key.removeprefix(prefix), p) for _, key, p in recording.iter_records(out / "recording.bin")
                   if not key.endswith(TIMING_KEY_SUFFIX))


def arrays(path: Path) -> dict:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def assert_same_run(a: Path, b: Path) -> None:
    """Two run folders hold the same run: metrics, summary (timing aside), maps, links, cost
    terms, and every recorded payload."""
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["map_digests"] == sb["map_digests"]
    assert without_timing(sa) == without_timing(sb)
    assert (a / "links.json").read_bytes() == (b / "links.json").read_bytes()
    for name in ["final_maps.npz", *sorted(p.name for p in a.glob("cost_terms_*.npz"))]:
        x, y = arrays(a / name), arrays(b / name)
        assert x.keys() == y.keys(), name
        for k in x:
            assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), (name, k)
    assert sorted(p.name for p in a.glob("cost_terms_*.npz")) == sorted(p.name for p in b.glob("cost_terms_*.npz"))
    assert payloads(a) == payloads(b)


@pytest.mark.processes
@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_the_twin_equals_the_mesh_run(tmp_path, loss):
    sc = scenario(loss=loss)
    summary, out_mesh = mesh(tmp_path, f"mesh{loss}", sc)
    twin_summary, out_twin = twin(tmp_path, f"twin{loss}", sc)
    assert summary["exact"] and twin_summary["exact"]
    m = summary["messages"]
    if loss:
        # sharing matters here: lost shares leave the maps apart
        assert m["dropped"] > 0 and m["delivered"] > 0
        assert len(set(summary["map_digests"].values())) > 1
    else:
        assert m["dropped"] == 0 and len(set(summary["map_digests"].values())) == 1
    assert_same_run(out_mesh, out_twin)


@pytest.mark.processes
def test_the_twin_equals_a_loaded_twelve_agent_mesh_run(tmp_path):
    sc = scenario(agents=12, steps=25, seed=5)
    # two busy loops keep both cores saturated for the whole mesh run
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        summary, out_mesh = mesh(tmp_path, "mesh12", sc)
    finally:
        for hog in hogs:
            os.kill(hog.pid, signal.SIGKILL)
            hog.wait()
    assert summary["exact"] is True, summary["inexact_reasons"]
    assert len(summary["map_digests"]) == 12
    _, out_twin = twin(tmp_path, "twin12", sc)
    assert_same_run(out_mesh, out_twin)


def test_the_twin_is_reproducible_seeded_and_decodable(tmp_path):
    sc = scenario(steps=20, loss=0.3)
    first, out_a = twin(tmp_path, "a", sc)
    _, out_b = twin(tmp_path, "b", sc)
    other, out_c = twin(tmp_path, "c", scenario(steps=20, loss=0.3, seed=14))
    assert_same_run(out_a, out_b)
    assert (out_a / "metrics.csv").read_bytes() != (out_c / "metrics.csv").read_bytes()
    assert first["map_digests"] != other["map_digests"]
    # the same receive times too: the twin's recording is a function of the seed
    assert [(t, p) for t, k, p in recording.iter_records(out_a / "recording.bin") if not k.endswith(TIMING_KEY_SUFFIX)] \
        == [(t, p) for t, k, p in recording.iter_records(out_b / "recording.bin") if not k.endswith(TIMING_KEY_SUFFIX)]
    kinds = Counter()
    timing = None
    for _, key, payload in recording.iter_records(out_a / "recording.bin"):
        if key == TIMING_KEY:  # the launcher's own record, outside the run's key space
            timing = codec.unpack_json_like(payload)
            continue
        assert keys.run_of(key) == out_a.name
        if keys.kind_of_key(key) == "edges":  # each node's (empty) edge counters after the last step
            assert unpack_edges(payload, keys.node_of_edges(key)).edges == {}
            kinds["edges"] += 1
            continue
        kinds[codec.kind_of(codec.decode(payload))] += 1
    assert kinds == {"sense": 60, "share": 60, "cmd": 60, "truth": 20, "edges": 4}
    assert timing["in_process"] is True and timing["realtime"] is False and timing["wall_s"] > 0
    assert first["recording_undecodable"] == 0 and first["exact"] is True
    assert first["messages"]["dropped"] > 0


def test_the_twin_refuses_what_needs_processes(tmp_path):
    sc = scenario(steps=20)
    with pytest.raises(TwinUnsupported, match="lockstep only"):
        twin(tmp_path, "rt", sc, realtime=True)
    crashing = dataclasses.replace(sc, crashes=(Crash(agent="uav_1", step=5),))
    with pytest.raises(TwinUnsupported, match=r"crashes.*uav_1 at step 5"):
        twin(tmp_path, "crash", crashing)
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_swarmtrack_run_in_process(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["run", "--in-process", "--scenario", str(SMALL), "--agents", "2", "--steps", "8", "--loss", "0.5",
            "--seed", "3", "--out", str(out), "--no-plots", "--no-progress", "--strict"]
    assert swarmtrack(args) == 0
    printed = json.loads(capsys.readouterr().out.splitlines()[0])
    assert printed["agents"] == 2 and printed["steps"] == 8 and printed["loss"] == 0.5 and printed["exact"]
    assert printed["seed"] == 3
    assert not list(out.glob("*.png"))
    assert swarmtrack(args) == 2  # a finished run is kept
    assert swarmtrack([*args, "--overwrite", "--seed", "4"]) == 0
    assert json.loads((out / "summary.json").read_text())["seed"] == 4
    assert swarmtrack(["run", "--in-process", "--realtime", "--scenario", str(SMALL), "--out",
                       str(tmp_path / "rt"), "--no-plots", "--no-progress"]) == 2
    assert "lockstep only" in capsys.readouterr().err
    assert not (tmp_path / "rt").exists()
