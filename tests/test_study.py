"""The study side on real runs: replay, plot and sweep commands, map divergence.

Each run is a real world + agent processes over Zenoh on a free loopback port with its
own key prefix (see test_runtime.py); the CLI commands run as the user runs them.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from PIL import Image

from common.config import load_scenario
from experiments.run.launcher import RunOptions, launch

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"


def swarmtrack(*args: str, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments", *args], capture_output=True, text=True,
                          timeout=timeout_s, stdin=subprocess.DEVNULL)


def rows_of(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "run"
    proc = swarmtrack("run", "--scenario", str(SMALL), "--steps", "40", "--seed", "13", "--no-progress",
                      "--out", str(out), "--run", f"study-{uuid.uuid4().hex[:8]}")
    assert proc.returncode == 0, proc.stderr
    return out


def test_run_command_prints_the_summary_and_writes_the_run_folder(finished_run):
    summary = json.loads((finished_run / "summary.json").read_text())
    assert summary["steps"] == 40 and summary["agents"] == 3
    for name in ("scenario.toml", "recording.bin", "metrics.csv", "final_maps.npz", "links.json",
                 "trajectories.png", "estimates.png", "mission.png", "ospa.png", "cost_map.png"):
        assert (finished_run / name).stat().st_size > 0, name
    assert load_scenario(finished_run / "scenario.toml").steps == 40


@pytest.mark.processes
def test_replay_reproduces_the_live_summary_exactly(finished_run):
    proc = swarmtrack("replay", str(finished_run))
    assert proc.returncode == 0, proc.stderr
    live = json.loads((finished_run / "summary.json").read_text())
    replayed = json.loads((finished_run / "summary_replay.json").read_text())
    assert replayed == live
    assert (finished_run / "metrics_replay.csv").read_bytes() == (finished_run / "metrics.csv").read_bytes()


@pytest.mark.processes
def test_plot_command_redraws_pngs_of_the_fixed_size_and_a_gif_of_the_asked_frames(finished_run):
    for png in finished_run.glob("*.png"):
        png.unlink()
    proc = swarmtrack("plot", str(finished_run), "--animate", "6")
    assert proc.returncode == 0, proc.stderr
    with Image.open(finished_run / "trajectories.png") as im:
        assert im.size == (1000, 640)
    with Image.open(finished_run / "cost_map.png") as im:
        assert im.size[0] > 1000
    with Image.open(finished_run / "animation.gif") as gif:
        assert gif.n_frames == 6


@pytest.mark.processes
def test_map_divergence_is_zero_without_loss_and_positive_with_loss(finished_run, tmp_path):
    assert all(float(r["map_divergence"]) == 0.0 for r in rows_of(finished_run / "metrics.csv"))
    sc = load_scenario(SMALL).with_overrides(steps=40, seed=13, loss=0.5)
    out = tmp_path / "lossy"
    summary = launch(RunOptions(scenario=sc, run=f"div-{uuid.uuid4().hex[:8]}", out_dir=out, progress=False,
                                plots=False))
    divergence = [float(r["map_divergence"]) for r in rows_of(out / "metrics.csv")]
    assert divergence[-1] > 0.0 and summary["map_divergence_final"] > 0.0


@pytest.mark.processes
def test_a_finished_run_folder_is_not_overwritten_unless_asked(finished_run):
    before = (finished_run / "summary.json").read_bytes()
    proc = swarmtrack("run", "--scenario", str(SMALL), "--steps", "5", "--no-progress", "--no-plots",
                      "--out", str(finished_run))
    assert proc.returncode == 2 and str(finished_run) in proc.stderr and "--overwrite" in proc.stderr
    assert (finished_run / "summary.json").read_bytes() == before


@pytest.mark.processes
def test_overwrite_runs_again_in_a_finished_folder(finished_run, tmp_path):
    # a copy of the module's finished run (40 steps), so that the other tests keep theirs
    out = tmp_path / "again"
    shutil.copytree(finished_run, out)
    assert json.loads((out / "summary.json").read_text())["steps"] == 40
    proc = swarmtrack("run", "--scenario", str(SMALL), "--no-progress", "--no-plots", "--out", str(out),
                      "--steps", "7", "--overwrite")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "summary.json").read_text())["steps"] == 7


@pytest.mark.processes
def test_bad_scenario_stops_before_anything_starts(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[agents]\ncount = -2\n")
    out = tmp_path / "never"
    proc = swarmtrack("run", "--scenario", str(bad), "--out", str(out))
    assert proc.returncode == 2
    assert "bad.toml" in proc.stderr and "agents.count" in proc.stderr and "-2" in proc.stderr
    assert not out.exists()


@pytest.mark.processes
def test_sweep_runs_the_grid_resumes_and_aggregates(tmp_path):
    """A real 2 losses x 2 seeds grid (every axis the runs get from the command line: the
    scenario has 3 agents, the cells 2); the many-cell grid, resume and statistics are
    test_sweep.py's, on a stand-in runner."""
    out = tmp_path / "sweep"
    args = ("sweep", "--scenario", str(SMALL), "--agents", "2", "--loss", "0,0.5", "--seeds", "2",
            "--steps", "10", "--jobs", "2", "--out", str(out))
    proc = swarmtrack(*args, timeout_s=600)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    progress = [line for line in proc.stderr.splitlines() if line.startswith("sweep: ")]
    assert [line.split()[1] for line in progress] == ["1/4", "2/4", "3/4", "4/4"], proc.stderr
    runs = rows_of(out / "sweep.csv")
    assert len(runs) == 4 and {r["status"] for r in runs} == {"ok"}
    for r in runs:
        summary = json.loads((out / r["run"] / "summary.json").read_text())
        assert summary["agents"] == 2 and summary["steps"] == 10, r["run"]
        assert load_scenario(out / r["run"] / "scenario.toml").comm.loss == float(r["loss"]), r["run"]
    assert sorted({r["seed"] for r in runs}) == ["1", "2"]
    agg = rows_of(out / "aggregate.csv")
    assert [(r["agents"], r["loss"], r["runs"]) for r in agg] == [("2", "0.0", "2"), ("2", "0.5", "2")]
    mtimes = {p: p.stat().st_mtime for p in out.glob("*/summary.json")}
    assert len(mtimes) == 4
    again = swarmtrack(*args, "--no-progress", timeout_s=600)
    assert again.returncode == 0, again.stderr
    assert "sweep: " not in again.stderr
    assert {r["status"] for r in rows_of(out / "sweep.csv")} == {"skipped"}
    assert {p: p.stat().st_mtime for p in out.glob("*/summary.json")} == mtimes
    assert list(out.glob("sweep_*.png"))
    # the same folder with fewer steps: refused before any run, naming every run and the field
    shorter = swarmtrack(*[("5" if a == "10" else a) for a in args], timeout_s=600)
    assert shorter.returncode == 2, shorter.stderr
    for r in runs:
        assert f"{out / r['run']}: run.steps: 10 -> 5" in shorter.stderr
    assert {p: p.stat().st_mtime for p in out.glob("*/summary.json")} == mtimes


