"""Point-mass motion model of thesis 3.3, shared by truth, prediction and filtering.

State ``x = [x, y, vx, vy]`` (eq. 3.5), input ``u = [ax, ay]`` (force over mass).

The thesis text (eq. 3.10) gives ``B = [dt^2/2 I; dt I] / m``; its appendix code
(MovingObject.m) builds ``[-dt^2/2 I; I] / m``. We follow the text: the appendix's
minus sign and missing ``dt`` are transcription slips (they make a forward push move
the object backwards).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from functools import lru_cache

import numpy as np


class WallMode(str, Enum):
    """What happens at the region border (thesis 3.3.4)."""

    BOUNCE = "bounce"  # BounceOffWalls: invert the velocity component normal to the wall
    STOP = "stop"      # StopAtWalls: zero that component
    NONE = "none"      # travel independently of the region limits


@dataclass(frozen=True)
class MotionLimits:
    """Bounds on one moving object.

    Parameters
    ----------
    max_speed_mps : float
        Bound on the velocity norm.
    max_accel_mps2 : float
        Bound on the input norm.
    walls : WallMode
        Border behaviour.
    bounds_m : tuple
        ``(x_min, x_max, y_min, y_max)`` used by the wall modes.
    """

    max_speed_mps: float
    max_accel_mps2: float
    walls: WallMode
    bounds_m: tuple[float, float, float, float]


def transition(dt_s: float, mass_kg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Discrete-time matrices of eq. 3.10 (new arrays, the caller's to change).

    Returns
    -------
    F : ndarray, shape (4, 4)
    B : ndarray, shape (4, 2)
    """
    f, b = _transition(float(dt_s), float(mass_kg))
    return f.copy(), b.copy()


