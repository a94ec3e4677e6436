"""Bad input refused before anything starts, in one line naming file, field and value: the
grid's memory, zones outside the region, link ids and crash steps against the resolved
scenario, the run options against it; and ``swarmtrack inject`` on a run that is over."""

from __future__ import annotations

import json
import tracemalloc
import uuid
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common.config import (AGENT_BYTES_PER_CELL, ScenarioError, load_scenario, memory_need_bytes, memory_problem,
                           parse_scenario, scenario_to_dict)
from common.grid import polygon_overlaps_rect
from common.messages import FaultChange, Header
from experiments import cli
from experiments.run.inject import (InjectError, change_summary, parse_links, parse_models, parse_partition,
                                parse_weights)
from experiments.run.inject import main as inject
from experiments.run.launcher import RunOptions, check_options, launch
from experiments.run.twin import simulate

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"
# the default scenario's agents' region: centre (0, 1000), 2400 x 1500 m
X0, X1, Y0, Y1 = -1200.0, 1200.0, 250.0, 1750.0


def write(tmp: Path, text: str) -> Path:
    path = tmp / f"s-{uuid.uuid4().hex[:6]}.toml"
    path.write_text(text)
    return path


def run_cli(tmp: Path, capsys, *args: str) -> tuple[int, str, Path]:
    """``swarmtrack run ARGS`` in this process; (exit code, stderr, the --out folder)."""
    out = tmp / f"out-{uuid.uuid4().hex[:6]}"
    try:
        code = cli.main(["run", "--no-progress", "--no-plots", "--out", str(out), *args])
    except SystemExit as exc:  # argparse's refusal
        code = exc.code
    return code, capsys.readouterr().err, out


# --------------------------------------------------------------------------- memory

def test_a_grid_whose_maps_do_not_fit_is_refused_naming_the_field_and_the_bytes(tmp_path, capsys):
    path = write(tmp_path, "[[regions]]\ngrid = [100000, 100000]\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    need = 100000 * 100000 * AGENT_BYTES_PER_CELL
    assert err.value.field_path == "regions[0].grid" and str(path) in msg and "[100000, 100000]" in msg
    assert f"{need} bytes" in msg and "MemAvailable" in msg
    code, stderr, out = run_cli(tmp_path, capsys, "--scenario", str(path))
    assert code == 2 and "regions[0].grid" in stderr and "Traceback" not in stderr and not out.exists()


def test_memory_is_checked_for_the_whole_team_on_one_machine():
    sc = load_scenario(SMALL)
    one = memory_need_bytes(sc, 1)
    assert memory_need_bytes(sc, 3) == 3 * one
    assert memory_problem(sc, 3, 3 * one) is None
    problem = memory_problem(sc, 3, 3 * one - 1)
    assert problem is not None and "3 agents" in problem and str(3 * one) in problem
    opts = RunOptions(scenario=sc, run="r", out_dir=Path("unused"), plots=False, progress=False)
    check_options(opts, available_bytes=3 * one)
    with pytest.raises(ScenarioError) as err:
        check_options(opts, available_bytes=3 * one - 1)
    assert err.value.field_path == "regions[0].grid" and err.value.value == [96, 64]


def test_the_estimate_holds_what_an_agent_and_the_world_allocate():
    data = scenario_to_dict(load_scenario(SMALL).with_overrides(agents=1, steps=4))
    data["regions"][0]["grid"] = [400, 400]
    sc = parse_scenario(data)
    tracemalloc.start()
    try:
        simulate(sc, f"m-{uuid.uuid4().hex[:6]}", lambda *_: None)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak <= memory_need_bytes(sc, 1)


# --------------------------------------------------------------------------- zones

side = st.sampled_from(["left", "right", "below", "above"])
extent = st.floats(1.0, 500.0)
gap = st.floats(1e-3, 3000.0)


@settings(max_examples=40, deadline=None)
@given(side=side, sx=extent, sy=extent, gap=gap, along=st.floats(-3000.0, 3000.0))
def test_any_zone_wholly_outside_the_region_is_refused(side, sx, sy, gap, along):
    cx, cy = {"left": (X0 - gap - sx / 2, along), "right": (X1 + gap + sx / 2, along),
              "below": (along, Y0 - gap - sy / 2), "above": (along, Y1 + gap + sy / 2)}[side]
    data = {"no_fly_zones": [{"name": "far", "center_m": [cx, cy], "size_m": [sx, sy]}]}
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, source="t.toml")
    assert err.value.field_path == "no_fly_zones[0]" and "outside region 'main'" in str(err.value)
    assert err.value.value == "far"