@pytest.mark.processes
def test_the_built_in_links_study_runs_its_variants_and_draws_its_figure(tmp_path):
    """``swarmtrack study links`` cut down to 1 seed, 2 losses, 8 steps: every variant at every
    loss runs in-process; with no loss every variant is the same run (repair and bursts change
    nothing then), at 0.4 the burst models differ from Bernoulli."""
    out = tmp_path / "links"
    proc = swarmtrack("study", "links", "--seeds", "1", "--steps", "8", "--loss", "0,0.4", "--jobs", "2",
                      "--out", str(out), timeout_s=600)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    agg = rows_of(out / "study_links.csv")
    variants = ["bernoulli", "bernoulli_repair", "ge_b5", "ge_b5_repair", "ge_b20", "ge_b20_repair"]
    assert [r["variant"] for r in agg if r["loss"] == "0.0"] == variants and len(agg) == 12
    assert len({r["coverage_final_mean"] for r in agg if r["loss"] == "0.0"}) == 1
    lossy = {r["variant"]: r["coverage_final_mean"] for r in agg if r["loss"] == "0.4"}
    assert lossy["ge_b20"] != lossy["bernoulli"]
    paired = rows_of(out / "study_links_paired.csv")
    assert [(r["loss"], r["variant"], r["baseline_loss"]) for r in paired] == [("0.4", v, "0.0") for v in variants]
    # a row per metric: the means left, the paired differences from loss 0 right
    with Image.open(out / "study_links.png") as im:
        assert im.size == (1300, 1500)
    bad = swarmtrack("study", "linkz", "--out", str(tmp_path / "none"))
    assert bad.returncode == 2 and "built-in: links" in bad.stderr and not (tmp_path / "none").exists()


