"""Cost-map controller (thesis 4.1-4.3): each term by hand, waypoint rules, fast == the float64 reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.control import controller as C
from common.config import ControllerGains, CostWeights, NoFlyZone
from common.grid import Grid
from common.motion import MotionLimits, WallMode
from reference.planner_reference import plan_naive

# non-square cells and grid: 20 m x 25 m cells, nx = 60, ny = 40
GRID = Grid(x0_m=-600.0, y0_m=0.0, dx_m=20.0, dy_m=25.0, nx=60, ny=40)
CENTER = (0.0, 500.0)
ZERO = CostWeights(**{k: 0.0 for k in ("target_attraction", "region_exploration", "agent_repulsion",
                                       "waypoint_repulsion", "state_deviation", "base_multiplier")})
GAINS = ControllerGains()
LIMITS = MotionLimits(max_speed_mps=30.0, max_accel_mps2=5.0, walls=WallMode.STOP, bounds_m=GRID.bounds_m)
ZONE = NoFlyZone("box", ((200.0, 600.0), (400.0, 600.0), (400.0, 800.0), (200.0, 800.0)))


def cell(i, j, grid=GRID):
    return np.array([grid.x_centers_m[j], grid.y_centers_m[i]])


def inputs(k, state, peers, targets, base, weights, gains=GAINS, limits=LIMITS, dt_s=1.0, accel_sigma_mps2=0.3):
    """``plan``'s arguments: the own agent, peers, targets, maps and configuration."""
    cfg = C.PlanConfig(weights=weights, gains=gains, dt_s=dt_s, target_accel_sigma_mps2=accel_sigma_mps2)
    return C.Own(np.asarray(state, dtype=float), limits), peers, targets, C.Maps(k, base), cfg


def plan_both(*args):
    return C.plan(*args, want_cost_map=True), plan_naive(*args, want_cost_map=True)


# --------------------------------------------------------------------------- terms by hand


def test_base_map_is_normalised_distance_with_no_fly_zones():
    base = C.base_map(GRID, CENTER, [ZONE])
    top = 590.0 ** 2 + 487.5 ** 2
    i, j = 3, 5
    r = cell(i, j)
    assert base.values[i, j] == pytest.approx(((r[0] - 0.0) ** 2 + (r[1] - 500.0) ** 2) / top, rel=1e-12)
    assert base.values[~base.eligible].min() == C.NFZ_COST
    # the corner cells are the farthest: 1
    assert base.values[0, 0] == pytest.approx(1.0) and base.values[-1, -1] == pytest.approx(1.0)
    assert base.values[base.eligible].max() == pytest.approx(1.0)
    zi, zj = GRID.cell_of(300.0, 700.0)
    assert not base.eligible[zi, zj] and base.values[zi, zj] == C.NFZ_COST
    assert base.eligible[GRID.cell_of(100.0, 700.0)]
    flat = base.values.reshape(-1)
    np.testing.assert_allclose(flat[base.nfz_flat],
                               (base.x_part[None, :] + base.y_part[:, None]).reshape(-1)[base.nfz_flat]
                               + base.nfz_extra)
    with pytest.raises(ValueError, match="whole region"):
        C.base_map(GRID, CENTER, [NoFlyZone("all", ((-1e4, -1e4), (1e4, -1e4), (1e4, 1e4), (-1e4, 1e4)))])


def test_target_attraction_by_hand():
    blob = C.TargetBlob(position_m=np.array([10.0, 512.5]), sigma_m=np.array([40.0, 50.0]), amplitude=2.0,
                        velocity_mps=np.zeros(2))
    term = C.target_attraction(GRID, [blob])
    i, j = 22, 31
    dx, dy = GRID.x_centers_m[j] - 10.0, GRID.y_centers_m[i] - 512.5
    assert term[i, j] == pytest.approx(-2.0 * math.exp(-0.5 * ((dx / 40) ** 2 + (dy / 50) ** 2)), rel=1e-12)
    assert term.max() <= 0.0


