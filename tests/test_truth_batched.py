"""The batched truth step (all targets, all agents in one numpy pass) is bit for bit the
one-object step in matrix form (``reference.motion_reference.step``) with
:func:`world.truth.target_limits` / :func:`world.truth.agent_limits`."""

import dataclasses

import numpy as np
import pytest

from common.config import AgentsConfig, RegionConfig, RouteConfig, Scenario, TargetSchedule, TargetsConfig
from common.motion import clamp_input, transition
from reference.motion_reference import step as motion_step
from world import truth as tr

# x in [-100, 100], y in [-30, 30]: small, so that walls are hit every few steps
REGION = RegionConfig(name="main", center_m=(0.0, 0.0), size_m=(200.0, 60.0), grid=(20, 6))


def scenario(dt_s=1.0, walls="bounce", agent_walls="stop", n_targets=7, n_agents=6, speeds=(15.0, 0.0, 25.0, 8.0)):
    return Scenario(regions=(REGION,), no_fly_zones=(), dt_s=dt_s,
                    agents=AgentsConfig(count=n_agents, max_speed_mps=(30.0, 12.0, 50.0), max_accel_mps2=5.0,
                                        walls=agent_walls),
                    targets=TargetsConfig(count=n_targets, max_speed_mps=speeds, accel_sigma_mps2=3.0, walls=walls))


def reference_targets(targets, sc, rng):
    """The one-target-at-a-time step (the code before batching)."""
    _, b = transition(sc.dt_s)
    out = {}
    for i, tid in enumerate(sc.target_ids()):
        w = b @ (rng.standard_normal(2) * sc.targets.accel_sigma_mps2)
        if sc.targets.speed_of(i) == 0.0:
            out[tid] = np.array(targets[tid], dtype=float)
            continue
        out[tid] = motion_step(targets[tid], np.zeros(2), sc.dt_s, tr.target_limits(sc, i), noise=w)
    return out


def reference_agents(agents, inputs, sc):
    return {a: motion_step(agents[a], np.asarray(inputs.get(a, np.zeros(2)), dtype=float), sc.dt_s,
                           tr.agent_limits(sc, a)) for a in agents}


def same_bits(a: dict, b: dict) -> bool:
    """Equal keys in the same order and equal float64 bit patterns (so -0.0 != 0.0)."""
    return list(a) == list(b) and all(np.asarray(a[k], dtype=float).tobytes() == b[k].tobytes() for k in a)


@pytest.mark.parametrize("dt_s", [1.0, 0.1, 0.37])
@pytest.mark.parametrize("walls", ["bounce", "stop", "none"])
def test_targets_step_bit_for_bit_as_one_at_a_time(dt_s, walls):
    sc = scenario(dt_s=dt_s, walls=walls)
    targets, _ = tr.init_targets(sc, np.random.default_rng(3))
    ref = {k: v.copy() for k, v in targets.items()}
    rng, rng_ref = np.random.default_rng(11), np.random.default_rng(11)
    walls_hit = 0
    for _ in range(300):
        targets, progress = tr.step_targets(targets, {}, sc, rng)
        ref = reference_targets(ref, sc, rng_ref)
        assert progress == {} and same_bits(targets, ref)
        walls_hit += sum(abs(s[0]) >= 99.0 or abs(s[1]) >= 29.0 for s in targets.values())
    assert rng.random() == rng_ref.random()  # the same draws, no more
    assert walls_hit > 0 or walls == "none"
    # the static target (speed bound 0) never moved, the others did
    assert not np.array_equal(targets[0], tr.init_targets(sc, np.random.default_rng(3))[0][0])
    np.testing.assert_array_equal(targets[1], tr.init_targets(sc, np.random.default_rng(3))[0][1])


def test_targets_over_their_speed_bound_and_with_zero_velocity_components():
    sc = scenario(dt_s=0.5, n_targets=4, speeds=(5.0, 10.0, 20.0, 40.0))
    # velocities over the bound, a zero component, signed zeros
    targets = {0: np.array([10.0, -5.0, 30.0, 40.0]), 1: np.array([-99.9, 29.9, -0.0, 0.0]),
               2: np.array([-0.0, -0.0, -0.0, -0.0]), 3: np.array([99.0, -29.0, 200.0, -0.0])}
    rng, rng_ref = np.random.default_rng(5), np.random.default_rng(5)
    nxt, _ = tr.step_targets(targets, {}, sc, rng)
    assert same_bits(nxt, reference_targets(targets, sc, rng_ref))
    assert np.hypot(nxt[0][2], nxt[0][3]) <= 5.0 + 1e-12
    # without noise, the signed zeros are the reference's too
    calm = dataclasses.replace(sc, targets=dataclasses.replace(sc.targets, accel_sigma_mps2=0.0))
    nxt, _ = tr.step_targets(targets, {}, calm, np.random.default_rng(1))
    assert same_bits(nxt, reference_targets(targets, calm, np.random.default_rng(1)))


def test_targets_step_refuses_a_missing_or_misshapen_state():
    sc = scenario(n_targets=2)
    with pytest.raises(KeyError, match="target 1 has no state"):
        tr.step_targets({0: np.zeros(4)}, {}, sc, np.random.default_rng(0))
    with pytest.raises(ValueError, match="shape"):
        tr.step_targets({0: np.zeros(4), 1: np.zeros(3)}, {}, sc, np.random.default_rng(0))
    assert tr.step_targets({}, {}, scenario(n_targets=0), np.random.default_rng(0)) == ({}, {})


