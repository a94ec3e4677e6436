"""Truth dynamics (thesis 3.3-3.5): targets, scripted routes, agents, determinism."""

import dataclasses
import math

import numpy as np
import pytest

from common.config import (AgentsConfig, NoFlyZone, RegionConfig, RouteConfig, Scenario,
                           TargetsConfig)
from common.grid import points_in_polygon
from common.rng import stream
from world import truth as tr

# non-square region: x in [-500, 700], y in [100, 400]
REGION = RegionConfig(name="main", center_m=(100.0, 250.0), size_m=(1200.0, 300.0), grid=(120, 30))
ZONE = NoFlyZone("zone", ((-100.0, 150.0), (300.0, 150.0), (300.0, 350.0), (-100.0, 350.0)))


def scenario(**changes):
    base = Scenario(regions=(REGION,), no_fly_zones=(ZONE,),
                    agents=AgentsConfig(count=5, max_speed_mps=(30.0, 40.0), max_accel_mps2=5.0, walls="stop"),
                    targets=TargetsConfig(count=4, max_speed_mps=(5.0, 10.0), accel_sigma_mps2=0.5, walls="bounce"))
    return dataclasses.replace(base, **changes)


def init(s, seed=1):
    return tr.init_truth(s, stream(seed, "world", "targets"), stream(seed, "world", "agents"))


def inside(state, s):
    x0, x1, y0, y1 = s.regions[0].to_grid().bounds_m
    return x0 <= state[0] <= x1 and y0 <= state[1] <= y1


def test_random_targets_start_inside_below_their_speed():
    s = scenario()
    t = init(s)
    assert sorted(t.targets) == [0, 1, 2, 3] and t.step == 0 and t.route_progress_m == {}
    for i, st in t.targets.items():
        assert st.shape == (4,) and inside(st, s)
        assert 0 < math.hypot(st[2], st[3]) <= s.targets.speed_of(i)


def test_same_seed_same_world_and_streams_are_independent():
    s = scenario()
    a, b, c = init(s, 4), init(s, 4), init(s, 5)
    rng_a, rng_b = stream(4, "world", "targets", "noise"), stream(4, "world", "targets", "noise")
    for k in range(20):
        a = tr.advance_truth(a, {"uav_0": np.array([1.0, 0.5])}, s, rng_a)
        b = tr.advance_truth(b, {"uav_0": np.array([1.0, 0.5])}, s, rng_b)
    for tid in a.targets:
        assert np.array_equal(a.targets[tid], b.targets[tid])
    for aid in a.agents:
        assert np.array_equal(a.agents[aid], b.agents[aid])
    assert not np.array_equal(init(s, 4).targets[0], c.targets[0])
    # more agents do not move the targets: they draw from their own stream
    more = scenario(agents=dataclasses.replace(s.agents, count=7))
    assert all(np.array_equal(init(more, 4).targets[i], init(s, 4).targets[i]) for i in range(4))
    # one Generator: the agents get a spawned child stream, the targets are unchanged
    one, one_more = (tr.init_truth(x, stream(4, "world", "targets")) for x in (s, more))
    assert all(np.array_equal(one.targets[i], init(s, 4).targets[i]) for i in range(4))
    assert all(np.array_equal(one.targets[i], one_more.targets[i]) for i in range(4))
    assert all(np.array_equal(one.agents[a], one_more.agents[a]) for a in one.agents)
    assert not np.array_equal(one.agents["uav_0"], init(s, 4).agents["uav_0"])


def test_targets_stay_inside_with_bounce_over_1000_steps():
    small = RegionConfig(name="main", center_m=(0.0, 0.0), size_m=(200.0, 60.0), grid=(20, 6))
    s = scenario(regions=(small,), no_fly_zones=(),
                 targets=TargetsConfig(count=5, max_speed_mps=(15.0, 25.0), accel_sigma_mps2=3.0))
    t = init(s)
    rng = stream(1, "world", "targets")
    closest = math.inf
    for _ in range(1000):
        t = tr.advance_truth(t, {}, s, rng)
        for i, st in t.targets.items():
            assert inside(st, s)
            assert math.hypot(st[2], st[3]) <= s.targets.speed_of(i) + 1e-9
            closest = min(closest, 100.0 - abs(st[0]), 30.0 - abs(st[1]))
    assert closest < 1.0  # the walls were actually reached


def test_target_noise_enters_through_b():
    # one step from rest with no walls in reach: w = B a, so dx = a dt^2/2 and dv = a dt
    s = scenario(dt_s=2.0, targets=TargetsConfig(count=1, max_speed_mps=(100.0,), accel_sigma_mps2=0.7))
    start = {0: np.array([100.0, 250.0, 0.0, 0.0])}
    new, _ = tr.step_targets(start, {}, s, np.random.default_rng(9))
    a = np.random.default_rng(9).standard_normal(2) * 0.7
    np.testing.assert_allclose(new[0], [100.0 + 2.0 * a[0], 250.0 + 2.0 * a[1], 2.0 * a[0], 2.0 * a[1]])