def test_predicted_target_blob_by_hand():
    p = np.diag([1.0, 4.0, 0.25, 0.25])
    b = C.predict_target([0.0, 500.0, 2.0, -1.0], p, GRID, horizon_s=5.0, dt_s=1.0, accel_sigma_mps2=0.0,
                         amplitude_rule="mean")
    np.testing.assert_allclose(b.position_m, [10.0, 495.0])
    np.testing.assert_allclose(b.velocity_mps, [2.0, -1.0])
    # P_xx = 1 + 25 * 0.25 = 7.25 (< one cell: floored at dx = 20), P_yy = 4 + 6.25
    np.testing.assert_allclose(b.sigma_m, [20.0, 25.0])
    sd = np.sqrt([7.25, 10.25, 0.25, 0.25])
    # eq. 4.9 with the mean of the standard deviations, as the thesis's text says (the schema's default)
    assert GAINS.target_amplitude == "mean"
    assert b.amplitude == pytest.approx(math.sqrt(sd.mean()))
    wide = C.predict_target([0.0, 500.0, 0.0, 0.0], np.diag([900.0, 1600.0, 1, 1]), GRID, 0.0, 1.0, 0.3,
                             amplitude_rule="mean")
    np.testing.assert_allclose(wide.sigma_m, [30.0, 40.0])


def test_target_prediction_bounces_off_the_wall():
    # x: -594, -598, -602 -> reflected to -598 with vx = +4, -594, -590
    b = C.predict_target([-590.0, 500.0, -4.0, 0.0], np.eye(4), GRID, horizon_s=5.0, dt_s=1.0, accel_sigma_mps2=0.3,
                         amplitude_rule="mean")
    assert b.position_m[0] == pytest.approx(-590.0)
    assert b.velocity_mps[0] == pytest.approx(4.0)


def test_agent_repulsion_by_hand_and_capped():
    pos = cell(10, 20)
    term = C.agent_repulsion(GRID, [pos], [(100.0, 75.0)])
    assert term[10, 20] == C.REPULSION_CAP
    # 5 cells in x = 100 m = one half width: q = 1
    assert term[10, 25] == pytest.approx(1.0)
    # 3 cells in y = 75 m = one half width, 5 in x: q = 2
    assert term[13, 25] == pytest.approx(0.5)
    # q = (20/100)^2 = 0.04 < 0.1: capped
    assert term[10, 21] == C.REPULSION_CAP


def test_waypoint_repulsion_by_hand():
    wp = cell(10, 20)
    term = C.waypoint_repulsion(GRID, [wp], [(100.0, 75.0)])
    assert term[10, 20] == pytest.approx(1.0)
    assert term[13, 25] == pytest.approx(math.exp(-1.0))


def test_state_deviation_by_hand():
    term = C.state_deviation(GRID, cell(10, 20), 30.0)
    assert term[10, 20] == 0.0
    d2 = (5 * 20.0) ** 2 + (2 * 25.0) ** 2
    assert term[12, 25] == pytest.approx(1e-2 * d2 / (2 * 30.0 ** 2))


def test_weighted_sum_and_the_targets_mean():
    rng = np.random.default_rng(1)
    k = rng.random(GRID.shape)
    targets = [C.Target(np.array([0.0, 500.0, 1.0, 0.0]), np.diag([100.0, 100.0, 4.0, 4.0]))]
    w = CostWeights(target_attraction=2.0, region_exploration=0.5, agent_repulsion=0.0, waypoint_repulsion=0.0,
                    state_deviation=0.0, base_multiplier=1.5)
    base = C.base_map(GRID, CENTER)
    args = inputs(k, [0.0, 500.0, 0.0, 0.0], [], targets, base, w)
    terms = C.cost_terms(*args)
    blob = C.predict_target(*targets[0], GRID, 5.0, 1.0, 0.3, amplitude_rule=GAINS.target_amplitude)
    np.testing.assert_array_equal(terms["targets"], C.target_attraction(GRID, [blob]))
    np.testing.assert_array_equal(terms["region"], k)
    np.testing.assert_allclose(C.local_cost(terms, w), 1.5 * base.values + 0.5 * k + 2.0 * terms["targets"])
    # the plan's mean C_targets (eq. 4.10's second half) from its separable sums
    assert C.plan(*args).targets_mean == pytest.approx(terms["targets"].mean(), rel=1e-12)
    assert terms["targets"].mean() < 0.0


# --------------------------------------------------------------------------- waypoint and input