@lru_cache(maxsize=64)
def _transition(dt_s: float, mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`transition`, built once per ``(dt_s, mass_kg)`` and read-only: every object of
    the world and every prediction steps with it, every step."""
    eye = np.eye(2)
    # F = [[I, dt I], [0, I]]
    f = np.block([[eye, dt_s * eye], [np.zeros((2, 2)), eye]])
    # B = [[dt^2/2 I], [dt I]] / m
    b = np.vstack([dt_s ** 2 / 2.0 * eye, dt_s * eye]) / mass_kg
    f.flags.writeable = b.flags.writeable = False
    return f, b


def process_noise(dt_s: float, accel_sigma_mps2: float) -> np.ndarray:
    """Q of a white-noise acceleration of standard deviation ``accel_sigma_mps2``.

    ``Q = B B^T sigma^2`` with the ``B`` of eq. 3.10 (discrete white noise model).

    Returns
    -------
    ndarray, shape (4, 4)
    """
    _, b = transition(dt_s)
    return accel_sigma_mps2 ** 2 * (b @ b.T)


def clamp_input(u: np.ndarray, max_accel_mps2: float) -> np.ndarray:
    """Scale ``u`` (shape (2,)) down so that ``|u| <= max_accel_mps2``."""
    norm = float(np.hypot(u[0], u[1]))
    if norm > max_accel_mps2 > 0.0:
        return u * (max_accel_mps2 / norm)
    if max_accel_mps2 <= 0.0:
        return np.zeros(2)
    return np.asarray(u, dtype=float)


def bounce_off_walls(state: np.ndarray, bounds_m: tuple[float, float, float, float]
                     ) -> tuple[np.ndarray, np.ndarray]:
    """BounceOffWalls (3.3.4): reflect an overshoot back inside and invert that velocity.

    Parameters
    ----------
    state : ndarray, shape (4,)
    bounds_m : ``(x_min, x_max, y_min, y_max)``

    Returns
    -------
    new_state : ndarray, shape (4,), a new array
    jacobian : ndarray, shape (4,)
        Diagonal of the map's Jacobian: -1 on the position and velocity of each reflected
        axis, else 1 (a filter's covariance becomes ``J P J^T``).
    """
    s = np.array(state, dtype=float)
    j = np.ones(4)
    for pos, vel, lo, hi in ((0, 2, bounds_m[0], bounds_m[1]), (1, 3, bounds_m[2], bounds_m[3])):
        if s[pos] < lo or s[pos] > hi:
            # reflect the overshoot so the object stays inside and moves back in
            s[pos] = min(max(2 * lo - s[pos] if s[pos] < lo else 2 * hi - s[pos], lo), hi)
            s[vel] = -s[vel]
            j[pos] = j[vel] = -1.0
    return s, j


def apply_limits(state: np.ndarray, limits: MotionLimits) -> np.ndarray:
    """Walls then velocity-norm bound (the order of MovingObject.set.State).

    Parameters
    ----------
    state : ndarray, shape (4,)

    Returns
    -------
    ndarray, shape (4,), a new array.
    """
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
    """One step of eq. 3.8/3.10 with bounds: ``x_k = F x_{k-1} + B u_{k-1} + w_k``.

    Parameters
    ----------
    state : ndarray, shape (4,)
    u : ndarray, shape (2,)
        Input, clamped to ``limits.max_accel_mps2``.
    noise : ndarray, shape (4,), optional
        Process noise sample ``w_k`` (drawn by the caller from its own Generator).
    """
    f, b = _transition(float(dt_s), 1.0)
    u = clamp_input(np.asarray(u, dtype=float), limits.max_accel_mps2)
    # x_k = F x_{k-1} + B u_{k-1} (+ w_k)
    nxt = f @ np.asarray(state, dtype=float) + b @ u
    if noise is not None:
        nxt = nxt + noise
    return apply_limits(nxt, limits)


def predict(state: np.ndarray, seconds: float, dt_s: float, limits: MotionLimits | None = None,
            u: np.ndarray | None = None) -> np.ndarray:
    """Noise-free prediction ``seconds`` ahead (MovingObject.predict).

    The input is applied on the first step only, then zero, as in the thesis. With
    ``limits`` the walls and speed bound are applied each step.

    Returns
    -------
    ndarray, shape (4,)
    """
    n = int(round(seconds / dt_s))
    s = np.array(state, dtype=float)
    f, b = _transition(float(dt_s), 1.0)
    uu = np.zeros(2) if u is None else np.asarray(u, dtype=float)
    for _ in range(n):
        s = f @ s + b @ uu
        if limits is not None:
            s = apply_limits(s, limits)
        uu = np.zeros(2)
    return s


def propagation(dt_s: float, n: int, accel_sigma_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """``(F^n, Q_n)``: ``n`` steps of eq. 3.16/3.17 with zero input, read-only, cached.

    ``x_n = F^n x`` and ``P_n = F^n P F^nT + Q_n`` with ``Q_n = F Q_{n-1} F^T + Q`` (``Q_0 = 0``).
    The one multi-step prediction of the project: the controller, the tracker and the
    metrics all use it.

    Returns
    -------
    F_n : ndarray, shape (4, 4)
    Q_n : ndarray, shape (4, 4)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"number of prediction steps must be an integer >= 0 (got {n!r})")
    return _propagation(float(dt_s), int(n), float(accel_sigma_mps2))


@lru_cache(maxsize=256)
def _propagation(dt_s: float, n: int, accel_sigma_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    f, _ = _transition(dt_s, 1.0)
    q = process_noise(dt_s, accel_sigma_mps2)
    fn, qn = np.eye(4), np.zeros((4, 4))
    for _ in range(n):
        # F^n = F F^(n-1); Q_n = F Q_(n-1) F^T + Q (3.17 applied n times)
        fn, qn = f @ fn, f @ qn @ f.T + q
    fn.flags.writeable = qn.flags.writeable = False
    return fn, qn


def predict_gaussian(x: np.ndarray, p: np.ndarray, n: int, dt_s: float, accel_sigma_mps2: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance ``n`` steps ahead with zero input (eq. 3.16/3.17), no walls.

    Parameters
    ----------
    x : ndarray, shape (..., 4)
    p : ndarray, shape (..., 4, 4)

    Returns
    -------
    x_n : ndarray, shape (..., 4)
    P_n : ndarray, shape (..., 4, 4), symmetrised
    """
    fn, qn = propagation(dt_s, n, accel_sigma_mps2)
    # x_n = F^n x; P_n = F^n P F^nT + Q_n
    xn = np.asarray(x, dtype=float) @ fn.T
    pn = fn @ np.asarray(p, dtype=float) @ fn.T + qn
    return xn, 0.5 * (pn + np.swapaxes(pn, -1, -2))