@settings(max_examples=40, deadline=None)
@given(sx=extent, sy=extent, fx=st.floats(-0.999, 0.999), fy=st.floats(-0.999, 0.999))
def test_any_zone_that_overlaps_the_region_is_accepted(sx, sy, fx, fy):
    # the centre anywhere from just outside one border to just outside the other
    cx = (X0 + X1) / 2 + fx * ((X1 - X0) / 2 + sx / 2)
    cy = (Y0 + Y1) / 2 + fy * ((Y1 - Y0) / 2 + sy / 2)
    sc = parse_scenario({"no_fly_zones": [{"center_m": [cx, cy], "size_m": [sx, sy]}]})
    assert len(sc.no_fly_zones) == 1


polygon = st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=3, max_size=6)


@settings(max_examples=60, deadline=None)
@given(pts=polygon, w=st.floats(0.01, 5), h=st.floats(0.01, 5), gap=st.floats(1e-6, 5), side=side)
def test_a_polygon_apart_from_a_rectangle_does_not_overlap_it(pts, w, h, gap, side):
    xs, ys = [x for x, _ in pts], [y for _, y in pts]
    x0, y0 = {"left": (min(xs) - gap - w, 0.0), "right": (max(xs) + gap, 0.0),
              "below": (0.0, min(ys) - gap - h), "above": (0.0, max(ys) + gap)}[side]
    assert not polygon_overlaps_rect(pts, (x0, x0 + w, y0, y0 + h))


@settings(max_examples=60, deadline=None)
@given(pts=st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=3, max_size=3),
       w=st.floats(0.01, 5), h=st.floats(0.01, 5))
def test_a_triangle_holding_a_rectangles_centre_overlaps_it(pts, w, h):
    (ax, ay), (bx, by), (cx, cy) = pts
    assume(abs((bx - ax) * (cy - ay) - (cx - ax) * (by - ay)) > 1e-3)
    mx, my = (ax + bx + cx) / 3, (ay + by + cy) / 3   # the centroid: inside the triangle
    assert polygon_overlaps_rect(pts, (mx - w, mx + w, my - h, my + h))


def test_polygon_overlap_cases():
    rect = (0.0, 10.0, 0.0, 10.0)
    assert polygon_overlaps_rect([(-5, -5), (20, -5), (20, 20), (-5, 20)], rect)    # holds it
    assert polygon_overlaps_rect([(4, 4), (6, 4), (5, 6)], rect)                    # inside it
    assert polygon_overlaps_rect([(-5, 5), (15, 5), (15, 6)], rect)                 # crosses it
    assert not polygon_overlaps_rect([(10, 0), (20, 0), (20, 10), (10, 10)], rect)  # shares an edge
    assert not polygon_overlaps_rect([(10, 10), (20, 10), (20, 20)], rect)          # touches a corner
    assert not polygon_overlaps_rect([(11, 0), (20, 0), (15, 5)], rect)


# --------------------------------------------------------------------------- ids and steps

@pytest.mark.parametrize("comm, field", [
    ({"links": {"uav_7>*": 1.0}}, "comm.links"),
    ({"links": {"*>uav_0": 0.5, "uav_0>uav_4": 1.0}}, "comm.links"),
    ({"changes": [{"step": 3, "links": {"uav_9>uav_0": 1.0}}]}, "comm.changes[0].links"),
    ({"overrides": [{"link": "*>uav_5", "delay": {"steps": 1}}]}, "comm.overrides[0].link"),
    ({"changes": [{"step": 3, "overrides": [{"link": "uav_x>*", "delay": {"steps": 1}}]}]},
     "comm.changes[0].overrides[0].link"),
    ({"partitions": [{"groups": [["uav_0", "uav_8"]]}]}, "comm.partitions[0].groups"),
])
def test_a_link_pattern_naming_an_id_outside_the_team_is_refused(comm, field):
    data = scenario_to_dict(load_scenario(SMALL))
    data["comm"].update(comm)
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, source="t.toml")
    assert err.value.field_path == field and "is not in the team (uav_0, uav_1, uav_2)" in str(err.value)


def test_link_patterns_of_team_ids_and_wildcards_are_accepted():
    data = scenario_to_dict(load_scenario(SMALL))
    data["comm"].update({"links": {"uav_2>*": 1.0, "*>uav_0": 0.5, "*>*": 0.1},
                         "overrides": [{"link": "uav_1>uav_2", "delay": {"steps": 1}}]})
    assert dict(parse_scenario(data).comm.links)["uav_2>*"] == 1.0


def test_a_team_shrunk_on_the_command_line_is_checked_against_the_links(tmp_path, capsys):
    path = write(tmp_path, '[comm]\nlinks = { "uav_3>*" = 1.0 }\n')
    code, stderr, out = run_cli(tmp_path, capsys, "--scenario", str(path), "--agents", "3")
    assert code == 2 and "comm.links" in stderr and "'uav_3' is not in the team" in stderr and not out.exists()


