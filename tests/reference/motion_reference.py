"""Reference for :mod:`common.motion`'s one batched step: the one-object step of eq. 3.10 in
its matrix form (``F x + B u``, the walls, the speed bound), as the package computed it before
every copy of the step became :func:`common.motion.step_batch`."""

from __future__ import annotations

import math

import numpy as np

from common.motion import MotionLimits, WallMode, bounce_off_walls, transition


def clamp_input(u: np.ndarray, max_accel_mps2: float) -> np.ndarray:
    """``u`` (2,) scaled down to ``|u| <= max_accel_mps2``."""
    norm = float(np.hypot(u[0], u[1]))
    if norm > max_accel_mps2 > 0.0:
        return u * (max_accel_mps2 / norm)
    if max_accel_mps2 <= 0.0:
        return np.zeros(2)
    return np.asarray(u, dtype=float)


def apply_limits(state: np.ndarray, limits: MotionLimits) -> np.ndarray:
    """Walls, then the velocity-norm bound, of one state (4,); a new array."""
    if limits.walls is WallMode.BOUNCE:
        s, _ = bounce_off_walls(state, limits.bounds_m)
    else:
        s = np.array(state, dtype=float)
    if limits.walls is WallMode.STOP:
        x_min, x_max, y_min, y_max = limits.bounds_m
        for pos, vel, lo, hi in ((0, 2, x_min, x_max), (1, 3, y_min, y_max)):
            if s[pos] < lo or s[pos] > hi:
                s[pos] = min(max(s[pos], lo), hi)
                s[vel] = 0.0
    speed = float(np.hypot(s[2], s[3]))
    if speed > limits.max_speed_mps:
        s[2:] *= limits.max_speed_mps / speed
    return s


def step(state: np.ndarray, u: np.ndarray, dt_s: float, limits: MotionLimits,
         noise: np.ndarray | None = None) -> np.ndarray:
    """``x_k = F x_{k-1} + B u_{k-1} + w_k`` by matrix products, then :func:`apply_limits`."""
    f, b = transition(dt_s)
    u = clamp_input(np.asarray(u, dtype=float), limits.max_accel_mps2)
    nxt = f @ np.asarray(state, dtype=float) + b @ u
    if noise is not None:
        nxt = nxt + noise
    return apply_limits(nxt, limits)


def predict(state: np.ndarray, seconds: float, dt_s: float, limits: MotionLimits | None = None,
            u: np.ndarray | None = None) -> np.ndarray:
    """One state (4,) ``seconds`` ahead, the input on the first step only (MovingObject.predict)."""
    s = np.array(state, dtype=float)
    f, b = transition(dt_s)
    uu = np.zeros(2) if u is None else np.asarray(u, dtype=float)
    for _ in range(int(round(seconds / dt_s))):
        s = f @ s + b @ uu
        if limits is not None:
            s = apply_limits(s, limits)
        uu = np.zeros(2)
    return s


def predict_walls(states: np.ndarray, n: int, dt_s: float, walls: WallMode, bounds_m) -> np.ndarray:
    """Each row (m, 4) ``n`` steps ahead with zero input and the wall mode, no speed bound,
    row by row by :func:`predict`; returns (m, 4)."""
    limits = MotionLimits(max_speed_mps=math.inf, max_accel_mps2=math.inf, walls=walls, bounds_m=tuple(bounds_m))
    s = np.array(states, dtype=float).reshape(-1, 4)
    return np.array([predict(row, n * dt_s, dt_s, limits) for row in s]).reshape(-1, 4)
