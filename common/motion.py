"""Point-mass motion model of thesis 3.3, shared by truth, prediction and filtering.

State ``x = [x, y, vx, vy]`` (eq. 3.5), input ``u = [ax, ay]`` (force over mass).

The thesis text (eq. 3.10) gives ``B = [dt^2/2 I; dt I] / m``; its appendix code
(MovingObject.m) builds ``[-dt^2/2 I; I] / m``. We follow the text: the appendix's
minus sign and missing ``dt`` are transcription slips (they make a forward push move
the object backwards).
"""

from __future__ import annotations

import math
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
    """Scale ``u`` (shape (2,)) down so that ``|u| <= max_accel_mps2``; a new array
    (:func:`clamp_inputs` of one row)."""
    return clamp_inputs(np.asarray(u, dtype=float).reshape(1, 2), max_accel_mps2)[0]


def clamp_inputs(u: np.ndarray, max_accel_mps2: float) -> np.ndarray:
    """Scale each row of ``u`` down so that its norm is at most ``max_accel_mps2`` (zero when
    the bound is not positive).

    Parameters
    ----------
    u : ndarray, shape (m, 2)

    Returns
    -------
    ndarray, shape (m, 2), a new array
    """
    u = np.array(u, dtype=float).reshape(-1, 2)
    if max_accel_mps2 <= 0.0:
        return np.zeros_like(u)
    norm = np.hypot(u[:, 0], u[:, 1])
    big = norm > max_accel_mps2
    if big.any():
        u[big] = u[big] * (max_accel_mps2 / norm[big])[:, None]
    return u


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
    s = np.array(state, dtype=float).reshape(1, 4)
    return _bound(s, limits.max_speed_mps, limits.walls, limits.bounds_m)[0]


def step_batch(states: np.ndarray, u_mps2: np.ndarray, dt_s: float, max_speed_mps=None,
               walls: WallMode = WallMode.NONE, bounds_m: tuple[float, float, float, float] | None = None,
               noise: np.ndarray | None = None) -> np.ndarray:
    """One step of eq. 3.8/3.10 with bounds for every row: ``x_k = F x_{k-1} + B u_{k-1} + w_k``,
    then the walls, then the speed bound (the one motion step of the project: the truth, the
    safety layer, the peers' next states and the predictions all take it).

    ``F x + B u`` is computed from the non-zero entries of ``F`` and ``B`` alone, element by
    element, so a row gets the same bits in a batch of any size, and the bits of the matrix
    form ``f @ x + b @ u`` (a matrix product sums from +0, hence ``B u`` plus 0.0: an exact
    zero comes out +0). The input is taken as given (:func:`clamp_inputs` bounds it).

    Parameters
    ----------
    states : ndarray, shape (m, 4), or shape (4,) for one state under every input
    u_mps2 : ndarray, shape (m, 2)
    max_speed_mps : float, ndarray of shape (m,), or None
        Bound on each row's velocity norm; None (or an infinite float) for none.
    walls : WallMode
        Border behaviour at ``bounds_m = (x_min, x_max, y_min, y_max)``.
    noise : ndarray, shape (m, 4), optional
        Process noise ``w_k``, added before the bounds.

    Returns
    -------
    ndarray, shape (m, 4), a new array
    """
    u = np.asarray(u_mps2, dtype=float).reshape(-1, 2)
    x = np.asarray(states, dtype=float)
    f, b = _transition(float(dt_s), 1.0)
    s = np.empty((len(u), 4))
    # F x: r + dt v, v; B u: dt^2/2 u, dt u (one state broadcast over every input)
    np.add(x[..., :2], f[0, 2] * x[..., 2:], out=s[:, :2])
    s[:, 2:] = x[..., 2:]
    s[:, :2] += b[0, 0] * u + 0.0
    s[:, 2:] += b[2, 0] * u + 0.0
    if noise is not None:
        s += noise
    return _bound(s, max_speed_mps, walls, bounds_m)


def _bound(s: np.ndarray, max_speed_mps, walls: WallMode, bounds_m) -> np.ndarray:
    """The walls, then the speed bound, of states ``s`` (m, 4) (changed in place unless the
    walls bounce); see :func:`step_batch`."""
    if walls is WallMode.BOUNCE:
        s, _ = bounce_off_walls_batch(s, bounds_m)
    elif walls is WallMode.STOP:
        for pos, vel, lo, hi in ((0, 2, bounds_m[0], bounds_m[1]), (1, 3, bounds_m[2], bounds_m[3])):
            out = (s[:, pos] < lo) | (s[:, pos] > hi)
            if out.any():
                s[out, pos] = np.minimum(np.maximum(s[out, pos], lo), hi)
                s[out, vel] = 0.0
    one_bound = np.ndim(max_speed_mps) == 0
    if max_speed_mps is None or (one_bound and math.isinf(max_speed_mps)):
        return s
    speed = np.hypot(s[:, 2], s[:, 3])
    fast = speed > max_speed_mps
    if fast.any():
        vmax = max_speed_mps if one_bound else np.asarray(max_speed_mps, dtype=float)[fast]
        s[fast, 2:] *= (vmax / speed[fast])[:, None]
    return s


def step(state: np.ndarray, u: np.ndarray, dt_s: float, limits: MotionLimits,
         noise: np.ndarray | None = None) -> np.ndarray:
    """One step of eq. 3.8/3.10 with bounds: ``x_k = F x_{k-1} + B u_{k-1} + w_k``
    (:func:`step_batch` of one row).

    Parameters
    ----------
    state : ndarray, shape (4,)
    u : ndarray, shape (2,)
        Input, clamped to ``limits.max_accel_mps2``.
    noise : ndarray, shape (4,), optional
        Process noise sample ``w_k`` (drawn by the caller from its own Generator).

    Returns
    -------
    ndarray, shape (4,), a new array
    """
    w = None if noise is None else np.asarray(noise, dtype=float).reshape(1, 4)
    return step_batch(np.asarray(state, dtype=float).reshape(1, 4), clamp_input(u, limits.max_accel_mps2), dt_s,
                      limits.max_speed_mps, limits.walls, limits.bounds_m, noise=w)[0]


def predict(state: np.ndarray, seconds: float, dt_s: float, limits: MotionLimits | None = None,
            u: np.ndarray | None = None) -> np.ndarray:
    """Noise-free prediction ``seconds`` ahead (MovingObject.predict), of one state or of
    every row.

    The input is applied on the first step only, then zero, as in the thesis (not clamped).
    With ``limits`` the walls and speed bound are applied each step (:func:`step_batch`).

    Parameters
    ----------
    state : ndarray, shape (4,) or (m, 4)
    u : ndarray, shape (2,) or (m, 2), optional

    Returns
    -------
    ndarray, the shape of ``state``
    """
    n = int(round(seconds / dt_s))
    s = np.array(state, dtype=float)
    shape = s.shape
    s = s.reshape(-1, 4)
    zero = np.zeros((len(s), 2))
    uu = zero if u is None else np.broadcast_to(np.asarray(u, dtype=float), (len(s), 2))
    speed, walls, bounds = (None, WallMode.NONE, None) if limits is None else (
        limits.max_speed_mps, limits.walls, limits.bounds_m)
    for _ in range(n):
        s = step_batch(s, uu, dt_s, speed, walls, bounds)
        uu = zero
    return s.reshape(shape)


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