def test_zero_cost_picks_the_first_cell_and_input_is_eq_4_1():
    base = C.base_map(GRID, CENTER)
    state = np.array([100.0, 400.0, 3.0, -2.0])
    res = C.plan(*inputs(np.zeros(GRID.shape), state, [], [], base, ZERO))
    np.testing.assert_array_equal(res.waypoint_m, cell(0, 0))
    np.testing.assert_array_equal(res.gradient, [0.0, 0.0])
    u = 0.4 * (cell(0, 0) - state[:2] - 2.0 * state[2:])
    np.testing.assert_allclose(res.u_mps2, u * 5.0 / np.linalg.norm(u))


def test_gradient_term_descends_the_cost():
    """K = a x (a ramp in x, weight 1): grad J = (a, 0) and u_grad = -K_grad (a, 0) (eq. 4.3)."""
    a = 1e-4
    k = np.broadcast_to(a * GRID.x_centers_m[None, :], GRID.shape).copy()
    w = CostWeights(**{**ZERO.__dict__, "region_exploration": 1.0})
    base = C.base_map(GRID, CENTER)
    state = np.array([0.0, 500.0, 0.0, 0.0])
    gains = ControllerGains(feedback_gain=0.0)
    for fn in (C.plan, plan_naive):
        res = fn(*inputs(k, state, [], [], base, w, gains))
        np.testing.assert_allclose(res.gradient, [a, 0.0], rtol=1e-4, atol=1e-9)
        np.testing.assert_allclose(res.u_mps2, [-2000.0 * a, 0.0], rtol=1e-4, atol=1e-6)
    far = C.plan(*inputs(k, [5000.0, 500.0, 0.0, 0.0], [], [], base, w, gains,
                         MotionLimits(30.0, 5.0, WallMode.NONE, GRID.bounds_m)))
    np.testing.assert_array_equal(far.gradient, [0.0, 0.0])  # predicted position outside the region


def test_input_is_clamped_to_the_max_acceleration():
    base = C.base_map(GRID, CENTER)
    res = C.plan(*inputs(np.zeros(GRID.shape), [500.0, 900.0, 0.0, 0.0], [], [], base, ZERO))
    assert np.linalg.norm(res.u_mps2) == pytest.approx(5.0)


def test_velocity_feedforward_uses_the_target_under_the_waypoint():
    base = C.base_map(GRID, CENTER)
    w = CostWeights(**{**ZERO.__dict__, "target_attraction": 4.0})
    target = (np.array([0.0, 500.0, 3.0, 1.0]), np.diag([25.0, 25.0, 1.0, 1.0]))
    state = np.array([-100.0, 450.0, 1.0, 0.0])
    gains = ControllerGains(velocity_feedforward=True, gradient_gain=0.0)
    for fn in (C.plan, plan_naive):
        res = fn(*inputs(np.zeros(GRID.shape), state, [], [target], base, w, gains))
        np.testing.assert_allclose(res.waypoint_velocity_mps, [3.0, 1.0])
        u = 0.4 * (res.waypoint_m - state[:2] + 2.0 * (np.array([3.0, 1.0]) - state[2:]))
        np.testing.assert_allclose(res.u_mps2, u * min(1.0, 5.0 / np.linalg.norm(u)))
    off = C.plan(*inputs(np.zeros(GRID.shape), state, [], [target], base, ZERO, gains))
    np.testing.assert_array_equal(off.waypoint_velocity_mps, [0.0, 0.0])  # waypoint (0, 0) is on no target


def test_waypoint_is_never_inside_a_no_fly_zone():
    base = C.base_map(GRID, CENTER, [ZONE])
    k = np.full(GRID.shape, 5.0)
    k[~base.eligible] = 0.0     # the unknown cells are all in the zone
    target = (np.array([300.0, 700.0, 0.0, 0.0]), np.diag([400.0, 400.0, 1.0, 1.0]))  # target in the zone
    for w in (CostWeights(), CostWeights(base_multiplier=0.0)):
        for state in ([300.0, 550.0, 0.0, 0.0], [300.0, 700.0, 0.0, 0.0], [-500.0, 100.0, 5.0, 5.0]):
            fast, naive = plan_both(*inputs(k, state, [], [target], base, w))
            for res in (fast, naive):
                i, j = GRID.cell_of(*res.waypoint_m)
                assert base.eligible[i, j], res.waypoint_m
            if w.base_multiplier == 0.0:
                # without the zone's cost the unrestricted minimum is in the zone: the rule mattered
                assert not base.eligible.reshape(-1)[int(np.argmin(naive.cost_map))]
                assert not base.eligible.reshape(-1)[int(np.argmin(fast.cost_map))]


