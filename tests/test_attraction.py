"""Target attraction (eq. 4.9): the amplitude rules and the tracked-well-enough gate (issue 12, item 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.control import controller as C
from common.config import ControllerGains, CostWeights
from common.grid import Grid
from common.motion import MotionLimits, WallMode
from reference.planner_reference import plan_naive

GRID = Grid(x0_m=-600.0, y0_m=0.0, dx_m=20.0, dy_m=25.0, nx=60, ny=40)
LIMITS = MotionLimits(max_speed_mps=30.0, max_accel_mps2=5.0, walls=WallMode.STOP, bounds_m=GRID.bounds_m)
HW = np.array([90.0, 60.0])
S0 = C.tracked_sigma(HW, 1.0 / 3.0)   # (30, 20)


def test_mean_rule_by_hand_for_one_target():
    p = np.diag([1.0, 4.0, 0.25, 0.25])
    b = C.predict_target([0.0, 500.0, 2.0, -1.0], p, GRID, horizon_s=5.0, dt_s=1.0, accel_sigma_mps2=0.0,
                         amplitude_rule="mean")
    # P = F^5 P F^5T: P_xx = 1 + 25 * 0.25, P_yy = 4 + 25 * 0.25
    sd = np.sqrt([7.25, 10.25, 0.25, 0.25])
    assert b.amplitude == pytest.approx(math.sqrt(sd.mean()), rel=1e-12)
    norm = C.predict_target([0.0, 500.0, 2.0, -1.0], p, GRID, 5.0, 1.0, 0.0, amplitude_rule="norm")
    assert norm.amplitude == pytest.approx(math.sqrt(np.linalg.norm(sd)), rel=1e-12)
    # the mean's sqrt over the norm's: between sqrt(1/4) and sqrt(1/2)
    assert 0.5 <= b.amplitude / norm.amplitude <= math.sqrt(0.5)
    term = C.target_attraction(GRID, [b])
    i, j = GRID.cell_of(10.0, 495.0)
    dx, dy = GRID.x_centers_m[j] - 10.0, GRID.y_centers_m[i] - 495.0
    # C_targets = -a exp(-dx^2/2s_x^2 - dy^2/2s_y^2), sigmas floored at one cell (20, 25)
    assert term[i, j] == pytest.approx(-b.amplitude * math.exp(-0.5 * ((dx / 20.0) ** 2 + (dy / 25.0) ** 2)))


def test_gate_by_hand():
    sd = np.array([[30.0, 10.0, 1.0, 1.0],     # r = 1: tracked well enough
                   [45.0, 10.0, 1.0, 1.0],     # r = 1.5: half
                   [90.0, 70.0, 4.0, 4.0]])    # r = 3.5: full, position sigmas capped at s_0
    a = C.target_amplitude(sd, amplitude_rule="mean", tracked_sigma_m=S0)
    assert a[0] == 0.0
    assert a[1] == pytest.approx(0.5 * math.sqrt((30.0 + 10.0 + 2.0) / 4))
    assert a[2] == pytest.approx(math.sqrt((30.0 + 20.0 + 8.0) / 4))
    np.testing.assert_array_equal(C.target_amplitude(sd, amplitude_rule="norm"),
                                  np.sqrt(np.linalg.norm(sd, axis=1)))
    assert C.tracked_sigma(HW, 0.0) is None and C.tracked_sigma(None, 1.0 / 3.0) is None
    with pytest.raises(ValueError, match="amplitude_rule"):
        C.target_amplitude(sd, amplitude_rule="max")


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 300.0), min_size=4, max_size=4), st.lists(st.floats(0.0, 100.0), min_size=4,
       max_size=4), st.sampled_from(C.AMPLITUDE_RULES))
def test_a_smaller_covariance_never_attracts_more(sd, extra, rule):
    small = np.array(sd)
    big = small + np.array(extra)
    for s0 in (None, S0):
        a_small = C.target_amplitude(small[None], amplitude_rule=rule, tracked_sigma_m=s0)[0]
        a_big = C.target_amplitude(big[None], amplitude_rule=rule, tracked_sigma_m=s0)[0]
        assert a_small <= a_big + 1e-12
    # never above the rule's value at s_0, and zero when tracked well enough
    gated = C.target_amplitude(big[None], amplitude_rule=rule, tracked_sigma_m=S0)[0]
    assert gated <= C.target_amplitude(np.array([[*S0, *big[2:]]]), amplitude_rule=rule)[0] + 1e-12
    if np.all(small[:2] <= S0):
        assert C.target_amplitude(small[None], amplitude_rule=rule, tracked_sigma_m=S0)[0] == 0.0


def _case(cov, rule, fraction=0.0, hw=None):
    """Explored everywhere (K = 2) but one unexplored patch far from a target with covariance
    ``cov``: ``plan``'s arguments with the amplitude ``rule``, the gate's ``fraction`` and the
    own camera's half widths ``hw`` (None: no gate)."""
    base = C.base_map(GRID, GRID.center_m)
    k = np.full(GRID.shape, 2.0)
    k[30:34, 5:9] = 0.0
    target = C.Target(np.array([200.0, 300.0, 0.0, 0.0]), cov)
    w = CostWeights(agent_repulsion=0.0, waypoint_repulsion=0.0, state_deviation=0.0, base_multiplier=0.0)
    gains = ControllerGains(target_amplitude=rule, tracked_sigma_fraction=fraction)
    cfg = C.PlanConfig(weights=w, gains=gains, dt_s=1.0, target_accel_sigma_mps2=0.1, camera_half_width_m=hw)
    return C.Own(np.array([0.0, 500.0, 0.0, 0.0]), LIMITS), [], [target], C.Maps(k, base), cfg


