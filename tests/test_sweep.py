import json
import math
import re
import threading
from pathlib import Path

import pytest
from PIL import Image

from common.config import ScenarioError, dump_scenario
from experiments.analysis.intervals import mean_ci95
from experiments.run.sweep import (RunCell, SweepChanged, SweepError, aggregate, cells, load_sweep, plot_sweep,
                                   run_name, run_sweep, summarise_sweep, sweep_from_values, write_sweep_csv)

SPEC = sweep_from_values(agents=[4, 2], loss=[0.2, 0.0], seeds=2)


class FakeRunner:
    """Stands in for the launcher: writes the cell's scenario.toml (as a run does) and a
    summary.json derived from the cell."""

    def __init__(self, fail: set[str] = frozenset()):
        self.calls: list[str] = []
        self.fail = fail
        self.lock = threading.Lock()

    def __call__(self, cell: RunCell) -> Path:
        with self.lock:
            self.calls.append(cell.name)
        if cell.name in self.fail:
            raise RuntimeError("world crashed")
        cell.run_dir.mkdir(parents=True, exist_ok=True)
        dump_scenario(cell.resolve(), cell.run_dir / "scenario.toml")
        summary = {"agents": cell.agents, "loss": cell.loss, "seed": cell.seed,
                   "coverage_final": 0.1 * cell.agents - cell.loss + 0.01 * cell.seed,
                   "nees_mean": None, "messages": {"sent": 10 * cell.agents, "late": 0},
                   "targets_detected": [0, 1]}
        (cell.run_dir / "summary.json").write_text(json.dumps(summary))
        return cell.run_dir


def test_cells_and_names_are_stable(tmp_path):
    cs = cells(SPEC, tmp_path)
    assert [c.name for c in cs] == ["n2_loss0_s1", "n2_loss0_s2", "n2_loss0.2_s1", "n2_loss0.2_s2",
                                    "n4_loss0_s1", "n4_loss0_s2", "n4_loss0.2_s1", "n4_loss0.2_s2"]
    assert cs[0].run_dir == tmp_path / "n2_loss0_s1"
    assert run_name(4, 0.2, 3) == "n4_loss0.2_s3" and run_name(8, 1.0, 0) == "n8_loss1_s0"
    assert cs[2].overrides() == {"agents": 2, "loss": 0.2, "seed": 1, "steps": None}
    scen = cs[2].resolve()
    assert (scen.agents.count, scen.comm.loss, scen.seed) == (2, 0.2, 1)


def test_run_aggregate_and_resume(tmp_path):
    runner = FakeRunner()
    rows = run_sweep(SPEC, tmp_path, runner, progress=False)
    assert len(runner.calls) == 8 and len(rows) == 8
    assert [r["status"] for r in rows] == ["ok"] * 8
    assert rows[0]["run"] == "n2_loss0_s1" and rows[0]["messages.sent"] == 20
    assert "targets_detected" not in rows[0]
    # everything finished: a rerun runs nothing
    again = run_sweep(SPEC, tmp_path, runner, progress=False)
    assert len(runner.calls) == 8
    assert [r["status"] for r in again] == ["skipped"] * 8
    assert [r["coverage_final"] for r in again] == [r["coverage_final"] for r in rows]
    # one run lost its summary: only that one runs again
    (tmp_path / "n4_loss0.2_s1" / "summary.json").unlink()
    run_sweep(SPEC, tmp_path, runner, progress=False)
    assert runner.calls[8:] == ["n4_loss0.2_s1"]

    agg = aggregate(rows, ["coverage_final", "nees_mean", "messages.sent"])
    assert [(r["agents"], r["loss"], r["runs"]) for r in agg] == [(2, 0.0, 2), (2, 0.2, 2), (4, 0.0, 2), (4, 0.2, 2)]
    # cell (2, 0.0): values 0.21, 0.22 -> mean 0.215, s = 0.01/sqrt(2), t(0.975, 1) = 12.706204736
    first = agg[0]
    assert first["coverage_final_mean"] == pytest.approx(0.215)
    half = 12.706204736 * (0.01 / math.sqrt(2)) / math.sqrt(2)
    assert first["coverage_final_ci95_lo"] == pytest.approx(0.215 - half)
    assert first["coverage_final_ci95_hi"] == pytest.approx(0.215 + half)
    assert first["coverage_final_n"] == 2
    assert math.isnan(first["nees_mean_mean"]) and first["nees_mean_n"] == 0
    assert first["messages.sent_mean"] == 20.0
    assert first["messages.sent_ci95_lo"] == first["messages.sent_ci95_hi"] == 20.0