def test_two_agents_with_repulsion_pick_different_waypoints():
    base = C.base_map(GRID, CENTER)
    k = np.ones(GRID.shape)
    target = (np.array([100.0, 500.0, 0.0, 0.0]), np.diag([900.0, 900.0, 4.0, 4.0]))
    a = np.array([0.0, 400.0, 0.0, 0.0])
    b = np.array([50.0, 400.0, 0.0, 0.0])
    alone = C.plan(*inputs(k, b, [], [target], base, CostWeights()))
    pa = C.plan(*inputs(k, a, [], [target], base, CostWeights()))
    np.testing.assert_array_equal(alone.waypoint_m, pa.waypoint_m)  # both want the target
    pb = C.plan(*inputs(k, b, [C.Peer(a, pa.waypoint_m, (100.0, 75.0))], [target], base, CostWeights()))
    assert not np.array_equal(pb.waypoint_m, pa.waypoint_m)


def test_same_inputs_give_the_same_outputs():
    rng = np.random.default_rng(3)
    args = random_case(rng, GRID, n_peers=5, n_targets=4)
    base = args[3].base
    one = C.plan(*args, want_cost_map=True)
    two = C.plan(*args, want_cost_map=True, workspace=C.Workspace(GRID))
    np.testing.assert_array_equal(one.cost_map, two.cost_map)
    np.testing.assert_array_equal(one.u_mps2, two.u_mps2)
    np.testing.assert_array_equal(one.waypoint_m, two.waypoint_m)
    assert base.values.flags.writeable is False


# --------------------------------------------------------------------------- fast == naive


def random_case(rng, grid, n_peers, n_targets, zones=()):
    base = C.base_map(grid, grid.center_m, zones)
    x0, x1, y0, y1 = grid.bounds_m

    def rs():
        return np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.normal(scale=5), rng.normal(scale=5)])

    k = (rng.random(grid.shape) * 3).astype(np.float32)
    peers = [C.Peer(rs(), rs()[:2], (rng.uniform(50, 150), rng.uniform(40, 120))) for _ in range(n_peers)]
    targets = [C.Target(rs(), np.diag([rng.uniform(1, 2000)] * 2 + [rng.uniform(0.1, 20)] * 2))
               for _ in range(n_targets)]
    return inputs(k, rs(), peers, targets, base, CostWeights(), limits=MotionLimits(30.0, 5.0, WallMode.STOP,
                                                                                   grid.bounds_m))


@pytest.mark.parametrize("shape", [(97, 61), (61, 97), (160, 100), (333, 211), (800, 500)])
def test_fast_plan_equals_naive_plan_within_the_stated_tolerance(shape):
    # (800, 500) is past C._FAR_MIN_CELLS: the wide repulsion terms go through the far field
    grid = Grid.from_region((0.0, 1000.0), (2400.0, 1500.0), shape)
    zone = NoFlyZone("airfield", ((480.0, 1210.0), (720.0, 1210.0), (720.0, 1390.0), (480.0, 1390.0)))
    rng = np.random.default_rng(shape[0])
    for n_peers, n_targets in ((0, 0), (1, 1), (7, 5), (19, 20)):
        args = random_case(rng, grid, n_peers, n_targets, zones=[zone])
        fast, naive = plan_both(*args)
        tol = C.fast_tolerance(args[4].weights, n_peers, float(np.abs(naive.cost_map).max()))
        assert np.abs(fast.cost_map - naive.cost_map).max() <= tol
        assert tol < 1e-2
        # the fast waypoint is a minimiser of the reference map up to the tolerance
        i, j = grid.cell_of(*fast.waypoint_m)
        assert naive.cost_map[i, j] <= naive.cost_map[args[3].base.eligible].min() + 2 * tol
        # gradient: a mean of central differences, so |d grad| <= tol / cell size per axis
        bound = tol / min(grid.dx_m, grid.dy_m)
        assert np.abs(fast.gradient - naive.gradient).max() <= bound
        if np.array_equal(fast.waypoint_m, naive.waypoint_m):
            assert np.abs(fast.u_mps2 - naive.u_mps2).max() <= GAINS.gradient_gain * bound * math.sqrt(2)