def test_scripted_targets_follow_their_route():
    routes = (RouteConfig(waypoints_m=((0.0, 200.0), (100.0, 200.0), (100.0, 250.0)), speed_mps=10.0, loop=True),
              RouteConfig(waypoints_m=((0.0, 300.0), (30.0, 340.0)), speed_mps=20.0, loop=False))
    s = scenario(targets=TargetsConfig(count=2, mode="scripted", routes=routes))
    t = init(s)
    np.testing.assert_allclose(t.targets[0], [0.0, 200.0, 10.0, 0.0])
    np.testing.assert_allclose(t.targets[1], [0.0, 300.0, 12.0, 16.0])
    rng = np.random.default_rng(0)
    for _ in range(12):
        t = tr.advance_truth(t, {}, s, rng)
    # 120 m along: 100 m on the first leg, 20 m up the second
    np.testing.assert_allclose(t.targets[0], [100.0, 220.0, 0.0, 10.0], atol=1e-9)
    # the second route is 50 m long and does not loop: it stops on its last waypoint
    np.testing.assert_allclose(t.targets[1], [30.0, 340.0, 0.0, 0.0])
    # loop length 100 + 50 + sqrt(100^2 + 50^2); 30 m past one lap is on the first leg again
    lap = 150.0 + math.hypot(100.0, 50.0)
    t2 = dataclasses.replace(t, route_progress_m={0: lap + 20.0, 1: 50.0})
    t2 = tr.advance_truth(t2, {}, s, rng)
    np.testing.assert_allclose(t2.targets[0], [30.0, 200.0, 10.0, 0.0], atol=1e-9)


def test_random_agents_start_at_rest_inside_and_clear_of_zones():
    s = scenario()
    for seed in range(5):
        t = init(s, seed)
        assert list(t.agents) == s.agent_ids()
        pts = np.array([st[:2] for st in t.agents.values()])
        for st in t.agents.values():
            assert inside(st, s) and st[2] == 0.0 and st[3] == 0.0
        verts = np.array(ZONE.vertices_m)
        assert not points_in_polygon(pts[:, 0], pts[:, 1], verts).any()
        # at least safety.separation_m from the zone's edges (rectangle: distance to its box)
        dx = np.maximum(np.maximum(-100.0 - pts[:, 0], pts[:, 0] - 300.0), 0)
        dy = np.maximum(np.maximum(150.0 - pts[:, 1], pts[:, 1] - 350.0), 0)
        assert (np.hypot(dx, dy) >= s.safety.separation_m).all()


def test_agents_start_at_listed_positions():
    pos = ((0.0, 120.0), (600.0, 390.0), (-450.0, 200.0), (10.0, 110.0), (20.0, 130.0))
    s = scenario(agents=dataclasses.replace(scenario().agents, start="list", start_positions_m=pos))
    t = init(s)
    for aid, p in zip(s.agent_ids(), pos):
        np.testing.assert_array_equal(t.agents[aid], [p[0], p[1], 0.0, 0.0])
    bad = scenario(agents=dataclasses.replace(s.agents, start_positions_m=((0.0, 0.0),) + pos[1:]))
    with pytest.raises(ValueError, match="outside region"):
        init(bad)


def test_agents_take_their_clamped_input_and_missing_input_is_zero():
    pos = ((0.0, 120.0), (600.0, 390.0), (-450.0, 200.0), (10.0, 110.0), (20.0, 130.0))
    s = scenario(agents=dataclasses.replace(scenario().agents, start="list", start_positions_m=pos))
    t = init(s)
    # dt = 1: x += u dt^2/2, v += u dt; uav_1: |(-6, -8)| = 10 clamped to 5 -> (-3, -4)
    t1 = tr.advance_truth(t, {"uav_0": np.array([1.0, 0.5]), "uav_1": np.array([-6.0, -8.0])}, s,
                          np.random.default_rng(0))
    np.testing.assert_allclose(t1.agents["uav_0"], [0.5, 120.25, 1.0, 0.5])
    np.testing.assert_allclose(t1.agents["uav_1"], [598.5, 388.0, -3.0, -4.0])
    np.testing.assert_array_equal(t1.agents["uav_2"], t.agents["uav_2"])
    assert t1.step == 1 and t.step == 0
    np.testing.assert_array_equal(t.agents["uav_0"], [0.0, 120.0, 0.0, 0.0])  # old state untouched


def test_agent_speed_bound_and_stop_at_walls():
    s = scenario()
    t = dataclasses.replace(init(s), agents={"uav_0": np.array([650.0, 380.0, 0.0, 0.0]),
                                             "uav_1": np.array([0.0, 120.0, 0.0, 0.0])})
    top = {"uav_0": 0.0, "uav_1": 0.0}
    for _ in range(40):
        t = tr.advance_truth(t, {"uav_0": np.array([5.0, 5.0]), "uav_1": np.array([-5.0, 0.0])}, s,
                             np.random.default_rng(0))
        for aid in top:
            top[aid] = max(top[aid], math.hypot(*t.agents[aid][2:]))
    # speed bounds cycle over agents: uav_0 30 m/s, uav_1 40 m/s, and both are reached
    assert top["uav_0"] <= 30.0 + 1e-9
    assert top["uav_1"] == pytest.approx(40.0)
    # uav_0 stopped in the corner (700, 400) with the normal velocities zeroed
    np.testing.assert_allclose(t.agents["uav_0"], [700.0, 400.0, 0.0, 0.0])
    assert t.agents["uav_1"][0] == -500.0 and t.agents["uav_1"][2] == 0.0


def test_unknown_inputs():
    s = scenario()
    t = init(s)
    t2 = dataclasses.replace(t, agents={a: v for a, v in t.agents.items() if a != "uav_2"})
    with pytest.raises(KeyError, match="uav_2"):
        tr.advance_truth(t2, {"uav_2": np.zeros(2)}, s, np.random.default_rng(0))
    with pytest.raises(ValueError, match="uav_0"):
        tr.advance_truth(t2, {"uav_0": np.array([1.0, math.nan])}, s, np.random.default_rng(0))
