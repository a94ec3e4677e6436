"""Point-mass motion model (thesis 3.3, eq. 3.10) and its limits (3.3.4)."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.motion import (MotionLimits, WallMode, apply_limits, bounce_off_walls, bounce_off_walls_batch,
                           clamp_input, clamp_inputs, predict, predict_gaussian, predict_reflected, process_noise,
                           step, step_batch, transition)
from reference import motion_reference

BOUNDS = (0.0, 10.0, -5.0, 25.0)  # non-square: x in [0, 10], y in [-5, 25]


def limits(walls=WallMode.BOUNCE, speed=100.0, accel=100.0):
    return MotionLimits(max_speed_mps=speed, max_accel_mps2=accel, walls=walls, bounds_m=BOUNDS)


def test_transition_matrices_of_eq_3_10():
    f, b = transition(2.0)
    np.testing.assert_array_equal(f, [[1, 0, 2, 0], [0, 1, 0, 2], [0, 0, 1, 0], [0, 0, 0, 1]])
    # B = [dt^2/2 I; dt I] / m
    np.testing.assert_array_equal(b, [[2, 0], [0, 2], [2, 0], [0, 2]])
    _, b_heavy = transition(2.0, mass_kg=4.0)
    np.testing.assert_array_equal(b_heavy, [[0.5, 0], [0, 0.5], [0.5, 0], [0, 0.5]])


def test_step_hand_values():
    # x = 1 + 2*3 + 2*0.5 = 8, y = 2 + 2*(-1) + 2*(-1) = -2, vx = 3 + 2*0.5 = 4, vy = -1 - 2 = -3
    got = step(np.array([1.0, 2.0, 3.0, -1.0]), np.array([0.5, -1.0]), 2.0, limits(WallMode.NONE))
    np.testing.assert_allclose(got, [8.0, -2.0, 4.0, -3.0])
    # a forward push moves the object forward (the appendix's minus sign would not)
    pushed = step(np.array([5.0, 0.0, 0.0, 0.0]), np.array([1.0, 0.0]), 1.0, limits())
    np.testing.assert_allclose(pushed, [5.5, 0.0, 1.0, 0.0])


def test_noise_is_added_before_limits():
    got = step(np.array([5.0, 0.0, 0.0, 0.0]), np.zeros(2), 1.0, limits(speed=1.0),
               noise=np.array([0.1, 0.2, 3.0, 4.0]))
    np.testing.assert_allclose(got, [5.1, 0.2, 0.6, 0.8])  # speed 5 scaled to 1


def test_process_noise_hand_values():
    q = process_noise(1.0, 2.0)
    # Q = sigma^2 B B^T, B = [0.5 I; I]
    expected = 4.0 * np.array([[0.25, 0, 0.5, 0], [0, 0.25, 0, 0.5], [0.5, 0, 1, 0], [0, 0.5, 0, 1]])
    np.testing.assert_allclose(q, expected)


def test_input_is_clamped_to_its_norm():
    np.testing.assert_allclose(clamp_input(np.array([6.0, -8.0]), 5.0), [3.0, -4.0])
    np.testing.assert_allclose(clamp_input(np.array([0.3, 0.4]), 5.0), [0.3, 0.4])
    np.testing.assert_array_equal(clamp_input(np.array([1.0, 1.0]), 0.0), [0.0, 0.0])


def test_velocity_norm_never_above_bound_over_random_inputs():
    rng = np.random.default_rng(0)
    lim = limits(WallMode.BOUNCE, speed=3.0, accel=2.0)
    s = np.array([5.0, 10.0, 0.0, 0.0])
    for _ in range(2000):
        s = step(s, rng.normal(0, 5, 2), 1.0, lim, noise=rng.normal(0, 0.5, 4))
        assert math.hypot(s[2], s[3]) <= 3.0 * (1 + 1e-12)


def test_bounce_off_walls_reflects_and_keeps_inside():
    # x = 9.5 + 2 = 11.5 is 1.5 past the wall: reflected to 8.5, vx inverted
    got = step(np.array([9.5, 3.0, 2.0, 1.0]), np.zeros(2), 1.0, limits())
    np.testing.assert_allclose(got, [8.5, 4.0, -2.0, 1.0])
    # y below -5: reflected, vy inverted, vx unchanged
    got = step(np.array([4.0, -4.0, 1.0, -3.0]), np.zeros(2), 1.0, limits())
    np.testing.assert_allclose(got, [5.0, -3.0, 1.0, 3.0])
    rng = np.random.default_rng(1)
    lim = limits(WallMode.BOUNCE, speed=20.0)
    s = np.array([5.0, 0.0, 15.0, -12.0])
    for _ in range(2000):
        s = step(s, rng.normal(0, 20, 2), 1.0, lim)
        assert 0.0 <= s[0] <= 10.0 and -5.0 <= s[1] <= 25.0


def test_stop_at_walls_zeroes_the_normal_velocity():
    got = step(np.array([9.5, 3.0, 2.0, 1.0]), np.zeros(2), 1.0, limits(WallMode.STOP))
    np.testing.assert_allclose(got, [10.0, 4.0, 0.0, 1.0])
    got = step(np.array([4.0, 24.0, -1.0, 3.0]), np.zeros(2), 1.0, limits(WallMode.STOP))
    np.testing.assert_allclose(got, [3.0, 25.0, -1.0, 0.0])


def test_no_walls_lets_objects_leave():
    got = step(np.array([9.5, 3.0, 2.0, 1.0]), np.zeros(2), 1.0, limits(WallMode.NONE))
    np.testing.assert_allclose(got, [11.5, 4.0, 2.0, 1.0])


def test_apply_limits_returns_a_new_array():
    s = np.array([11.0, 0.0, 1.0, 0.0])
    out = apply_limits(s, limits())
    assert out is not s and s[0] == 11.0 and out[0] == 9.0


def test_predict_applies_the_input_on_the_first_step_only():
    # step 1: x = 0.5, v = 1; then coasting: 1.5, 2.5
    got = predict(np.array([0.0, 0.0, 0.0, 0.0]), 3.0, 1.0, u=np.array([1.0, 0.0]))
    np.testing.assert_allclose(got, [2.5, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(predict(np.array([1.0, 2.0, 3.0, 4.0]), 5.0, 0.5), [16.0, 22.0, 3.0, 4.0])
    np.testing.assert_array_equal(predict(np.array([1.0, 2.0, 3.0, 4.0]), 0.0, 1.0), [1.0, 2.0, 3.0, 4.0])


def test_predict_with_limits_bounces():
    # from x = 8 at 1 m/s for 4 s with the wall at 10: 9, 10, 9 (bounced at 11), 8
    got = predict(np.array([8.0, 0.0, 1.0, 0.0]), 4.0, 1.0, limits=limits())
    np.testing.assert_allclose(got, [8.0, 0.0, -1.0, 0.0])
    np.testing.assert_allclose(predict(np.array([8.0, 0.0, 1.0, 0.0]), 4.0, 1.0), [12.0, 0.0, 1.0, 0.0])


# --------------------------------------------------------------------------- the one step


def _bits(a) -> bytes:
    # float64 bit patterns: -0.0 and 0.0 differ
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


def _random_rows(rng, m):
    """States inside, on and outside BOUNDS, inputs over and under the bound, signed zeros."""
    x = np.column_stack([rng.uniform(-8.0, 18.0, m), rng.uniform(-12.0, 32.0, m), rng.normal(0.0, 9.0, (m, 2))])
    u = rng.normal(0.0, 6.0, (m, 2))
    x[: m // 4, 2:] = [-0.0, 0.0]
    x[m // 4: m // 3, :2] = [BOUNDS[1], BOUNDS[2]]
    u[: m // 5] = [-0.0, -0.0]
    return x, u


@pytest.mark.parametrize("walls", list(WallMode))
@pytest.mark.parametrize("dt_s", [1.0, 0.1, 0.37, 1.0 / 3.0, 0.25])
def test_step_is_the_matrix_form_bit_for_bit(walls, dt_s):
    """step_batch of every row at once and step of one row give the reference's bits
    (F x + B u by matrix products, then the walls and the speed bound), noise or not."""
    rng = np.random.default_rng(7)
    x, u = _random_rows(rng, 120)
    lim = limits(walls, speed=11.0, accel=5.0)
    noise = rng.normal(0.0, 0.3, (120, 4))
    want = [motion_reference.step(x[i], u[i], dt_s, lim) for i in range(120)]
    want_noisy = [motion_reference.step(x[i], u[i], dt_s, lim, noise=noise[i]) for i in range(120)]
    batch = step_batch(x, clamp_inputs(u, lim.max_accel_mps2), dt_s, lim.max_speed_mps, walls, BOUNDS)
    for i in range(120):
        assert _bits(step(x[i], u[i], dt_s, lim)) == _bits(want[i]) == _bits(batch[i]), i
        assert _bits(step(x[i], u[i], dt_s, lim, noise=noise[i])) == _bits(want_noisy[i]), i
    assert (np.hypot(batch[:, 2], batch[:, 3]) <= 11.0 * (1 + 1e-15)).all()


def test_step_batch_takes_one_state_under_many_inputs_and_a_speed_per_row():
    rng = np.random.default_rng(8)
    state = np.array([2.0, 3.0, 4.0, -1.0])
    u = rng.normal(0.0, 3.0, (30, 2))
    vmax = rng.uniform(1.0, 6.0, 30)
    got = step_batch(state, u, 0.5, vmax)
    assert got.shape == (30, 4)
    for i in range(30):
        lim = MotionLimits(max_speed_mps=float(vmax[i]), max_accel_mps2=math.inf, walls=WallMode.NONE,
                           bounds_m=BOUNDS)
        assert _bits(got[i]) == _bits(motion_reference.step(state, u[i], 0.5, lim)), i
    # no speed bound: None and an infinite one alike; the state is not changed
    np.testing.assert_array_equal(step_batch(state, u, 0.5), step_batch(state, u, 0.5, math.inf))
    assert state.tolist() == [2.0, 3.0, 4.0, -1.0]


def test_clamp_inputs_is_clamp_input_row_by_row():
    rng = np.random.default_rng(9)
    u = np.vstack([rng.normal(0.0, 6.0, (50, 2)), [[-0.0, 0.0], [3.0, 4.0], [np.nan, 1.0]]])
    for a in (5.0, 0.0, -1.0, math.inf):
        got = clamp_inputs(u, a)
        for i in range(len(u)):
            assert _bits(got[i]) == _bits(motion_reference.clamp_input(u[i], a)) == _bits(clamp_input(u[i], a))
    assert clamp_inputs(u, 5.0) is not u and np.isnan(u[-1, 0])


@pytest.mark.parametrize("walls", list(WallMode))
def test_predict_of_rows_is_the_reference_row_by_row(walls):
    rng = np.random.default_rng(10)
    x, u = _random_rows(rng, 40)
    lim = limits(walls, speed=11.0)
    got = predict(x, 6.0, 0.5, lim, u=u)
    assert got.shape == (40, 4)
    for i in range(40):
        want = motion_reference.predict(x[i], 6.0, 0.5, lim, u=u[i])
        assert _bits(got[i]) == _bits(want) == _bits(predict(x[i], 6.0, 0.5, lim, u=u[i])), i


# --------------------------------------------------------------------------- the one prediction


def random_spd(rng, scale=1.0):
    a = rng.normal(size=(4, 4))
    return scale * (a @ a.T + 0.05 * np.eye(4))


def stepwise(x, p, n, dt_s, sigma, bounds):
    """The reference: one step of eq. 3.16/3.17 at a time, then the truth's bounce (P' = J P J^T)."""
    for _ in range(n):
        xs, ps = predict_gaussian(x[None], p[None], 1, dt_s, sigma)
        x, j = bounce_off_walls(xs[0], bounds)
        p = ps[0] * np.outer(j, j)
    return x, p


def test_batched_bounce_equals_the_truths_bounce_row_by_row():
    rng = np.random.default_rng(3)
    states = np.column_stack([rng.uniform(-12, 22, 200), rng.uniform(-20, 40, 200), rng.normal(0, 5, (200, 2))])
    got, jac = bounce_off_walls_batch(states, BOUNDS)
    for row, g, j in zip(states, got, jac):
        want, wj = bounce_off_walls(row, BOUNDS)
        np.testing.assert_array_equal(g, want)
        np.testing.assert_array_equal(j, wj)
    assert (jac == -1).any() and (jac == 1).all(axis=1).any()


def test_two_walls_in_one_prediction_hand_values():
    # x in [0, 10] from 5 at 4 m/s for 5 s: 9, 13 -> 7 (vx -4), 3, -1 -> 1 (vx 4), 5
    x = np.array([[5.0, 0.0, 4.0, 0.0]])
    p = np.diag([1.0, 1.0, 0.25, 0.25])[None]
    got, cov = predict_reflected(x, p, 5, 1.0, 0.0, BOUNDS)
    np.testing.assert_allclose(got[0], [5.0, 0.0, 4.0, 0.0])
    # two reflections of the x axis: J J = I, so P is the free flight's
    _, free = predict_gaussian(x, p, 5, 1.0, 0.0)
    np.testing.assert_allclose(cov, free)
    # one reflection after the free flight (the old way) would end at 25 -> clamped to 0, vx -4
    once, _ = bounce_off_walls(x[0] + [20.0, 0.0, 0.0, 0.0], BOUNDS)
    np.testing.assert_allclose(once, [0.0, 0.0, -4.0, 0.0])


def test_one_wall_reflects_the_covariance_with_the_jacobian():
    x = np.array([[9.0, 3.0, 2.0, 1.0]])
    rng = np.random.default_rng(4)
    p = random_spd(rng)[None]
    got, cov = predict_reflected(x, p, 3, 1.0, 0.3, BOUNDS)
    free_x, free_p = predict_gaussian(x, p, 3, 1.0, 0.3)
    # 9 + 6 = 15 reflected to 5 with vx inverted: x' = 2 wall - x, v' = -v, P' = J P J^T
    j = np.diag([-1.0, 1.0, -1.0, 1.0])
    np.testing.assert_allclose(got[0], [5.0, free_x[0, 1], -2.0, 1.0])
    np.testing.assert_allclose(cov[0], j @ free_p[0] @ j.T, rtol=1e-12, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov[0]) > 0)


def test_away_from_the_walls_it_is_the_wall_free_prediction_bit_for_bit():
    rng = np.random.default_rng(7)
    m = 60
    wide = (-1e4, 1e4, -1e4, 1e4)
    x = np.column_stack([rng.uniform(-50, 50, (m, 2)), rng.normal(0, 3, (m, 2))])
    p = np.array([random_spd(rng, 5.0) for _ in range(m)])
    for n in (0, 1, 2, 7):
        got = predict_reflected(x, p, n, 0.5, 0.3, wide)
        want = predict_gaussian(x, p, n, 0.5, 0.3) if n else (x, p)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    # mixed lags: the wall-free prediction of each lag's rows
    lags = rng.integers(0, 4, m)
    gx, gp = predict_reflected(x, p, lags, 0.5, 0.3, wide)
    for n in range(4):
        on = lags == n
        want = predict_gaussian(x[on], p[on], n, 0.5, 0.3) if n else (x[on], p[on])
        np.testing.assert_array_equal(gx[on], want[0])
        np.testing.assert_array_equal(gp[on], want[1])
    # rows that meet no wall are untouched by the rows that do, in the same batch
    tight = (-40.0, 40.0, -40.0, 40.0)
    bx, bp = predict_reflected(x, p, 7, 0.5, 0.3, tight)
    fx, fp = predict_gaussian(x, p, 7, 0.5, 0.3)
    t = 0.5 * np.arange(1, 8)
    path = x[:, None, :2] + t[None, :, None] * x[:, None, 2:]
    clear = np.all((path >= -40.0) & (path <= 40.0), axis=(1, 2))
    assert clear.any() and not clear.all()
    np.testing.assert_array_equal(bx[clear], fx[clear])
    np.testing.assert_array_equal(bp[clear], fp[clear])
    assert np.all((bx[:, :2] >= -40.0) & (bx[:, :2] <= 40.0))


def test_negative_steps_are_refused():
    with pytest.raises(ValueError, match=">= 0"):
        predict_reflected(np.zeros((2, 4)), np.stack([np.eye(4)] * 2), np.array([1, -1]), 1.0, 0.1, BOUNDS)


_coord = st.floats(-30.0, 40.0, allow_nan=False)
_speed = st.floats(-25.0, 25.0, allow_nan=False)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.lists(st.tuples(_coord, _coord, _speed, _speed, st.integers(0, 40)), min_size=1, max_size=6),
       dt_s=st.sampled_from([0.1, 0.5, 1.0, 2.0]), seed=st.integers(0, 2 ** 16))
def test_prediction_moves_as_the_truth_with_zero_noise(rows, dt_s, seed):
    """Zero noise and no speed bound: the predicted mean is the truth's state after n steps of
    world.truth's motion (move, then bounce), and P the step-by-step reflected covariance."""
    lim = MotionLimits(max_speed_mps=1e9, max_accel_mps2=0.0, walls=WallMode.BOUNCE, bounds_m=BOUNDS)
    rng = np.random.default_rng(seed)
    x = np.array([r[:4] for r in rows], dtype=float)
    lags = np.array([r[4] for r in rows])
    p = np.array([random_spd(rng) for _ in rows])
    got_x, got_p = predict_reflected(x, p, lags, dt_s, 0.2, BOUNDS)
    for i, n in enumerate(lags.tolist()):
        s = x[i]
        for _ in range(n):
            s = step(s, np.zeros(2), dt_s, lim)
            # a position within rounding of a wall may bounce or not: not this case's subject
            if min(abs(s[0] - BOUNDS[0]), abs(s[0] - BOUNDS[1]), abs(s[1] - BOUNDS[2]), abs(s[1] - BOUNDS[3])) < 1e-6:
                break
        else:
            np.testing.assert_allclose(got_x[i], s, rtol=1e-9, atol=1e-9)
            _, want_p = stepwise(x[i], p[i], n, dt_s, 0.2, BOUNDS)
            np.testing.assert_allclose(got_p[i], want_p, rtol=1e-9, atol=1e-9)
            if n:
                assert BOUNDS[0] <= got_x[i, 0] <= BOUNDS[1] and BOUNDS[2] <= got_x[i, 1] <= BOUNDS[3]