def test_a_crash_step_beyond_the_steps_of_the_command_line_is_refused(tmp_path, capsys):
    path = write(tmp_path, '[run]\nsteps = 60\n\n[[crashes]]\nagent = "uav_1"\nstep = 50\n')
    code, stderr, out = run_cli(tmp_path, capsys, "--scenario", str(path), "--steps", "10")
    assert code == 2 and "crashes[0].step" in stderr and "(got 50)" in stderr and str(path) in stderr
    assert not out.exists()


# --------------------------------------------------------------------------- run options

@pytest.mark.parametrize("args, words", [
    (["--steps", "5", "--cost-step", "99"], ["--cost-step", "0 .. 4", "(got 99)"]),
    (["--steps", "5", "--cost-step", "-1"], ["--cost-step", "(got -1)"]),
    (["--cost-agent", "uav_9"], ["--cost-agent", "'uav_9'", "not in the team"]),
    (["--cost-agent", "uva_1"], ["--cost-agent", "did you mean 'uav_1'?"]),
    (["--animate", "-3"], ["--animate", "'-3'"]),
    (["--animate", "many"], ["--animate", "'many'"]),
])
def test_run_options_are_checked_before_anything_starts(tmp_path, capsys, args, words):
    code, stderr, out = run_cli(tmp_path, capsys, "--scenario", str(SMALL), *args)
    assert code == 2 and all(w in stderr for w in words), stderr
    assert "Traceback" not in stderr and not out.exists()


def test_run_options_are_checked_however_they_are_made():
    sc = load_scenario(SMALL).with_overrides(steps=5)
    for bad in ({"cost_step": 5}, {"cost_agent": "uav_3"}, {"animate_frames": -1}):
        with pytest.raises(ScenarioError):
            RunOptions(scenario=sc, run="r", out_dir=Path("unused"), **bad)
    RunOptions(scenario=sc, run="r", out_dir=Path("unused"), cost_step=4, cost_agent="uav_2", animate_frames=3)


def test_plot_refuses_negative_frames(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["plot", "some/run", "--animate", "-3"])
    assert exc.value.code == 2 and "--animate" in capsys.readouterr().err


# --------------------------------------------------------------------------- inject

def test_a_misspelt_weight_gets_a_did_you_mean():
    with pytest.raises(InjectError, match="did you mean 'target_attraction'"):
        parse_weights(["target_atraction=2"])


@pytest.mark.processes
def test_inject_on_a_run_that_is_over_says_so_in_one_line(tmp_path, capsys):
    run = f"v-{uuid.uuid4().hex[:8]}"
    out = tmp_path / run
    launch(RunOptions(scenario=load_scenario(SMALL).with_overrides(agents=2, steps=3), run=run, out_dir=out,
                      progress=False, plots=False))
    capsys.readouterr()
    assert inject([str(out), "--loss", "0.5"]) == 1
    err = capsys.readouterr().err
    assert err == f"swarmtrack inject: run {run!r} in {out} is not running: its summary.json is written\n"
    # a folder without its summary (a launcher killed outright): the router is gone
    (out / "summary.json").unlink()
    endpoint = json.loads((out / "logs" / "launch.json").read_text())["endpoint"]
    assert inject([str(out), "--weight", "target_attraction=2"]) == 1
    err = capsys.readouterr().err
    assert err == f"swarmtrack inject: run {run!r} in {out} is not running: no router answers at {endpoint}\n"


def test_inject_prints_what_the_change_sets_and_only_that():
    header = Header("operator", 7, 7.0)
    assert change_summary(FaultChange(header=header, links=parse_links(["uav_0>*=1"]))) == {"links": {"uav_0>*": 1.0}}
    assert change_summary(FaultChange(header=header, loss=0.25, partition=parse_partition([], heal=True))) == \
        {"loss": 0.25, "partition": []}
    params = parse_models(["delay.steps=2"])
    assert change_summary(FaultChange(header=header, params=params)) == {"params": params}


@pytest.mark.parametrize("option,value,words", [
    ("--id", "uav 9", ["invalid agent id 'uav 9'"]),
    ("--run", "r/x", ["invalid run id 'r/x'"]),
    ("--id", "uav_9", ["'uav_9' is not in the scenario's team"]),
    ("--linger-s", "-1", ["--linger-s", "-1"]),
])
def test_the_agent_refuses_a_bad_option_in_one_line_with_exit_code_2(capsys, option, value, words):
    from agent.node import main as agent_main

    argv = {"--id": "uav_0", "--run": "r1", "--scenario": str(SMALL), "--connect": "tcp/127.0.0.1:9",
            option: value}
    assert agent_main([a for kv in argv.items() for a in kv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m agent: ") and all(w in err[0] for w in words), err
