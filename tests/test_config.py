"""Scenario files: defaults, round trip, and errors that name file, field and value."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from common.config import (CostWeights, Scenario, ScenarioError, dump_scenario, load_scenario,
                           parse_scenario, scenario_to_dict)

DEFAULT = Path(__file__).resolve().parents[1] / "experiments" / "scenarios" / "default.toml"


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
])
def test_bad_fields_name_file_field_and_value(tmp_path, text, field, value):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert str(path) in msg and field in msg and value in msg, msg
    assert info.value.field_path == field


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
