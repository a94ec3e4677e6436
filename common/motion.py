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
    s, j = bounce_off_walls_batch(np.asarray(state, dtype=float)[None], bounds_m)
    return s[0], j[0]


def bounce_off_walls_batch(states: np.ndarray, bounds_m: tuple[float, float, float, float]
                           ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`bounce_off_walls` of ``m`` states at once.

    Parameters
    ----------
    states : ndarray, shape (m, 4)

    Returns
    -------
    new_states : ndarray, shape (m, 4), a new array
    jacobian : ndarray, shape (m, 4), diagonals of the maps' Jacobians (+-1)
    """
    s = np.array(states, dtype=float).reshape(-1, 4)
    j = np.ones_like(s)
    for pos, vel, lo, hi in ((0, 2, bounds_m[0], bounds_m[1]), (1, 3, bounds_m[2], bounds_m[3])):
        below, above = s[:, pos] < lo, s[:, pos] > hi
        out = below | above
        if not out.any():
            continue
        # reflect the overshoot so the object stays inside and moves back in:
        # x' = 2 wall - x (clamped inside), v' = -v on the crossed axis
        s[out, pos] = np.minimum(np.maximum(np.where(below[out], 2 * lo - s[out, pos], 2 * hi - s[out, pos]),
                                            lo), hi)
        s[out, vel] = -s[out, vel]
        j[out, pos] = j[out, vel] = -1.0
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
    The one multi-step prediction of the project: the controller uses it directly, the
    tracker and the metrics through :func:`predict_reflected`.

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


def _predict_lags(x: np.ndarray, p: np.ndarray, lags: np.ndarray, dt_s: float, accel_sigma_mps2: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict_gaussian` of row ``i`` over ``lags[i]`` steps, one call per distinct lag;
    a row of lag 0 is returned as it is (copied). Shapes (m, 4), (m, 4, 4), (m,)."""
    if len(lags) and (lags == lags[0]).all():
        if lags[0] == 0:
            return x.copy(), p.copy()
        return predict_gaussian(x, p, int(lags[0]), dt_s, accel_sigma_mps2)
    xo, po = x.copy(), p.copy()
    for n in np.unique(lags).tolist():
        if n:
            on = lags == n
            xo[on], po[on] = predict_gaussian(x[on], p[on], n, dt_s, accel_sigma_mps2)
    return xo, po


# steps of a track's free flight tested for a wall crossing per numpy pass
_WALL_CHUNK_STEPS = 64


def _first_wall_step(x: np.ndarray, lags: np.ndarray, dt_s: float,
                     bounds_m: tuple[float, float, float, float]) -> np.ndarray:
    """First step ``j`` in ``1 .. lags[i]`` whose free-flight position ``r + j dt v`` of row ``i``
    is outside the bounds (where the truth, stepping one step at a time, bounces), 0 if none.

    Parameters
    ----------
    x : ndarray, shape (m, 4); lags : ndarray of int, shape (m,)

    Returns
    -------
    ndarray of int, shape (m,)
    """
    first = np.zeros(len(x), dtype=np.int64)
    open_rows = np.flatnonzero(lags > 0)
    start = 1
    while open_rows.size:
        stop = min(start + _WALL_CHUNK_STEPS, int(lags[open_rows].max()) + 1)
        j = np.arange(start, stop)
        t = j * float(dt_s)
        xr = x[open_rows]
        # r_j = r + j dt v (F^j x, zero input)
        px = xr[:, 0, None] + t[None, :] * xr[:, 2, None]
        py = xr[:, 1, None] + t[None, :] * xr[:, 3, None]
        out = ((px < bounds_m[0]) | (px > bounds_m[1]) | (py < bounds_m[2]) | (py > bounds_m[3]))
        out &= j[None, :] <= lags[open_rows, None]
        hit = out.any(axis=1)
        first[open_rows[hit]] = j[np.argmax(out[hit], axis=1)]
        open_rows = open_rows[~hit & (lags[open_rows] >= stop)]
        start = stop
    return first


def predict_reflected(x: np.ndarray, p: np.ndarray, n, dt_s: float, accel_sigma_mps2: float,
                      bounds_m: tuple[float, float, float, float] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Means and covariances ``n`` steps ahead, bouncing off the walls step by step as the truth.

    The truth (``world.truth``, :func:`step`) moves one step, then reflects whatever is
    outside the bounds (:func:`bounce_off_walls`). This prediction does the same with the
    Gaussian: free flight (eq. 3.16/3.17) up to the first step ``j`` whose position is
    outside, there ``x' = b(x)``, ``P' = J P J^T`` (``J`` the reflection's Jacobian, diagonal
    +-1), then on for the remaining ``n - j`` steps, and so on. The pieces of free flight are
    :func:`predict_gaussian` over several steps at once, exact since
    ``F^a F^b = F^(a+b)`` and ``Q_(a+b) = F^b Q_a F^bT + Q_b``; so a row that meets no wall
    gets exactly (bit for bit) ``predict_gaussian(x, P, n)``, and a row of ``n = 0`` comes
    back unchanged. The truth's speed bound is not applied (the filter does not know the
    target's), nor its process noise. Without ``bounds_m`` this is :func:`predict_gaussian`
    per row.

    Parameters
    ----------
    x : ndarray, shape (m, 4)
    p : ndarray, shape (m, 4, 4)
    n : int or ndarray of int, shape (m,)
        Steps ahead of each row, >= 0.
    bounds_m : ``(x_min, x_max, y_min, y_max)`` or None

    Returns
    -------
    x_n : ndarray, shape (m, 4)
    P_n : ndarray, shape (m, 4, 4), symmetric
    """
    x = np.asarray(x, dtype=float).reshape(-1, 4)
    p = np.asarray(p, dtype=float).reshape(-1, 4, 4)
    lags = np.broadcast_to(np.asarray(n), (len(x),)).astype(np.int64)
    if lags.size and lags.min() < 0:
        raise ValueError(f"number of prediction steps must be >= 0 (got {int(lags.min())})")
    # free flight of every row in one pass: the result of the rows that meet no wall
    xo, po = _predict_lags(x, p, lags, dt_s, accel_sigma_mps2)
    if bounds_m is None:
        return xo, po
    j = _first_wall_step(x, lags, dt_s, bounds_m)
    rows = np.flatnonzero(j)
    cur_x, cur_p, rem, j = x[rows], p[rows], lags[rows], j[rows]
    while rows.size:
        xj, pj = _predict_lags(cur_x, cur_p, j, dt_s, accel_sigma_mps2)
        cur_x, jac = bounce_off_walls_batch(xj, bounds_m)
        # P' = J P J^T with J diagonal
        cur_p = pj * (jac[:, :, None] * jac[:, None, :])
        rem = rem - j
        j = _first_wall_step(cur_x, rem, dt_s, bounds_m)
        free = j == 0
        if free.any():
            xo[rows[free]], po[rows[free]] = _predict_lags(cur_x[free], cur_p[free], rem[free], dt_s,
                                                           accel_sigma_mps2)
        keep = ~free
        rows, cur_x, cur_p, rem, j = rows[keep], cur_x[keep], cur_p[keep], rem[keep], j[keep]
    return xo, po
