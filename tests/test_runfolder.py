"""The run folder: what a run writes (experiments/run/runfolder.py), the README's table of it, and
a run into a folder that holds an earlier run.

One real mesh run (world and agents over Zenoh on a free loopback port, its own key prefix,
every child ended by PID) and a few in-process runs, all of a few steps.
"""

from __future__ import annotations

import json
import re
import uuid
from pathlib import Path

import pytest

from experiments.cli import main as swarmtrack
from experiments.run.runfolder import RUN_FILES, is_run_file

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"
README = Path(__file__).resolve().parents[1] / "README.md"


def run_args(out: Path, *extra: str) -> list[str]:
    return ["run", "--scenario", str(SMALL), "--steps", "4", "--no-progress", "--out", str(out),
            "--run", f"rf-{uuid.uuid4().hex[:8]}", *extra]


def entries(folder: Path) -> set[str]:
    """The folder's top-level names, a folder's with a trailing ``/``."""
    return {p.name + ("/" if p.is_dir() else "") for p in folder.iterdir()}


def readme_table_names() -> list[str]:
    """The file names of the README's run-folder table (first column, in backticks), with
    ``<agent>`` placeholders as ``*``."""
    lines = README.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("`swarmtrack run` writes a run folder"))
    table = []
    for line in lines[start + 1:]:
        if line.startswith("|"):
            table.append(line)
        elif table:
            break
    names = []
    for row in table[2:]:  # after the header and its rule
        first = row.split("|")[1]
        names += [re.sub(r"<[^>]+>", "*", n) for n in re.findall(r"`([^`]+)`", first)]
    return names


@pytest.fixture(scope="module")
def mesh_run(tmp_path_factory) -> Path:
    """A real 2-agent mesh run with every optional output (plots, animation), then replayed."""
    out = tmp_path_factory.mktemp("runfolder") / "run"
    assert swarmtrack(run_args(out, "--agents", "2", "--animate", "2")) == 0
    for who, pid in json.loads((out / "logs" / "pids.json").read_text()).items():
        assert not Path(f"/proc/{pid}").exists(), f"{who} (pid {pid}) still running"
    assert swarmtrack(["replay", str(out)]) == 0
    return out


def test_the_readme_table_lists_exactly_the_declared_run_files():
    names = readme_table_names()
    assert len(names) == len(set(names)), names
    assert sorted(names) == sorted(RUN_FILES)


def test_a_real_run_writes_declared_files_only_and_every_declared_one(mesh_run):
    written = entries(mesh_run)
    assert not [n for n in written if not is_run_file(n)]
    for pattern in RUN_FILES:
        assert any(is_run_file(n) and re.fullmatch(pattern.replace(".", r"\.").replace("*", ".*"), n)
                   for n in written), f"{pattern} is declared but the run wrote none"
    assert {"uav_0.log", "uav_1.log", "world.log"} <= {p.name for p in (mesh_run / "logs").iterdir()}


@pytest.mark.parametrize("finished", [True, False], ids=["overwrite-finished", "rerun-unfinished"])
def test_a_run_removes_the_earlier_runs_files_and_only_those(tmp_path, finished):
    out = tmp_path / "run"
    assert swarmtrack(run_args(out, "--in-process", "--agents", "3", "--animate", "2", "--cost-agent", "uav_2")) == 0
    assert swarmtrack(["replay", str(out)]) == 0
    (out / "logs" / "uav_5.log").write_text("an agent of an earlier, larger team")
    (out / "notes.txt").write_text("mine")
    (out / "mine").mkdir()
    (out / "mine" / "trajectories.png").write_text("my own figure")
    earlier = entries(out)
    assert {"animation.gif", "summary_replay.json", "metrics_replay.csv", "cost_terms_uav_2.npz"} <= earlier
    if finished:
        assert swarmtrack(run_args(out, "--in-process", "--agents", "2", "--no-plots")) == 2  # refused
        assert entries(out) == earlier
        again = ("--overwrite",)
    else:
        (out / "summary.json").unlink()  # an interrupted run: no summary, other files left
        again = ()
    assert swarmtrack(run_args(out, "--in-process", "--agents", "2", "--no-plots", *again)) == 0
    assert entries(out) == {"scenario.toml", "recording.bin", "summary.json", "metrics.csv", "final_maps.npz",
                            "cost_terms_uav_0.npz", "links.json", "logs/", "notes.txt", "mine/"}
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["launch.json", "twin.log"]
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "mine" / "trajectories.png").read_text() == "my own figure"
    assert json.loads((out / "summary.json").read_text())["agents"] == 2