@pytest.mark.parametrize("dt_s", [1.0, 0.1, 0.37])
@pytest.mark.parametrize("walls", ["stop", "bounce", "none"])
def test_agents_step_bit_for_bit_as_one_at_a_time(dt_s, walls):
    sc = scenario(dt_s=dt_s, agent_walls=walls)
    # at rest on both sides of 0 (signed zeros from 0 * x), near and on the walls
    agents = {"uav_0": np.array([-50.0, -10.0, 0.0, 0.0]), "uav_1": np.array([40.0, 20.0, 0.0, 0.0]),
              "uav_2": np.array([-0.0, -0.0, -0.0, -0.0]), "uav_3": np.array([99.0, -29.0, 20.0, -15.0]),
              "uav_4": np.array([0.0, 0.0, 60.0, 0.0]), "uav_5": np.array([-0.0, 5.0, 1.0, -0.0])}
    ref = {k: v.copy() for k, v in agents.items()}
    rng = np.random.default_rng(2)
    for k in range(200):
        # inputs over the bound, under it, zero, missing, signed zeros
        inputs = {"uav_0": rng.normal(0.0, 6.0, 2), "uav_1": np.zeros(2), "uav_2": np.array([-0.0, -0.0]),
                  "uav_3": np.array([-0.0, 0.0]),
                  "uav_4": rng.normal(0.0, 2.0, 2) * (k % 3), "uav_5": [float(k % 5), -2.0]}
        agents = tr.step_agents(agents, inputs, sc)
        ref = reference_agents(ref, inputs, sc)
        assert same_bits(agents, ref), k


def test_agents_step_of_a_subset_keeps_its_order_and_each_agents_limits():
    sc = scenario()
    agents = {"uav_4": np.array([0.0, 0.0, 45.0, 0.0]), "uav_1": np.array([0.0, 0.0, 45.0, 0.0])}
    out = tr.step_agents(agents, {"uav_1": np.array([9.0, 9.0])}, sc)
    assert list(out) == ["uav_4", "uav_1"] and same_bits(out, reference_agents(agents, {"uav_1": [9.0, 9.0]}, sc))
    # uav_4 is bound to 12 m/s (the second speed, cycled), uav_1 to 12 too, both start at 45
    assert np.hypot(*out["uav_4"][2:]) == pytest.approx(12.0)
    np.testing.assert_allclose(clamp_input(np.array([9.0, 9.0]), 5.0), np.full(2, 5.0 / np.sqrt(2.0)))
    assert tr.step_agents({}, {}, sc) == {}


@pytest.mark.parametrize("bad", [np.zeros((2, 1)), np.zeros(3), [1.0], [np.nan, 0.0], [0.0, np.inf]])
def test_agents_step_names_the_agent_of_a_bad_input(bad):
    sc = scenario()
    agents = {"uav_0": np.zeros(4), "uav_1": np.zeros(4)}
    with pytest.raises(ValueError, match="input of uav_1: must be 2 finite numbers"):
        tr.step_agents(agents, {"uav_0": np.ones(2), "uav_1": bad}, sc)


def test_agents_step_refuses_agents_the_scenario_does_not_have():
    sc = scenario(n_agents=2)
    with pytest.raises(KeyError, match="unknown agent 'uav_7'"):
        tr.step_agents({"uav_0": np.zeros(4), "uav_7": np.zeros(4)}, {}, sc)
    with pytest.raises(KeyError, match="not live"):
        tr.step_agents({"uav_0": np.zeros(4)}, {"uav_1": np.zeros(2)}, sc)


def test_scripted_routes_are_unchanged_by_the_cached_geometry():
    routes = (RouteConfig(waypoints_m=((0.0, 0.0), (50.0, 0.0), (50.0, 20.0)), speed_mps=7.0),
              RouteConfig(waypoints_m=((-10.0, 5.0),), speed_mps=3.0))
    sc = dataclasses.replace(scenario(n_targets=2), targets=TargetsConfig(count=2, mode="scripted", routes=routes))
    targets, progress = tr.init_targets(sc, np.random.default_rng(0))
    for _ in range(30):
        targets, progress = tr.step_targets(targets, progress, sc, np.random.default_rng(0))
    # 210 m along a loop of 70 + 53.85 m: 86.15 m into the second lap, 16.15 m down its closing leg
    closing = np.hypot(50.0, 20.0)
    frac = (210.0 - (70.0 + closing) - 70.0) / closing
    assert progress[0] == pytest.approx(210.0 - (70.0 + closing))
    np.testing.assert_allclose(targets[0], [50.0 - 50.0 * frac, 20.0 - 20.0 * frac, -50.0 / closing * 7.0,
                                            -20.0 / closing * 7.0], atol=1e-9)
    np.testing.assert_array_equal(targets[1], [-10.0, 5.0, 0.0, 0.0])


def _present(sc, target_id: int, step: int) -> bool:
    """The schedule's rule: a target's first entry decides, present for appear_step <= step < leave_step."""
    entry = next((e for e in sc.targets.schedule if e.target == target_id), None)
    return entry is None or (entry.appear_step <= step and (entry.leave_step is None or step < entry.leave_step))


def test_present_targets_reads_each_targets_first_window():
    sc = scenario(n_targets=3)
    sched = (TargetSchedule(target=0, appear_step=5), TargetSchedule(target=2, appear_step=0, leave_step=3))
    sc = dataclasses.replace(sc, targets=dataclasses.replace(sc.targets, schedule=sched))
    targets = {i: np.full(4, float(i)) for i in range(3)}
    for step in range(8):
        got = tr.present_targets(targets, step, sc)
        assert list(got) == [i for i in range(3) if _present(sc, i, step)]
        assert all(got[i] is targets[i] for i in got)
