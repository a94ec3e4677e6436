"""Static targets, scheduled appearance and leaving, and what the world reports of them
(issue 12): a target not present is in no Truth and never detected; the Truth says which
target each detection is."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from common import codec
from common.config import RouteConfig, TargetSchedule, TargetsConfig, load_scenario, parse_scenario
from common.messages import UNKNOWN_TARGET
from common.rng import stream
from world import core
from world import truth as tr

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"
CLUTTER = Path(__file__).resolve().parents[1] / "experiments" / "scenarios" / "clutter.toml"


def small(**targets):
    sc = load_scenario(SMALL)
    return dataclasses.replace(sc, targets=dataclasses.replace(sc.targets, **targets))


def run_targets(sc, steps, seed=3):
    rng = stream(seed, "world", "truth")
    targets, progress = tr.init_targets(sc, stream(seed, "world", "init"))
    out = [targets]
    for _ in range(steps):
        targets, progress = tr.step_targets(targets, progress, sc, rng)
        out.append(targets)
    return out


def test_a_random_target_with_speed_bound_0_stays_put_and_the_others_move_as_before():
    moving = run_targets(small(count=3, max_speed_mps=(4.0, 8.0, 6.0), accel_sigma_mps2=0.5), 200)
    static = run_targets(small(count=3, max_speed_mps=(4.0, 0.0, 6.0), accel_sigma_mps2=0.5), 200)
    start = static[0][1]
    assert start[2:].tolist() == [0.0, 0.0]
    for k, (m, s) in enumerate(zip(moving, static)):
        assert np.array_equal(s[1], start), k
        if k > 0:
            assert np.array_equal(s[0], m[0]) and np.array_equal(s[2], m[2])  # same draws, same paths
    assert not np.array_equal(moving[-1][1], moving[0][1])


def test_a_scripted_route_at_speed_0_sits_on_its_first_waypoint():
    sc = small(count=1, mode="scripted", routes=(RouteConfig(waypoints_m=((100.0, -50.0), (300.0, 200.0)),
                                                             speed_mps=0.0),))
    for targets in run_targets(sc, 30):
        assert targets[0].tolist() == [100.0, -50.0, 0.0, 0.0]


def test_present_targets_follow_the_schedule():
    sc = small(count=3, schedule=(TargetSchedule(target=0, appear_step=5), TargetSchedule(target=2, leave_step=8)))
    targets = {0: np.zeros(4), 1: np.ones(4), 2: np.full(4, 2.0)}
    assert sorted(tr.present_targets(targets, 0, sc)) == [1, 2]
    assert sorted(tr.present_targets(targets, 5, sc)) == [0, 1, 2]
    assert sorted(tr.present_targets(targets, 8, sc)) == [0, 1]
    assert tr.present_targets(targets, 8, sc)[1] is targets[1]
    assert tr.present_targets(targets, 3, small(count=3)) == targets


def _world_run(sc, steps, park_on=None):
    """Lockstep world steps with every agent alive; ``park_on``: agent uav_0 is placed on
    that target each step (so its camera would see it if it were there)."""
    streams = core.world_streams(sc)
    state = core.new_world(sc, streams.init)
    alive = set(sc.agent_ids())
    out = []
    for k in range(steps):
        if park_on is not None:
            agents = dict(state.truth.agents)
            agents["uav_0"] = np.concatenate([state.truth.targets[park_on][:2], [0.0, 0.0]])
            state = dataclasses.replace(state, truth=dataclasses.replace(state.truth, agents=agents))
        state, senses = core.sense(state, alive, streams.cameras)
        state, truth = core.advance(state, alive, streams.truth)
        out.append((senses, truth))
    return out


def test_a_target_absent_is_in_no_truth_and_never_detected():
    sc = small(count=2, schedule=(TargetSchedule(target=1, appear_step=10, leave_step=20),))
    for k, (senses, truth) in enumerate(_world_run(sc, 30, park_on=1)):
        present = 10 <= k < 20
        assert sorted(truth.target_states) == ([0, 1] if present else [0]), k
        seen = {d.target_id for d in senses["uav_0"].detections}
        assert (1 in seen) == present, k
        assert truth.detection_truth["uav_0"] == tuple(d.target_id for d in senses["uav_0"].detections)


def test_the_truth_names_the_target_of_every_detection_without_identities():
    sc = load_scenario(CLUTTER).with_overrides(steps=60)
    runs = _world_run(sc, 60, park_on=0)
    n_true = n_false = 0
    for k, (senses, truth) in enumerate(runs):
        assert sorted(truth.detection_truth) == sorted(senses) == sorted(truth.roster)
        for a, sense in senses.items():
            ids = truth.detection_truth[a]
            assert len(ids) == len(sense.detections)
            assert all(d.target_id == UNKNOWN_TARGET and d.index == i for i, d in enumerate(sense.detections))
            for d, tid in zip(sense.detections, ids):
                if tid == UNKNOWN_TARGET:
                    n_false += 1
                else:
                    n_true += 1
                    assert tid in truth.target_states
                    err = np.subtract(d.position_m, truth.target_states[tid][:2])
                    assert np.hypot(*err) < 8 * np.sqrt(d.variance_m2)
        back = codec.decode(codec.encode(truth), "truth")
        assert back.detection_truth == truth.detection_truth
        for a, s in senses.items():
            assert codec.decode(codec.encode(s), "sense").detections == s.detections
        assert (2 in truth.target_states) == (k >= 40)
    # uav_0 sits on static target 0: P_D 0.9 at the centre; about 1 false alarm per footprint
    assert n_true > 45 and 0.6 * 4 * 60 < n_false < 1.4 * 4 * 60
    statics = [truth.target_states[0] for _, truth in runs]
    assert all(np.array_equal(s, statics[0]) for s in statics)


def test_the_clutter_scenario_loads_and_the_world_runs_it_to_the_end():
    sc = load_scenario(CLUTTER)
    assert sc.name == "clutter" and sc.agents.count == 4 and sc.targets.count == 4
    cam = sc.agents.camera
    assert (cam.identities, cam.detection_probability, cam.detection_probability_edge,
            cam.false_alarms_per_footprint) == (False, 0.9, 0.7, 1.0)
    assert [sc.targets.speed_of(i) for i in range(4)] == [0.0, 0.0, 5.0, 10.0]
    assert {e.target: (e.appear_step, e.leave_step) for e in sc.targets.schedule} == {2: (40, None), 3: (0, 150)}
    runs = _world_run(sc, sc.steps)
    present = [sorted(truth.target_states) for _, truth in runs]
    assert present[0] == present[39] == [0, 1, 3] and present[40] == present[149] == [0, 1, 2, 3]
    assert present[150] == present[-1] == [0, 1, 2]


def test_the_cli_finds_the_clutter_scenario():
    from experiments.catalog import builtin_names, scenario_file

    assert "clutter" in builtin_names()
    assert load_scenario(scenario_file("clutter")) == load_scenario(CLUTTER)