def test_exponential_sum_meets_its_relative_error_bound():
    for log2_ratio in (1, 2, 3, 10, 15):
        t, c, err = C.inverse_exp_sum(log2_ratio)
        u = np.geomspace(1.0, 2.0 ** log2_ratio, 20011)
        approx = np.exp(-np.outer(u, t)) @ c
        assert np.abs(approx * u - 1.0).max() <= C.REPULSION_RTOL
        assert err <= C.REPULSION_RTOL and np.all(c > 0)


# --------------------------------------------------------------------------- errors


def test_a_knowledge_map_off_the_base_maps_grid_is_refused():
    with pytest.raises(ValueError, match="not on the base map's grid"):
        C.plan(*inputs(np.zeros(GRID.shape), [0, 0, 0, 0], [], [], C.base_map(Grid(0, 0, 1, 1, 4, 3), (2, 1)), ZERO))


def test_plan_reports_the_mission_achievement_of_its_targets():
    rng = np.random.default_rng(5)
    args = random_case(rng, GRID, n_peers=2, n_targets=3)
    k = args[3].knowledge
    # C_global = K + C_targets (eq. 4.10), with the targets predicted as the plan predicts them
    terms = C.cost_terms(*args)
    mean = float((terms["region"] + terms["targets"]).mean())
    assert terms["targets"].min() < 0.0
    for fn in (C.plan, plan_naive):
        res = fn(*args)
        assert float(np.mean(k, dtype=np.float64)) + res.targets_mean == pytest.approx(mean, rel=1e-9)


# --------------------------------------------------------------------------- fast helpers


@pytest.mark.parametrize("walls", list(WallMode))
def test_own_prediction_equals_the_motion_model(walls):
    from common.motion import predict

    rng = np.random.default_rng(11)
    lim = MotionLimits(max_speed_mps=12.0, max_accel_mps2=5.0, walls=walls, bounds_m=GRID.bounds_m)
    for _ in range(200):
        x0, x1, y0, y1 = GRID.bounds_m
        s = np.array([rng.uniform(x0 - 50, x1 + 50), rng.uniform(y0 - 50, y1 + 50), *rng.normal(0, 15, 2)])
        u = rng.normal(0, 3, 2)
        got = C.predict_own(s, u, 5.0, 0.5, lim)
        np.testing.assert_allclose(got, predict(s, 5.0, 0.5, lim, u=u), rtol=1e-12, atol=1e-9)
        assert np.hypot(got[2], got[3]) <= 12.0 * (1 + 1e-12)


def test_local_gradient_is_the_mean_of_numpy_gradient():
    rng = np.random.default_rng(12)
    for h, w in ((2, 2), (2, 7), (5, 2), (9, 13)):
        cost = np.zeros(GRID.shape, dtype=np.float32)
        cost[10:10 + h, 20:20 + w] = rng.normal(size=(h, w))
        pos = np.array([GRID.x_centers_m[20] + (w - 1) * GRID.dx_m / 2, GRID.y_centers_m[10] + (h - 1) * GRID.dy_m / 2])
        half = (GRID.dx_m * (w - 1) / 2 + 1.0, GRID.dy_m * (h - 1) / 2 + 1.0)
        # a square window of radius r around pos: pick r covering exactly the block on the wider axis
        r = max(half)
        rows, cols = GRID.window(pos[0] - r, pos[0] + r, pos[1] - r, pos[1] + r)
        win = cost[rows, cols].astype(np.float64)
        gy, gx = np.gradient(win, GRID.dy_m, GRID.dx_m)
        np.testing.assert_allclose(C.local_gradient(GRID, cost, pos, r), [gx.mean(), gy.mean()], rtol=1e-12,
                                   atol=1e-15)


def test_exponential_sum_columns_by_formula():
    rng = np.random.default_rng(13)
    xs = GRID.x_centers_m
    pos, half = rng.uniform(-600, 600, 3), rng.uniform(50, 120, 3)
    t, c = np.array([0.01, 0.3, 2.0]), np.array([0.5, 1.5, 3.0])
    buf = np.empty((len(xs), 12), dtype=np.float32, order="F")
    C._exp_sum_columns(xs, pos, half, t, c, buf[:, 2:11])
    for k in range(3):
        for p in range(3):
            arg = np.minimum(t[k] * ((xs - pos[p]) / half[p]) ** 2, 36.0)
            # float32: the argument (<= 36) rounds to a few ulps, so the value to ~36 * 4 eps
            np.testing.assert_allclose(buf[:, 2 + 3 * k + p], c[k] * np.exp(-arg), rtol=2e-5)