def test_parallel_jobs_and_failures(tmp_path):
    runner = FakeRunner(fail={"n2_loss0.2_s2"})
    rows = run_sweep(SPEC, tmp_path, runner, jobs=3, progress=False)
    assert sorted(runner.calls) == sorted(c.name for c in cells(SPEC))
    assert [r["run"] for r in rows] == [c.name for c in cells(SPEC)]
    bad = [r for r in rows if r["status"] == "failed"]
    assert [b["run"] for b in bad] == ["n2_loss0.2_s2"] and "world crashed" in bad[0]["error"]
    agg = aggregate(rows, ["coverage_final"])
    cell = next(r for r in agg if (r["agents"], r["loss"]) == (2, 0.2))
    assert cell["runs"] == 1 and math.isnan(cell["coverage_final_ci95_lo"])
    assert math.isnan(cell["coverage_final_ci95_hi"])
    # the failed run is retried on resume, the rest are not
    run_sweep(SPEC, tmp_path, runner, progress=False)
    assert runner.calls[8:] == ["n2_loss0.2_s2"]


def test_mean_ci95_by_hand():
    mean, half, n = mean_ci95([1.0, 2.0, 3.0, float("nan"), None])
    # s = 1, t(0.975, 2) = 4.302652730
    assert (mean, n) == (2.0, 3)
    assert half == pytest.approx(4.302652730 / math.sqrt(3), rel=1e-9)
    mean, half, n = mean_ci95([5.0])
    assert (mean, n) == (5.0, 1) and math.isnan(half)
    assert mean_ci95([])[2] == 0


def test_csv_and_plots(tmp_path):
    rows = run_sweep(SPEC, tmp_path / "runs", FakeRunner(), progress=False)
    agg = aggregate(rows, ["coverage_final", "messages.sent"])
    csv_path = write_sweep_csv(agg, tmp_path / "aggregate.csv")
    header = csv_path.read_text().splitlines()[0].split(",")
    assert header[:4] == ["agents", "loss", "variant", "runs"] and "coverage_final_ci95_lo" in header
    paths = plot_sweep(agg, tmp_path / "plots", ["coverage_final", "messages.sent"])
    assert [p.name for p in paths] == ["sweep_coverage_final.png", "sweep_messages_sent.png"]
    for p in paths:
        with Image.open(p) as im:
            assert im.size == (800, 500)
    written = summarise_sweep(rows, tmp_path / "out", ["coverage_final"])
    assert [p.name for p in written] == ["sweep.csv", "aggregate.csv", "paired.csv", "sweep_coverage_final.png"]
    # the differences from loss 0 are drawn beside the means
    with Image.open(written[-1]) as im:
        assert im.size == (1400, 500)