WELL, LOST = np.diag([4.0, 4.0, 0.01, 0.01]), np.diag([60.0 ** 2, 40.0 ** 2, 1.0, 1.0])


@pytest.mark.parametrize("rule", C.AMPLITUDE_RULES)
def test_a_well_tracked_target_attracts_less_than_unexplored_space(rule):
    gated = _case(WELL, rule, 1.0 / 3.0, tuple(HW))
    k = gated[3].knowledge
    assert np.all(C.cost_terms(*gated)["targets"] == 0.0)
    for fn in (C.plan, plan_naive):
        res = fn(*gated)
        i, j = GRID.cell_of(*res.waypoint_m)
        assert k[i, j] == 0.0                 # the unexplored patch wins
        # without the gate the same well-tracked target wins (eq. 4.9 alone)
        ungated = fn(*_case(WELL, rule))
        assert np.linalg.norm(ungated.waypoint_m - [200.0, 300.0]) < 30.0
        # a target whose position sigma left the footprint's third attracts again
        res = fn(*_case(LOST, rule, 1.0 / 3.0, tuple(HW)))
        assert np.linalg.norm(res.waypoint_m - [200.0, 300.0]) < 30.0
    # the gate's fraction 0 is no gate
    np.testing.assert_array_equal(C.cost_terms(*_case(WELL, rule, 0.0, tuple(HW)))["targets"],
                                  C.cost_terms(*_case(WELL, rule))["targets"])
    assert C.cost_terms(*_case(WELL, rule))["targets"].min() < 0.0


@pytest.mark.parametrize("rule", C.AMPLITUDE_RULES)
def test_fast_and_reference_planners_agree_with_the_gate(rule):
    rng = np.random.default_rng(7)
    grid = Grid.from_region((0.0, 1000.0), (2400.0, 1500.0), (160, 100))
    base = C.base_map(grid, grid.center_m)
    x0, x1, y0, y1 = grid.bounds_m
    gains = ControllerGains(target_amplitude=rule, tracked_sigma_fraction=1.0 / 3.0)
    cfg = C.PlanConfig(weights=CostWeights(), gains=gains, dt_s=1.0, target_accel_sigma_mps2=0.3,
                       camera_half_width_m=(100.0, 75.0))
    for _ in range(3):
        targets = [C.Target(np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), *rng.normal(0, 3, 2)]),
                            np.diag([rng.uniform(1, 6000)] * 2 + [rng.uniform(0.1, 20)] * 2)) for _ in range(6)]
        peers = [C.Peer(np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), 0.0, 0.0]),
                        np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)]), (100.0, 75.0)) for _ in range(3)]
        k = (rng.random(grid.shape) * 3).astype(np.float32)
        args = (C.Own(np.array([0.0, 1000.0, 1.0, 0.0]), MotionLimits(30.0, 5.0, WallMode.STOP, grid.bounds_m)),
                peers, targets, C.Maps(k, base), cfg)
        fast, naive = C.plan(*args, want_cost_map=True), plan_naive(*args, want_cost_map=True)
        tol = C.fast_tolerance(cfg.weights, len(peers), float(np.abs(naive.cost_map).max()))
        assert np.abs(fast.cost_map - naive.cost_map).max() <= tol
        i, j = grid.cell_of(*fast.waypoint_m)
        assert naive.cost_map[i, j] <= naive.cost_map[base.eligible].min() + 2 * tol
        assert fast.targets_mean == pytest.approx(naive.targets_mean, rel=1e-12)


def test_the_gains_choose_the_rule():
    norm = C.cost_terms(*_case(np.diag([400.0, 400.0, 1.0, 1.0]), "norm"))["targets"]
    mean = C.cost_terms(*_case(np.diag([400.0, 400.0, 1.0, 1.0]), "mean"))["targets"]
    assert mean.min() > norm.min()   # the mean pulls less
    assert ControllerGains().target_amplitude in C.AMPLITUDE_RULES
