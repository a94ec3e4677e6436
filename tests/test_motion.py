"""Point-mass motion model (thesis 3.3, eq. 3.10) and its limits (3.3.4)."""

import math

import numpy as np
from common.motion import (MotionLimits, WallMode, apply_limits, clamp_input, predict, process_noise,
                           step, transition)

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