def test_the_study_title_states_the_seeds_each_point_really_averages():
    from experiments.run.study import study_title
    from experiments.run.sweep import sweep_from_values

    one = sweep_from_values([4], [0.0, 0.4], 1, steps=8)
    assert study_title("links", one, [{"runs": 1}, {"runs": 1}]) == \
        "links: 1 seed per point, 4 agents, 8 steps (mean, 95 % CI)"
    ten = sweep_from_values([4], [0.0, 0.4], 10, steps=150)
    assert study_title("links", ten, [{"runs": 10}, {"runs": 10}]).startswith("links: 10 seeds per point,")
    # failed runs are left out of a point: the title says what the points hold
    assert study_title("links", ten, [{"runs": 8}, {"runs": 10}]).startswith(
        "links: 8-10 of 10 seeds per point (failed runs left out),")
    assert study_title("links", ten, [{"runs": 9}, {"runs": 9}]).startswith("links: 9 of 10 seeds per point")


@pytest.mark.processes
@pytest.mark.parametrize("how,jobs", [("ctrl-c", 1), ("sigterm", 1), ("ctrl-c", 2), ("sigterm", 2)])
def test_interrupting_a_sweep_ends_its_runs_and_starts_no_more(tmp_path, how, jobs, processes):
    import os
    import signal

    out = tmp_path / "sweep"
    # three long cells, ``jobs`` at a time: interrupted during the first ones
    proc = processes.swarmtrack("sweep", "--scenario", str(SMALL), "--agents", "2", "--loss", "0", "--seeds", "3",
                                "--steps", "100000", "--jobs", str(jobs), "--out", str(out),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    processes.wait_started(proc, lambda: out.glob("*/recording.bin"), timeout_s=90,
                           ready=lambda: len(list(out.glob("*/logs/pids.json"))) >= jobs)
    processes.children_of(out.iterdir())
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
    else:
        proc.send_signal(signal.SIGTERM)     # a batch system stopping the sweep process alone
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == (130 if how == "ctrl-c" else 143) and "interrupted" in err, (proc.returncode, err)
    pids = processes.children_of(out.iterdir())
    # a world and two agents per started run; the third cell never started
    assert len(pids) == 3 * jobs, pids
    assert len([d for d in out.iterdir() if d.is_dir()]) == jobs
    for who, pid in pids.items():
        assert _ends_within(pid, 15.0), f"{who} (pid {pid}) still running"


def _ends_within(pid: int, timeout_s: float) -> bool:
    """Whether process ``pid`` is gone (or a zombie nobody reaped yet) within ``timeout_s``: a
    loaded machine may take a moment after the launcher returned (bounded wait, no sleep-and-hope)."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError, IndexError):
            return True
        if state in ("Z", "X") or time.monotonic() > deadline:
            return state in ("Z", "X")
        time.sleep(0.05)


@pytest.mark.processes
def test_inject_changes_a_running_teams_faults_and_weights_at_one_step(tmp_path, processes):
    out = tmp_path / "inj"
    # the change lands some 80 steps in (seen on a loaded machine): 400 leave 300 to spare
    run = processes.swarmtrack("run", "--scenario", str(SMALL), "--steps", "400", "--no-progress", "--no-plots",
                               "--out", str(out), "--run", f"inj-{uuid.uuid4().hex[:8]}",
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    processes.wait_started(run, lambda: [out / "recording.bin"])
    processes.children_of([out])
    proc = swarmtrack("inject", str(out), "--loss", "1", "--link", "uav_0>uav_1=0", "--model", "delay.steps=1",
                      "--weight", "target_attraction=2", timeout_s=60)
    assert proc.returncode == 0, proc.stderr
    sent = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [s["sent"] for s in sent] == ["fault_change", "mission_weights"]
    step = sent[0]["step"]
    # a change for a step the run has begun: sent, but the agents drop it, and inject says so
    late = swarmtrack("inject", str(out), "--weight", "target_attraction=3", "--at-step", "1", timeout_s=60)
    assert late.returncode == 1 and "the run was at step" in late.stderr and "drops it" in late.stderr, late.stderr
    _, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert [(c["kind"], c["step"]) for c in summary["operator_changes"] if c["step"] != 1] == \
        [("faults", step), ("weights", step)]
    # every agent switched at the step asked for
    for a in ("uav_0", "uav_1", "uav_2"):
        log = (out / "logs" / f"{a}.log").read_text()
        assert f"step {step}: fault model now LinkFaults(loss=1.0" in log
        assert "params=LinkParams(" in log and "delay_steps=1," in log
        assert f"step {step}: new weights {{'target_attraction': 2.0}}" in log
        assert "'target_attraction': 3.0" not in log
    # the one open link's shares came a step late from then on (delayed, not lost nor late)
    assert "share(s) delayed by the link model" in (out / "logs" / "uav_1.log").read_text()
    links = json.loads((out / "links.json").read_text())   # receiver -> sender -> counters
    assert links["uav_1"]["uav_0"]["dropped"] == 0          # kept open by the link override
    assert links["uav_1"]["uav_2"]["dropped"] > 0 and links["uav_2"]["uav_0"]["dropped"] > 0
    assert summary["messages"]["dropped"] > 0               # the scenario itself has no loss


@pytest.mark.parametrize("args,words", [
    (["--link", "uav_0-uav_1=1"], ["--link", "uav_0-uav_1=1", "sender>receiver"]),
    (["--loss", "1.5"], ["--loss", "1.5"]),
    (["--weight", "target_attraction=-1"], ["--weight", "target_attraction=-1"]),
    (["--weight", "target_atraction=2"], ["unknown cost weight", "target_atraction", "target_attraction"]),
    ([], ["nothing to inject"]),
    (["--model", "delay.steps=1.5"], ["--model", "delay.steps", "integer", "1.5"]),
    (["--model", "burst.mean_loss=0.9", "--model", "burst.burst_steps=2"], ["burst.mean_loss", "0.9"]),
    (["--link-model", "uav_0>*:range.far_m=3"], ["range.far_m", "d50_m"]),
    (["--partition", "uav_0", "--heal"], ["--partition or --heal"]),
])
@pytest.mark.processes
def test_inject_names_bad_input_and_sends_nothing(tmp_path, args, words):
    proc = swarmtrack("inject", str(tmp_path), *args)
    assert proc.returncode == 2 and all(w in proc.stderr for w in words), proc.stderr


@pytest.mark.processes
def test_inject_refuses_a_partition_of_ids_outside_the_team(tmp_path):
    from common.config import dump_scenario

    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "launch.json").write_text(json.dumps({"run": "r1", "endpoint": "tcp/127.0.0.1:9", "dt_s": 1.0}))
    dump_scenario(load_scenario(SMALL), tmp_path / "scenario.toml")
    proc = swarmtrack("inject", str(tmp_path), "--partition", "uav_0,uav_9", "--partition", "uav_1")
    assert proc.returncode == 2 and "'uav_9' not in the run's team (uav_0, uav_1, uav_2)" in proc.stderr, proc.stderr


@pytest.mark.processes
def test_inject_into_a_folder_that_is_not_a_run_says_so(tmp_path):
    proc = swarmtrack("inject", str(tmp_path), "--loss", "0.5")
    assert proc.returncode == 2 and "launch.json" in proc.stderr and str(tmp_path) in proc.stderr
