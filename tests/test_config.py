"""Scenario files: defaults, round trip, errors that name file, field and value, the
generated reference docs/scenario.md, and the command line's refusal of bad input."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import tomllib
import typing
from pathlib import Path

import numpy as np
import pytest

from common import config
from common.config import (CostWeights, Scenario, ScenarioError, dump_scenario, load_scenario, parse_scenario,
                           scenario_to_dict)
from common.scenario_doc import reference_markdown

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "experiments" / "scenarios" / "default.toml"
REFERENCE = ROOT / "docs" / "scenario.md"

# Every TOML feature at once, away from its defaults.
RICH = """
[run]
steps = 90
[[regions]]
name = "a"
[[regions]]
name = "b"
center_m = [5, 6]
grid = [20, 30]
[[no_fly_zones]]
kind = "polygon"
vertices_m = [[0, 0], [10, 0], [5, 5]]
[[no_fly_zones]]
center_m = [100, 200]
size_m = [10, 20]
name = "z"
[agents]
count = 2
region = "b"
start = "list"
start_positions_m = [[0, 0], [40, 1.5]]
allow_start_in_zone = true
max_speed_mps = 12
[agents.camera]
sigma_lens = 0.0
[targets]
mode = "scripted"
count = 1
[[targets.routes]]
waypoints_m = [[0, 0], [100, 100]]
loop = false
[tracking]
accel_sigma_mps2 = 0.5
[controller]
velocity_feedforward = true
[weights]
target_attraction = 2
[comm]
links = { "uav_1>*" = 0.5, "*>uav_0" = 1 }
[[comm.changes]]
step = 40
links = { "uav_0>uav_1" = 0.2 }
[[comm.changes]]
step = 10
loss = 0.3
[[crashes]]
agent = "uav_1"
step = 30
restart_step = 50
[[crashes]]
agent = "uav_0"
step = 20
"""


def test_default_scenario_is_the_thesis_region():
    sc = load_scenario(DEFAULT)
    region = sc.region()
    assert region.size_m == (2400.0, 1500.0) and region.center_m == (0.0, 1000.0)
    grid = region.to_grid()
    assert grid.shape == (100, 160) and grid.dx_m == pytest.approx(15.0) and grid.dy_m == pytest.approx(15.0)
    assert sc.dt_s == 1.0 and sc.agents.count == 4 and sc.targets.count == 3
    assert sc.weights == CostWeights(4.0, 1.0, 1.0, 3.0, 3.0, 3.0)
    assert sc.controller.feedback_gain == 0.4 and sc.controller.velocity_gain == 2.0
    assert sc.controller.gradient_gain == 2000.0 and sc.controller.horizon_s == 5.0


def test_empty_file_gives_the_dataclass_defaults():
    assert parse_scenario({}) == Scenario()


def test_round_trip_through_toml(tmp_path):
    sc = load_scenario(DEFAULT).with_overrides(agents=7, steps=33, loss=0.25, seed=9)
    dump_scenario(sc, tmp_path / "s.toml")
    back = load_scenario(tmp_path / "s.toml")
    assert back == sc
    assert back.agents.count == 7 and back.steps == 33 and back.comm.loss == 0.25 and back.seed == 9
    assert parse_scenario(scenario_to_dict(sc)) == sc


def test_every_feature_reads_and_round_trips(tmp_path):
    sc = parse_scenario(tomllib.loads(RICH))
    assert [r.name for r in sc.regions] == ["a", "b"] and sc.region().grid == (20, 30)
    assert sc.no_fly_zones[0].name == "nfz_0" and len(sc.no_fly_zones[0].vertices_m) == 3
    assert sc.no_fly_zones[1].vertices_m == ((95.0, 190.0), (105.0, 190.0), (105.0, 210.0), (95.0, 210.0))
    assert sc.agents.max_speed_mps == (12.0,) and sc.agents.start_positions_m == ((0.0, 0.0), (40.0, 1.5))
    assert sc.targets.routes[0].loop is False and sc.targets.routes[0].speed_mps == 8.0
    assert [c.step for c in sc.comm.changes] == [10, 40]
    assert [(c.agent, c.step, c.restart_step) for c in sc.crashes] == [("uav_0", 20, None), ("uav_1", 30, 50)]
    dump_scenario(sc, tmp_path / "rich.toml")
    assert load_scenario(tmp_path / "rich.toml") == sc


def test_agents_region_defaults_to_the_first_region():
    sc = parse_scenario({"regions": [{"name": "field"}, {"name": "other"}]})
    assert sc.agents.region == "field" and sc.region().name == "field"


def test_lockstep_waits_are_stall_limits_of_30_s():
    assert Scenario().comm.share_wait_s == 30.0 and Scenario().comm.cmd_wait_s == 30.0


def test_link_overrides_and_scheduled_changes_round_trip(tmp_path):
    path = tmp_path / "links.toml"
    path.write_text("[comm]\nloss = 0.1\nlinks = { 'uav_0>*' = 1.0 }\n"
                    "[[comm.changes]]\nstep = 30\nloss = 0.5\n"
                    "[[comm.changes]]\nstep = 10\nlinks = { '*>uav_2' = 1 }\n")
    sc = load_scenario(path)
    assert sc.comm.links == (("uav_0>*", 1.0),)
    # sorted by step; a change keeps the default loss unless it names one
    assert [(c.step, c.loss, c.links) for c in sc.comm.changes] == [(10, None, (("*>uav_2", 1.0),)),
                                                                    (30, 0.5, ())]
    dump_scenario(sc, tmp_path / "again.toml")
    assert load_scenario(tmp_path / "again.toml") == sc


def test_scenarios_are_frozen():
    sc = Scenario()
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.steps = 3  # type: ignore[misc]


@pytest.mark.parametrize("text, field, value", [
    ("[agents]\ncount = 0\n", "agents.count", "0"),
    ("[agents]\ncount = 'four'\n", "agents.count", "'four'"),
    ("[agents]\ncuont = 4\n", "agents.cuont", "4"),
    ("[run]\ndt_s = -1.0\n", "run.dt_s", "-1.0"),
    ("[comm]\nloss = 1.5\n", "comm.loss", "1.5"),
    ("[[regions]]\ngrid = [160]\n", "regions[0].grid", "[160]"),
    ("[agents.camera]\nhalf_width_m = [100.0, -5.0]\n", "agents.camera.half_width_m", "-5.0"),
    ("[targets]\nmode = 'teleport'\n", "targets.mode", "'teleport'"),
    ("[targets]\nmode = 'scripted'\ncount = 2\n", "targets.routes", "0"),
    ("[[no_fly_zones]]\nkind = 'polygon'\nvertices_m = [[0, 0], [1, 1]]\n", "no_fly_zones[0].vertices_m", "[[0, 0], [1, 1]]"),
    ("[agents]\nregion = 'elsewhere'\n", "agents.region", "'elsewhere'"),
    ("[weights]\ntarget_attraction = -1\n", "weights.target_attraction", "-1"),
    ("[comm]\nlinks = { 'uav_0-uav_1' = 1.0 }\n", "comm.links", "'uav_0-uav_1'"),
    ("[comm]\nlinks = { 'uav_0>*' = 2.0 }\n", "comm.links.uav_0>*", "2.0"),
    ("[comm]\nlinks = 0.5\n", "comm.links", "0.5"),
    ("[[comm.changes]]\nloss = 0.5\n", "comm.changes[0].step", "is required"),
    ("[[comm.changes]]\nstep = -3\nloss = 0.5\n", "comm.changes[0].step", "-3"),
    ("[[comm.changes]]\nstep = 3\n", "comm.changes[0].loss", "needs a loss, links or both"),
    ("[[comm.changes]]\nstep = 3\nloss = 0.5\nburst = 2\n", "comm.changes[0].burst", "2"),
    ("[[crashes]]\nagent = 'uav_9'\nstep = 5\n", "crashes[0].agent", "'uav_9'"),
    ("[[crashes]]\nagent = 'uav_1'\n", "crashes[0].step", "is required"),
    ("[run]\nsteps = 50\n[[crashes]]\nagent = 'uav_1'\nstep = 50\n", "crashes[0].step", "50"),
    ("[[crashes]]\nagent = 'uav_1'\nstep = 20\nrestart_step = 20\n", "crashes[0].restart_step", "20"),
    ("[[crashes]]\nagent = 'uav_1'\nstep = 20\nwhen = 3\n", "crashes[0].when", "3"),
    ("[[crashes]]\nstep = 20\n", "crashes[0].agent", "is required"),
    ("[run]\nsteps = 2.5\n", "run.steps", "2.5"),
    ("[run]\nseed = true\n", "run.seed", "True"),
    ("[run]\ndt_s = nan\n", "run.dt_s", "nan"),
    ("[controller]\nvelocity_feedforward = 1\n", "controller.velocity_feedforward", "1"),
    ("[tracking]\naccel_sigma_mps2 = 0\n", "tracking.accel_sigma_mps2", "0"),
    ("[knowledge]\nalpha_fading = 1.01\n", "knowledge.alpha_fading", "1.01"),
    ("[agents]\nmax_speed_mps = []\n", "agents.max_speed_mps", "[]"),
    ("[agents]\nmax_speed_mps = [30, -1]\n", "agents.max_speed_mps", "[30, -1]"),
    ("[agents]\nwalls = 'wrap'\n", "agents.walls", "'wrap'"),
    ("[agents]\nstart = 'list'\nstart_positions_m = [[1, 2, 3]]\n", "agents.start_positions_m", "[[1, 2, 3]]"),
    ("[agents]\ncount = 2\nstart = 'list'\nstart_positions_m = [[0, 1000]]\n", "agents.start_positions_m",
     "[[0.0, 1000.0]]"),
    ("[agents]\ncount = 2\nstart = 'list'\nstart_positions_m = [[0, 1000], [5000, 1000]]\n",
     "agents.start_positions_m[1]", "[5000.0, 1000.0]"),
    ("agents = 3\n", "agents", "3"),
    ("[agents]\ncamera = 1\n", "agents.camera", "1"),
    ("[targets.routes]\nwaypoints_m = [[0, 0]]\n", "targets.routes", "{'waypoints_m': [[0, 0]]}"),
    ("[[targets.routes]]\nspeed_mps = 3\n", "targets.routes[0].waypoints_m", "is required"),
    ("[[targets.routes]]\nwaypoints_m = []\n", "targets.routes[0].waypoints_m", "at least 1"),
    ("[[regions]]\nname = 'a'\n[[regions]]\nname = 'a'\n", "regions", "['a', 'a']"),
    ("[[regions]]\nsize_m = [100, 0]\n", "regions[0].size_m", "[100, 0]"),
    ("[[no_fly_zones]]\nkind = 'rect'\nvertices_m = [[0, 0], [1, 1], [1, 0]]\n", "no_fly_zones[0].vertices_m",
     "is not a field of a kind = 'rect' zone"),
    ("[[no_fly_zones]]\nkind = 'polygon'\ncenter_m = [0, 0]\nvertices_m = [[0, 0], [1, 1], [1, 0]]\n",
     "no_fly_zones[0].center_m", "[0, 0]"),
    ("[[no_fly_zones]]\nkind = 'circle'\n", "no_fly_zones[0].kind", "'circle'"),
    ("[comm]\ncmd_wait_s = 0\n", "comm.cmd_wait_s", "0"),
    ("[[comm.changes]]\nstep = 3\nloss = -0.5\n", "comm.changes[0].loss", "-0.5"),
    ("[tracking]\nunknown_thing = 1\n", "tracking.unknown_thing", "1"),
    ("[telemetry]\nrate = 1\n", "telemetry", "{'rate': 1}"),
    # space: degenerate zones, zones that leave no cell, starts in zones, no room for random starts
    ("[[no_fly_zones]]\nkind = 'polygon'\nvertices_m = [[0, 0], [9, 9], [0, 0]]\n", "no_fly_zones[0].vertices_m",
     "needs at least 3 distinct points (got [[0, 0], [9, 9], [0, 0]])"),
    ("[[no_fly_zones]]\nkind = 'polygon'\nvertices_m = [[0, 0], [1, 2], [3, 6], [2, 4]]\n",
     "no_fly_zones[0].vertices_m", "has zero area (its points lie on one line) (got [[0, 0], [1, 2], [3, 6], [2, 4]])"),
    ("[[no_fly_zones]]\ncenter_m = [0, 1000]\nsize_m = [2400, 1500]\n", "no_fly_zones",
     "cover every cell of region 'main' (160x100 cells): the agents have nowhere to fly (got ['nfz_0'])"),
    ("[[no_fly_zones]]\nname = 'west'\ncenter_m = [-600, 1000]\nsize_m = [1300, 1600]\n[[no_fly_zones]]\n"
     "kind = 'polygon'\nvertices_m = [[-50, 200], [1300, 200], [1300, 1800], [-50, 1800]]\n", "no_fly_zones",
     "(got ['west', 'nfz_1'])"),
    ("[[no_fly_zones]]\nname = 'airfield'\ncenter_m = [600, 1300]\nsize_m = [240, 180]\n[agents]\ncount = 2\n"
     "start = 'list'\nstart_positions_m = [[0, 1000], [600, 1300]]\n", "agents.start_positions_m[1]",
     "is inside no-fly zone 'airfield' (got [600.0, 1300.0]); set agents.allow_start_in_zone = true"),
    ("[agents]\ncount = 3\nstart = 'list'\nstart_positions_m = [[0, 1000], [300, 1000], [10, 1020]]\n",
     "agents.start_positions_m[2]", "is 22.3607 m from agents.start_positions_m[0], closer than safety.separation_m "
     "= 30 m (the safety layer keeps agents that far apart from the start on) (got [10.0, 1020.0]); move the "
     "starts apart or lower safety.separation_m"),
    ("[[regions]]\ncenter_m = [0, 0]\nsize_m = [200, 200]\ngrid = [20, 20]\n[agents]\ncount = 200\n", "agents.count",
     "200 agents do not fit at random starts in region 'main' at least safety.separation_m = 30 m from each other "
     "and from the no-fly zones (room for 49)"),
    ("[[regions]]\nsize_m = [200, 200]\n[[no_fly_zones]]\ncenter_m = [0, 1000]\nsize_m = [100, 100]\n"
     "[agents]\ncount = 25\n", "agents.count", "(room for 24)"),
    ("[safety]\nseparation_m = -1\n", "safety.separation_m", "-1"),
    ("[run]\nnear_miss_m = -1\n", "run.near_miss_m", "must be >= 0.0 (got -1.0)"),
    ("[run]\nnear_miss_m = 20\n[safety]\nseparation_m = 20\n", "run.near_miss_m",
     "is the old name of safety.separation_m: give only one (got 20)"),
    ("[agents.camera]\nfalse_alarms_per_footprint = 0.5\n", "agents.camera.false_alarms_per_footprint",
     "needs agents.camera.identities = false (false alarms carry no target id) (got 0.5)"),
])
def test_bad_fields_name_file_field_and_value(tmp_path, text, field, value):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert str(path) in msg and field in msg and value in msg, msg
    assert info.value.field_path == field


def _load_text(tmp_path, text):
    path = tmp_path / "space.toml"
    path.write_text(text)
    return load_scenario(path)


def test_what_space_allows(tmp_path):
    zone = "[[no_fly_zones]]\nname = 'airfield'\ncenter_m = [600, 1300]\nsize_m = [240, 180]\n"
    # a start inside a zone, said to be meant
    sc = _load_text(tmp_path, zone + "[agents]\ncount = 1\nstart = 'list'\nstart_positions_m = [[600, 1300]]\n"
                                     "allow_start_in_zone = true\n")
    assert sc.agents.allow_start_in_zone and sc.agents.start_positions_m == ((600.0, 1300.0),)
    # a scripted target may fly through a zone, and start in one
    sc = _load_text(tmp_path, zone + "[targets]\ncount = 1\nmode = 'scripted'\n[[targets.routes]]\n"
                                     "waypoints_m = [[600, 1300], [-600, 1300]]\n")
    assert sc.targets.routes[0].waypoints_m[0] == (600.0, 1300.0)
    # zones may cover all but one cell, and overlap; a zone's repeated corner is fine
    _load_text(tmp_path, "[[regions]]\ncenter_m = [0, 0]\nsize_m = [40, 40]\ngrid = [4, 4]\n[[no_fly_zones]]\n"
                         "kind = 'polygon'\nvertices_m = [[-20, -20], [20, -20], [20, 10], [10, 10], [10, 10], "
                         "[10, 20], [-20, 20]]\n[[no_fly_zones]]\ncenter_m = [0, 0]\nsize_m = [10, 10]\n"
                         "[agents]\ncount = 1\nstart = 'list'\nstart_positions_m = [[15, 15]]\n[safety]\n"
                         "separation_m = 0\n")
    # the old name of the separation is read, and written back under its new one
    old = _load_text(tmp_path, "[run]\nnear_miss_m = 12.5\n")
    assert old.safety.separation_m == 12.5
    assert scenario_to_dict(old)["safety"]["separation_m"] == 12.5 and "near_miss_m" not in scenario_to_dict(old)["run"]
    assert parse_scenario(scenario_to_dict(old)) == old


@pytest.mark.parametrize("count", [1, 24, 49])
def test_the_room_check_admits_exactly_the_teams_the_world_can_place(count):
    from common.rng import stream
    from world.truth import init_agents

    # 200 m x 200 m at 30 m: a 7 x 7 lattice; random draws alone place fewer than 49
    data = {"regions": [{"center_m": [0, 0], "size_m": [200, 200], "grid": [20, 20]}], "agents": {"count": count}}
    assert len(config.start_lattice_m(parse_scenario(data))) == 49
    for seed in range(3):
        sc = parse_scenario({**data, "run": {"seed": seed}})
        pos = np.array([s[:2] for s in init_agents(sc, stream(seed, "world", "agents")).values()])
        assert len(pos) == count and (np.abs(pos) <= 100).all()
        gaps = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1))[np.triu_indices(count, 1)]
        assert (gaps >= 30.0).all()
    with pytest.raises(ScenarioError, match="room for 49"):
        parse_scenario({**data, "agents": {"count": 50}})


def test_invalid_toml_and_missing_file_name_the_file(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[agents\ncount = 3\n")
    with pytest.raises(ScenarioError, match="broken.toml.*not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="nope.toml.*cannot be read"):
        load_scenario(tmp_path / "nope.toml")


def test_overrides_are_validated_like_a_file():
    with pytest.raises(ScenarioError, match="comm.loss"):
        Scenario().with_overrides(loss=2.0)
    with pytest.raises(ScenarioError, match="agents.count"):
        Scenario().with_overrides(agents=0)


@pytest.mark.parametrize("text, message", [
    ("[agents]\ncout = 4\n", "agents.cout: unknown field (got 4); did you mean 'count'?"),
    ("[agent]\ncount = 4\n", "agent: unknown field (got {'count': 4}); did you mean 'agents'?"),
    ("steps = 5\n", "steps: unknown field (got 5); did you mean 'run.steps'?"),
    ("[[crashes]]\nagent = 'uav_1'\nstpe = 5\n", "crashes[0].stpe: unknown field (got 5); did you mean 'step'?"),
    ("[comm]\nshare_wait = 5\n", "comm.share_wait: unknown field (got 5); did you mean 'share_wait_s'?"),
    ("[targets]\nmode = 'scriptd'\n", "targets.mode: must be one of random, scripted (got 'scriptd'); "
                                        "did you mean 'scripted'?"),
    ("[[regions]]\nname = 'field'\n[agents]\nregion = 'feild'\n",
     "agents.region: names no region (have field) (got 'feild'); did you mean 'field'?"),
])
def test_misspelt_names_get_a_did_you_mean(tmp_path, text, message):
    path = tmp_path / "typo.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: {message}"


def test_a_field_far_from_every_known_one_gets_no_suggestion(tmp_path):
    path = tmp_path / "far.toml"
    path.write_text("[agents]\nzzzzzz = 4\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert "did you mean" not in str(info.value)


def _schema_classes() -> list[type]:
    """Every dataclass the scenario reader walks, from Scenario down."""
    seen: list[type] = []

    def visit(cls: type) -> None:
        if cls in seen:
            return
        seen.append(cls)
        for f in dataclasses.fields(cls):
            for t in [typing.get_type_hints(cls)[f.name], *typing.get_args(typing.get_type_hints(cls)[f.name])]:
                if dataclasses.is_dataclass(t):
                    visit(t)
            if f.metadata.get("form"):
                visit(f.metadata["form"])
    visit(Scenario)
    return seen


def test_every_field_states_its_description_and_where_its_default_comes_from():
    classes = _schema_classes()
    assert config.CommChange in classes and config.NoFlyZoneInput in classes and config.Crash in classes
    for cls in classes:
        if cls is config.NoFlyZone:
            continue  # the in-memory form of NoFlyZoneInput
        for f in dataclasses.fields(cls):
            m = f.metadata
            where = f"{cls.__name__}.{f.name}"
            assert m.get("doc"), where
            src = m.get("src", "")
            assert re.match(r"(thesis \d|thesis A\.\d|ours: \w|required$|see \[)", src), (where, src)
            assert (src == "required") == (f.default is dataclasses.MISSING and f.default_factory is
                                           dataclasses.MISSING), where


@pytest.mark.parametrize("field_name, cls", [("sigma_disc_m", config.CameraConfig), ("sigma_lens", config.CameraConfig),
                                             ("half_width_m", config.CameraConfig),
                                             ("alpha_fading", config.KnowledgeConfig),
                                             ("blur_sigma_m", config.KnowledgeConfig)])
def test_defaults_the_thesis_does_not_give_say_ours(field_name, cls):
    f = next(f for f in dataclasses.fields(cls) if f.name == field_name)
    assert f.metadata["src"].startswith("ours: ")


def test_reference_is_up_to_date_with_the_schema():
    assert REFERENCE.read_text(encoding="utf-8") == reference_markdown(), (
        "docs/scenario.md is out of date: run `python -m common.scenario_doc --reference > docs/scenario.md`")


def test_reference_names_every_field_and_its_examples_load(tmp_path):
    text = reference_markdown()
    for cls in _schema_classes():
        if cls is not config.NoFlyZone:
            for f in dataclasses.fields(cls):
                if not dataclasses.is_dataclass(typing.get_type_hints(cls)[f.name]) and f.name not in (
                        "regions", "no_fly_zones", "changes", "routes", "crashes", "overrides", "partitions",
                        "schedule"):
                    assert f"| `{f.name}` |" in text, f.name
    for header in ('start = "list"', "[[targets.routes]]", "[[targets.schedule]]", "[agents.camera]", "[tracking]", "[weights]", "[[comm.changes]]",
                   "links = {", "[[crashes]]", 'kind = "rect"', 'kind = "polygon"'):
        assert header in text, header
    examples = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    assert len(examples) >= 8
    for i, example in enumerate(examples):
        path = tmp_path / f"example_{i}.toml"
        path.write_text(example)
        load_scenario(path)


@pytest.mark.processes
def test_reference_command_prints_the_reference():
    out = subprocess.run([sys.executable, "-m", "common.scenario_doc", "--reference"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    assert out == reference_markdown()


def test_cli_options_cannot_be_abbreviated(capsys):
    from experiments.cli import build_parser

    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["run", "--step", "5"])
    assert info.value.code == 2 and "--step" in capsys.readouterr().err
    assert build_parser().parse_args(["run", "--steps", "5"]).steps == 5


def test_cli_refuses_a_misspelt_builtin_scenario_before_anything_starts(tmp_path, capsys):
    from experiments.cli import main

    out = tmp_path / "run"
    assert main(["run", "--scenario", "defualt", "--steps", "5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("swarmtrack: bad scenario: command line: --scenario: is neither "
                                               "a file nor a built-in scenario (built-in: ")
    assert "default" in err[0] and err[0].endswith("(got 'defualt'); did you mean 'default'?")
    assert not out.exists()


def test_cli_refuses_a_bad_file_before_anything_starts(tmp_path, capsys):
    from experiments.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[agents]\ncout = 4\n")
    out = tmp_path / "run"
    assert main(["run", "--scenario", str(bad), "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (f"swarmtrack: bad scenario: {bad}: agents.cout: unknown field "
                                               "(got 4); did you mean 'count'?")
    assert not out.exists()


@pytest.mark.parametrize("text, extra, message", [
    ("[[no_fly_zones]]\nname = 'airfield'\ncenter_m = [600, 1300]\nsize_m = [240, 180]\n[agents]\ncount = 2\n"
     "start = 'list'\nstart_positions_m = [[0, 1000], [600, 1300]]\n", [],
     "{file}: agents.start_positions_m[1]: is inside no-fly zone 'airfield' (got [600.0, 1300.0]); "
     "set agents.allow_start_in_zone = true to start there on purpose"),
    ("[agents]\ncount = 1\nstart = 'list'\nstart_positions_m = [[5000, 1000]]\n", [],
     "{file}: agents.start_positions_m[0]: is outside region 'main' (x -1200.0..1200.0, y 250.0..1750.0) "
     "(got [5000.0, 1000.0])"),
    ("[[no_fly_zones]]\ncenter_m = [0, 1000]\nsize_m = [2500, 1600]\n", [],
     "{file}: no_fly_zones: cover every cell of region 'main' (160x100 cells): the agents have nowhere to fly "
     "(got ['nfz_0'])"),
    ("[[no_fly_zones]]\nkind = 'polygon'\nvertices_m = [[0, 0], [100, 0], [300, 0]]\n", [],
     "{file}: no_fly_zones[0].vertices_m: has zero area (its points lie on one line) "
     "(got [[0, 0], [100, 0], [300, 0]])"),
    ("[[regions]]\ncenter_m = [0, 0]\nsize_m = [200, 200]\ngrid = [20, 20]\n", ["--agents", "200"],
     "{file} with the command-line options: agents.count: 200 agents do not fit at random starts in region 'main' "
     "at least safety.separation_m = 30 m from each other and from the no-fly zones (room for 49); make the "
     "region larger, the team or the separation smaller, or give start = \"list\" (got 200)"),
])
def test_cli_refuses_bad_space_before_anything_starts(tmp_path, capsys, monkeypatch, text, extra, message):
    import experiments.run.launcher
    from experiments.cli import main

    def no_launch(*args, **kwargs):
        raise AssertionError("the launcher was reached")

    monkeypatch.setattr(experiments.run.launcher, "launch", no_launch)
    bad = tmp_path / "space.toml"
    bad.write_text(text)
    out = tmp_path / "run"
    assert main(["run", "--scenario", str(bad), "--out", str(out), *extra]) == 2
    assert capsys.readouterr().err.strip() == "swarmtrack: bad scenario: " + message.format(file=bad)
    assert not out.exists()


# ---------------------------------------------------------------- a realistic camera, static and scheduled targets

@pytest.mark.parametrize("text, field, value", [
    ("[agents.camera]\ndetection_probability = 0\n", "agents.camera.detection_probability", "must be > 0.0 (got 0.0)"),
    ("[agents.camera]\ndetection_probability = 1.2\n", "agents.camera.detection_probability", "1.2"),
    ("[agents.camera]\ndetection_probability_edge = -0.1\n", "agents.camera.detection_probability_edge", "-0.1"),
    ("[agents.camera]\nfalse_alarms_per_footprint = -1\n", "agents.camera.false_alarms_per_footprint", "-1"),
    ("[agents.camera]\nfalse_alarms_per_footprint = 51\n", "agents.camera.false_alarms_per_footprint", "51"),
    ("[agents.camera]\nidentities = 'no'\n", "agents.camera.identities", "'no'"),
    ("[targets]\nmax_speed_mps = [-1]\n", "targets.max_speed_mps", "[-1]"),
    ("[[targets.routes]]\nwaypoints_m = [[0, 0]]\nspeed_mps = -2\n", "targets.routes[0].speed_mps", "-2"),
    ("[targets]\ncount = 2\n[[targets.schedule]]\ntarget = 2\n", "targets.schedule[0].target",
     "is not a target id (0 .. 1: targets.count = 2) (got 2)"),
    ("[[targets.schedule]]\ntarget = 1\nappear_step = 50\nleave_step = 50\n", "targets.schedule[0].leave_step",
     "must be after appear_step (50) (got 50)"),
    ("[[targets.schedule]]\ntarget = 1\n[[targets.schedule]]\ntarget = 1\nappear_step = 3\n",
     "targets.schedule[1].target", "has two schedule entries (got 1)"),
    ("[[targets.schedule]]\nappear_step = 3\n", "targets.schedule[0].target", "is required"),
    ("[[targets.schedule]]\ntarget = 0\nappear_step = -3\n", "targets.schedule[0].appear_step", "-3"),
    ("[[targets.schedule]]\ntarget = 0\nleave = 3\n", "targets.schedule[0].leave", "did you mean 'leave_step'?"),
    ("[tracking]\nconfirm_m = 7\n", "tracking.confirm_m", "must be <= confirm_n (6) (got 7)"),
    ("[tracking]\nconfirm_n = 0\n", "tracking.confirm_n", "0"),
    ("[tracking]\nimm_accel_sigma_mps2 = [3.0, 0.1]\n", "tracking.imm_accel_sigma_mps2",
     "must be [low, high] with low < high (got [3.0, 0.1])"),
    ("[tracking]\nimm_accel_sigma_mps2 = [0.0, 1.0]\n", "tracking.imm_accel_sigma_mps2", "must be positive"),
    ("[tracking]\nimm_accel_sigma_mps2 = [1.0]\n", "tracking.imm_accel_sigma_mps2", "[1.0]"),
    ("[tracking]\ngate_probability = 1.0\n", "tracking.gate_probability", "must be < 1.0 (got 1.0)"),
    ("[tracking]\nnis_band_probability = 0\n", "tracking.nis_band_probability", "0"),
    ("[tracking]\nassociator = 'mht'\n", "tracking.associator", "'mht'"),
    ("[tracking]\nfilter = 'ukf'\n", "tracking.filter", "'ukf'"),
    ("[tracking]\nnis_action = 'keep'\n", "tracking.nis_action", "'keep'"),
    ("[tracking]\ndelete_misses = 0\n", "tracking.delete_misses", "0"),
    ("[tracking]\nimm_switch_probability = 1.5\n", "tracking.imm_switch_probability", "1.5"),
    ("[tracking]\nclutter_density_per_m2 = -1e-6\n", "tracking.clutter_density_per_m2", "-1e-06"),
])
def test_bad_camera_target_and_tracker_fields_name_file_field_and_value(tmp_path, text, field, value):
    test_bad_fields_name_file_field_and_value(tmp_path, text, field, value)


def test_new_fields_default_to_the_thesis_camera_and_round_trip(tmp_path):
    sc = parse_scenario({})
    cam, tr = sc.agents.camera, sc.tracking
    assert (cam.identities, cam.detection_probability, cam.detection_probability_edge,
            cam.false_alarms_per_footprint) == (True, 1.0, None, 0.0)
    assert (tr.associator, tr.gate_probability, tr.confirm_m, tr.confirm_n, tr.delete_misses, tr.nis_window,
            tr.nis_band_probability, tr.nis_action, tr.filter, tr.imm_accel_sigma_mps2,
            tr.imm_switch_probability, tr.clutter_density_per_m2) == (
        "gnn", 0.99, 4, 6, 4, 10, 0.99, "reinit", "kf", (0.1, 3.0), 0.05, None)
    assert sc.targets.accel_sigma_mps2 == 0.1 and sc.targets.schedule == ()
    text = ("[agents.camera]\nidentities = false\ndetection_probability = 0.9\ndetection_probability_edge = 0.7\n"
            "false_alarms_per_footprint = 1\n[targets]\ncount = 3\nmax_speed_mps = [0, 10]\n"
            "[[targets.schedule]]\ntarget = 2\nleave_step = 150\n[[targets.schedule]]\ntarget = 1\n"
            "appear_step = 40\n[tracking]\nassociator = 'jpda'\nfilter = 'imm'\nclutter_density_per_m2 = 1e-5\n")
    rich = _load_text(tmp_path, text)
    cam = rich.agents.camera
    assert not cam.identities and cam.false_alarms_per_footprint == 1.0
    assert cam.detection_probability_at(0.0) == 0.9 and cam.detection_probability_at(1.0) == pytest.approx(0.7)
    assert cam.detection_probability_at(0.5) == pytest.approx(0.8)
    assert parse_scenario({}).agents.camera.detection_probability_at(1.0) == 1.0
    t = rich.targets
    assert [(e.target, e.appear_step, e.leave_step) for e in t.schedule] == [(2, 0, 150), (1, 40, None)]
    assert t.speed_of(0) == 0.0 and t.speed_of(2) == 0.0
    path = tmp_path / "back.toml"
    dump_scenario(rich, path)
    assert load_scenario(path) == rich
    with pytest.raises(ScenarioError, match="targets.schedule"):
        rich.with_overrides(targets=2)  # the schedule names target 2


def test_static_route_and_zero_speed_bounds_are_accepted(tmp_path):
    sc = _load_text(tmp_path, "[targets]\nmode = 'scripted'\ncount = 1\n[[targets.routes]]\n"
                              "waypoints_m = [[0, 1000], [100, 1000]]\nspeed_mps = 0\n")
    assert sc.targets.routes[0].speed_mps == 0.0