def _write(tmp_path, text, name="sweep.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_load_sweep_file(tmp_path):
    (tmp_path / "scen").mkdir()
    (tmp_path / "scen" / "base.toml").write_text("[run]\nsteps = 20\n")
    p = _write(tmp_path, '[sweep]\nscenario = "scen/base.toml"\nagents = [2, 4]\nloss = [0.0, 0.3]\n'
                         'seeds = [7, 3]\nsteps = 50\njobs = 2\nmetrics = ["coverage_final"]\n')
    spec = load_sweep(p)
    assert spec.agents == (2, 4) and spec.loss == (0.0, 0.3) and spec.seeds == (3, 7)
    assert spec.scenario == tmp_path / "scen" / "base.toml"
    assert (spec.steps, spec.jobs, spec.metrics) == (50, 2, ("coverage_final",))
    scen = cells(spec)[0].resolve()
    assert (scen.steps, scen.agents.count, scen.seed) == (50, 2, 3)


@pytest.mark.parametrize("body, field, words", [
    ("[sweep]\nagents = [2]\nloss = [1.5]\nseeds = 2\n", "sweep.loss", "[0, 1]"),
    ("[sweep]\nagents = [0, 2]\nloss = 0.1\nseeds = 2\n", "sweep.agents", ">= 1"),
    ("[sweep]\nagents = [2]\nloss = [0.1]\nseeds = 0\n", "sweep.seeds", ">= 1"),
    ("[sweep]\nagents = [2, 2]\nloss = [0.1]\nseeds = 1\n", "sweep.agents", "unique"),
    ("[sweep]\nloss = [0.1]\nseeds = 1\n", "sweep.agents", "required"),
    ("[sweep]\nagents = [2]\nloss = [0.1]\nseeds = 1\nspeed = 3\n", "sweep.speed", "unknown field"),
    ("[sweep]\nagents = [2]\nloss = [0.1]\nseeds = 1\nscenario = \"nope.toml\"\n", "sweep.scenario", "no readable"),
    ("[sweep]\nagents = [2]\nloss = [0.1]\nseeds = 1\njobs = 0\n", "sweep.jobs", ">= 1"),
    ("[sweep]\nagents = \"two\"\nloss = [0.1]\nseeds = 1\n", "sweep.agents", "not a string"),
    ("[sweeps]\n", "sweeps", "unknown table"),
    ("[sweep\n", "<file>", "not valid TOML"),
])
def test_sweep_file_errors_name_file_field_value(tmp_path, body, field, words):
    p = _write(tmp_path, body)
    with pytest.raises(SweepError) as info:
        load_sweep(p)
    msg = str(info.value)
    assert str(p) in msg and field in msg and words in msg
    assert info.value.field_path == field
    assert isinstance(info.value, ScenarioError)


def test_cli_values():
    spec = sweep_from_values("2,4", "0,0.1", "3", steps=10, jobs=2)
    assert (spec.agents, spec.loss, spec.seeds, spec.steps, spec.jobs) == ((2, 4), (0.0, 0.1), (1, 2, 3), 10, 2)
    assert sweep_from_values("2", "0", "5,9").seeds == (5, 9)
    with pytest.raises(SweepError, match=r"command line: loss: must be a comma-separated list of numbers \(got 'x'\)"):
        sweep_from_values("2", "x", 1)
    with pytest.raises(SweepError, match="missing.toml"):
        sweep_from_values([2], [0.0], 1, scenario="missing.toml")


VARIANTS = """
[sweep]
agents = [3]
loss = [0.1]
seeds = 2
in_process = true

[[sweep.variants]]
name = "plain"

[[sweep.variants]]
name = "slow"
agents = { max_speed_mps = [20.0] }
safety = { separation_m = 45.0 }
"""


def test_variants_are_named_cells_checked_before_any_run(tmp_path):
    path = tmp_path / "sweep.toml"
    path.write_text(VARIANTS)
    spec = load_sweep(path)
    assert spec.in_process and [v.name for v in spec.variants] == ["plain", "slow"]
    cs = cells(spec, tmp_path)
    assert [c.name for c in cs] == ["n3_loss0.1_plain_s1", "n3_loss0.1_plain_s2", "n3_loss0.1_slow_s1",
                                    "n3_loss0.1_slow_s2"]
    slow = cs[2].resolve()
    assert slow.agents.max_speed_mps == (20.0,) and slow.safety.separation_m == 45.0 and slow.agents.count == 3
    assert cs[0].resolve().agents.max_speed_mps == (30.0, 40.0, 50.0)
    rows = run_sweep(spec, tmp_path / "out", FakeRunner(), progress=False)
    agg = aggregate(rows, ["coverage_final"])
    assert [(r["variant"], r["runs"]) for r in agg] == [("plain", 2), ("slow", 2)]
    assert len(plot_sweep(agg, tmp_path / "plots", ["coverage_final"])) == 1


@pytest.mark.parametrize("variant, field, value", [
    ('name = "x"\nagents = { max_speed_mps = [-1.0] }\n', "sweep.variants[0].agents.max_speed_mps", "-1.0"),
    ('name = "x"\ncomm = { lost = 0.5 }\n', "sweep.variants[0].comm.lost", "0.5"),
    ('agents = { count = 2 }\n', "sweep.variants[0].name", "is required"),
    ('name = "a b"\n', "sweep.variants[0].name", "'a b'"),
])
def test_a_bad_variant_names_its_field_and_value(tmp_path, variant, field, value):
    path = tmp_path / "sweep.toml"
    path.write_text("[sweep]\nagents = [2]\nloss = [0]\nseeds = 1\n[[sweep.variants]]\n" + variant)
    with pytest.raises(SweepError) as info:
        load_sweep(path)
    msg = str(info.value)
    assert str(path) in msg and field in msg and value in msg, msg


def test_a_finished_run_of_another_scenario_is_refused_by_name_and_field_or_redone(tmp_path, capsys):
    long = sweep_from_values(agents=[2], loss=[0.0, 0.2], seeds=2, steps=100)
    runner = FakeRunner()
    run_sweep(long, tmp_path, runner, progress=False)
    assert len(runner.calls) == 4
    (tmp_path / "n2_loss0_s1" / "notes.txt").write_text("mine")
    short = sweep_from_values(agents=[2], loss=[0.0, 0.2], seeds=2, steps=50)
    with pytest.raises(SweepChanged) as info:
        run_sweep(short, tmp_path, runner, progress=False)
    msg = str(info.value)
    assert len(runner.calls) == 4  # nothing ran
    for c in cells(short, tmp_path):
        assert f"{c.run_dir}: run.steps: 100 -> 50" in msg
    assert [d.name for d, _ in info.value.changed] == [c.name for c in cells(short)]
    # one stored field changed by hand: only that run is named, with that field
    stored = tmp_path / "n2_loss0.2_s2" / "scenario.toml"
    stored.write_text(stored.read_text().replace("seed = 2", "seed = 9"))
    with pytest.raises(SweepChanged) as info:
        run_sweep(long, tmp_path, runner, progress=False)
    assert info.value.changed == [(tmp_path / "n2_loss0.2_s2", ["run.seed: 9 -> 2"])]
    # redo: the changed runs' files go, they run again (said on stderr), a user's file stays
    capsys.readouterr()
    rows = run_sweep(short, tmp_path, runner, progress=False, redo_changed=True)
    assert sorted(runner.calls[4:]) == sorted(c.name for c in cells(short))
    assert [r["status"] for r in rows] == ["ok"] * 4
    assert capsys.readouterr().err.count("sweep: redoing ") == 4
    assert (tmp_path / "n2_loss0_s1" / "notes.txt").read_text() == "mine"
    assert [r["status"] for r in run_sweep(short, tmp_path, runner, progress=False)] == ["skipped"] * 4


def test_intervals_stay_within_each_metrics_range():
    def rows(metric, values):
        return [{"agents": 2, "loss": 0.0, "seed": i, "status": "ok", metric: v} for i, v in enumerate(values)]

    cases = [("coverage_final", [0.0, 0.01, 0.2], 0.0, 1.0), ("coverage_final", [1.0, 0.99, 0.8], 0.0, 1.0),
             ("near_misses", [0, 0, 5], 0.0, math.inf), ("tracking_rmse_m", [1.0, 2.0, 40.0], 0.0, math.inf)]
    for metric, values, lo, hi in cases:
        mean, half, _ = mean_ci95(values)
        assert mean - half < lo or mean + half > hi  # the t-interval alone leaves the range
        (row,) = aggregate(rows(metric, values), [metric])
        assert lo <= row[f"{metric}_ci95_lo"] <= row[f"{metric}_mean"] <= row[f"{metric}_ci95_hi"] <= hi, row
        assert max(row[f"{metric}_ci95_lo"], mean - half) == pytest.approx(row[f"{metric}_ci95_lo"])
        assert min(row[f"{metric}_ci95_hi"], mean + half) == pytest.approx(row[f"{metric}_ci95_hi"])
    # a metric of unbounded range keeps the t-interval
    (row,) = aggregate(rows("mission_achievement_mean", [0.0, 0.01, 0.2]), ["mission_achievement_mean"])
    mean, half, _ = mean_ci95([0.0, 0.01, 0.2])
    assert (row["mission_achievement_mean_ci95_lo"], row["mission_achievement_mean_ci95_hi"]) == \
        pytest.approx((mean - half, mean + half))


def test_progress_is_a_line_per_finished_run_on_stderr(tmp_path, capsys):
    run_sweep(SPEC, tmp_path, FakeRunner(fail={"n4_loss0_s2"}), progress=True)
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert out == "" and len(lines) == 8, err
    for k, (line, cell) in enumerate(zip(lines, cells(SPEC)), start=1):
        status = "failed" if cell.name == "n4_loss0_s2" else "ok"
        assert re.fullmatch(rf"sweep: {k}/8 {re.escape(cell.name)} {status} \d+\.\d s", line), line
    run_sweep(SPEC, tmp_path, FakeRunner(), progress=True)
    before, rerun = capsys.readouterr().err.splitlines()
    assert before == f"sweep: 7/8 runs finished before, read from {tmp_path}"
    assert re.fullmatch(r"sweep: 8/8 n4_loss0_s2 ok \d+\.\d s", rerun), rerun
    run_sweep(SPEC, tmp_path, FakeRunner(), progress=False)
    assert capsys.readouterr().err == ""


def test_a_censored_mean_carries_the_targets_it_left_out_into_the_aggregate_and_the_study_figure():
    """The time to first detection is a mean over the detected targets: a cell sums the targets
    its runs left out (censored), and the study figure marks those points open."""
    from experiments.run.sweep import CENSORED_NOTE, study_figure

    rows = [{"agents": 2, "loss": 0.0, "seed": s, "status": "ok", "time_to_first_detection_mean_s": v,
             "time_to_first_detection_censored": c, "coverage_final": 0.5}
            for s, v, c in ((1, 10.0, 0), (2, 20.0, 1), (3, None, 3))]
    rows += [dict(r, loss=0.5, time_to_first_detection_censored=0) for r in rows[:2]]
    agg = aggregate(rows, ["time_to_first_detection_mean_s", "coverage_final"])
    first, second = agg
    assert first["time_to_first_detection_mean_s_mean"] == 15.0 and first["time_to_first_detection_mean_s_n"] == 2
    assert first["time_to_first_detection_mean_s_censored"] == 4
    assert second["time_to_first_detection_mean_s_censored"] == 0
    assert "coverage_final_censored" not in first
    fig = study_figure(agg, ["time_to_first_detection_mean_s", "coverage_final"], "t")
    ttd, cov = fig.axes[:2]
    assert ttd.get_title() == CENSORED_NOTE and cov.get_title() == ""
    open_points = [tuple(line.get_xydata()[0]) for line in ttd.lines if line.get_markerfacecolor() == "white"]
    assert open_points == [(0.0, 15.0)]
