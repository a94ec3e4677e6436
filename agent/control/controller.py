"""Cost-map controller (thesis 4.1-4.3): waypoint = argmin of the agent's cost map, input =
waypoint follower minus the local cost gradient.

Cost terms (each a pure function over the grid, arrays of shape ``(ny, nx)``)
-------------------------------------------------------------------------------
- :func:`base_map` ``C_base``: squared distance from the region centre normalised to max 1
  (createBaseMap), and ``NFZ_COST`` inside no-fly zones, whose cells are never eligible
  as waypoints.
- :func:`exploration` ``C_region = K`` (eq. 4.8), the knowledge map.
- :func:`target_attraction` ``C_targets = -sum_t a_t G_t`` (eq. 4.9): negative axis-aligned
  Gaussians at each target's position predicted ``horizon_s`` ahead (4.3), standard
  deviations the predicted position standard deviations floored at one grid cell (a
  narrower Gaussian falls between cell centres and its attraction flickers or vanishes;
  with the floor the nearest cell centre sees at least ``exp(-1/4)`` of the peak), peak
  ``a_t = sqrt(|sigma_state|)`` with ``sigma_state`` the 4 standard deviations of the
  predicted state (eq. 4.9 as printed, ``controller.target_amplitude = "norm"``) or
  ``sqrt(mean sigma_state)`` (the text above eq. 4.9, ``"mean"``; 0.5-0.71 of the norm's value).
  Optional gate (:func:`target_amplitude`): a target whose predicted position sigmas are at
  most ``s_0 = tracked_sigma_fraction x`` the own camera half widths is tracked well enough
  and does not attract; the pull ramps up to full at ``2 s_0`` with the position sigmas
  capped at ``s_0`` inside the amplitude, so a lost target attracts no more than one just
  tracked well enough (``controller.tracked_sigma_fraction``; 0: no gate). The covariance is predicted with the
  tracking filter's process noise; the position with walls that bounce (targets stay in
  the region).
- :func:`agent_repulsion` ``C_agents = sum_a min(10, 1 / ((dx/hx)^2 + (dy/hy)^2))`` (eq. 4.11,
  the cap from getAgentRepulsionMap) at every other agent's position predicted
  ``horizon_s`` ahead (with zero input), ``(hx, hy)`` that agent's camera half widths.
- :func:`waypoint_repulsion` ``C_waypoints = sum_a exp(-dx^2/2hx^2 - dy^2/2hy^2)`` (eq. 4.12)
  at the other agents' waypoints.
- :func:`state_deviation` ``C_time = 1e-2 |r - r_pred|^2 / (2 v_max^2)`` (eq. 4.13 with the
  normalisation of getStateDeviationMap) around the agent's own predicted position.

``C_local = sum_i w_i C_i`` (eq. 4.14) with :class:`~common.config.CostWeights`;
``C_global = C_region + C_targets`` (eq. 4.10) is the mission achievement map.

Where the text and appendix A.4 differ we follow the text: the exploration map is ``K``
(the appendix uses a variance map); target Gaussians have ``sigma`` = the position
standard deviation (the appendix multiplies it by 10); agent repulsion is the capped
``1/x^2`` alone (the appendix scales it by 10 and adds a Gaussian of peak 10); waypoint
Gaussians have peak 1 (the appendix uses 3 on top of the weight 3); the gradient gain
``K_grad`` multiplies the gradient directly (eq. 4.3/4.4; the appendix puts it inside the
feedback gain's bracket, scaling it by ``K``). Eq. 4.3 prints both ``-K_grad grad J`` and
``+K_grad [dJ/dx, dJ/dy]``; we use ``u_grad = -K_grad grad J`` (descend the cost).

Input (eq. 4.1-4.4)::

    u = K (r_wp - r - K_vel v) - K_grad grad J(r_pred)            (4.1, 4.3, 4.4)
    u = K (r_wp - r + K_vel (v_wp - v)) - K_grad grad J(r_pred)   (4.2 variant)

clamped to the agent's maximum acceleration. ``grad J`` is the mean of ``np.gradient`` of the
cost map over the window of cells within ``+-v_max dt`` of the agent's predicted position
(computeLocalGradient); zero when that position is outside the region or the window is
thinner than two cells. In the eq. 4.2 variant the waypoint velocity is the predicted
velocity of the target the waypoint sits on (the waypoint within 2 standard deviations of
its Gaussian; of several, the one attracting most there), else zero.

Waypoint: the eligible cell of least cost; ties go to the first in row-major order.

The fast path (:func:`plan`)
----------------------------
Every term but the agent repulsion is a sum of separable (rank-1) functions: the base and
travel terms are ``f(x) + g(y)`` (plus a sparse no-fly-zone correction), and axis-aligned
Gaussians are ``gx(x) gy(y)``. ``1/q`` is written as an exponential sum
``1/q ~= sum_m c_m exp(-t_m q)`` (positive weights, fitted once per range of ``q``, relative
error at most ``REPULSION_RTOL`` for ``q >= 1``), which is separable too, because
``exp(-t q) = exp(-t dx^2/hx^2) exp(-t dy^2/hy^2)``; inside each agent's camera rectangle
(``|dx| <= hx``, ``|dy| <= hy``, the only cells where ``q`` can be below 1) the exact capped
value replaces it. The whole cost map is then ``C = w_region K + GX GY^T``, one float32
BLAS matrix product with ``2 + targets + agents (1 + m)`` columns (``m`` about 12), plus the
small exact corrections; no far field is truncated. On grids of ``_FAR_MIN_CELLS`` cells or
more the sum's wide terms (Gaussians of at least 1/12 of the span) of all agents together are
one block of ``_FAR_DEGREE + 1 = 41`` columns, interpolated on Chebyshev points per axis
(:func:`_far_field`, within ``FARFIELD_ATOL``): at 1600 x 1000 with 19 peers the product has
about 180 columns instead of 269. Smaller grids (the default 160 x 100) keep every column.
Exponent arguments are capped at ``_EXP_ARG_CAP`` (factors below 2.3e-16 of their peak are
raised to it) so no float32 product is subnormal, which would slow BLAS tenfold. Per cell the
fast map agrees with the float64 sum of the terms (:func:`cost_terms`, :func:`local_cost`)
within :func:`fast_tolerance` (float32 rounding, ``2e-6`` of ``max |C|``, plus
``REPULSION_RTOL`` and ``FARFIELD_ATOL`` per agent); the waypoint is a minimiser of the
float64 map to twice that, and the gradient agrees to the tolerance over the cell size (tests
check all three against a reference planner, on non-square grids, one past
``_FAR_MIN_CELLS``). ``Plan.targets_mean`` uses the exact separable sums of the Gaussians
instead of the map.

Values the thesis leaves open (chosen here): ``NFZ_COST = 10`` (a no-fly cell costs ten
times the farthest corner, so the gradient term pushes agents out of zones; eligibility,
not the cost, keeps waypoints out); ``FEEDFORWARD_SIGMAS = 2``; the one-cell sigma floor;
peers predicted with zero input (their input is not shared) and the agent's own wall mode;
targets predicted with bouncing walls and the filter's process noise.

Determinism: the same inputs give bit-identical outputs with the same BLAS library on the
same CPU type; a different BLAS build may round the float32 product differently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple, Sequence

import numpy as np
from scipy.linalg import blas

from agent.control.route import RouteMap, next_point
from common.config import CameraConfig, ControllerGains, CostWeights, NoFlyZone, TrackingConfig
from common.grid import Grid, points_in_polygon
from common.motion import MotionLimits, WallMode, clamp_input, predict, propagation

NFZ_COST = 10.0          # base map inside no-fly zones: ten times the largest distance cost
REPULSION_CAP = 10.0     # min(10, 1/q) of getAgentRepulsionMap
STATE_DEVIATION_SCALE = 1e-2
FEEDFORWARD_SIGMAS = 2.0  # "on a target": waypoint within this many standard deviations
REPULSION_RTOL = 2e-4    # relative error bound of the exponential sum for q >= 1
_Q_NEAR = 1.0            # exact repulsion where max(|dx|/hx, |dy|/hy) <= 1
_COST_RTOL = 2e-6        # float32 rounding of the assembled map, relative to max |C|
_SCATTER_MAX_CELLS = 50_000  # repulsion corrections up to this size go in one scatter-add
_EXP_ARG_CAP = 36.0      # exp(-36) = 2.3e-16: smallest factor in the fast path's product
_EXP_ARG_CAP64 = 700.0   # exp(-700) = 9.9e-305: smallest float64 Gaussian factor (normal)
_FAR_MIN_CELLS = 250_000  # grids from this size merge the wide repulsion terms (see _far_field)
_FAR_DEGREE = 40          # Chebyshev interpolation degree of the merged wide terms
_FAR_SPAN_SIGMAS = 12.0   # a term is wide when the grid's span is at most this many of its sigmas
FARFIELD_ATOL = 1e-7      # bound on the merged terms' interpolation error per agent, unit weight
_EXP_CAP64 = float(np.exp(np.full(1, -_EXP_ARG_CAP64))[0])  # by the same vector exp as the others
AMPLITUDE_RULES = ("norm", "mean")


# --------------------------------------------------------------------------- data


class Peer(NamedTuple):
    """Another agent as the planner sees it (a tuple: built for every peer at every step).

    Attributes
    ----------
    state : ndarray, shape (4,)
        Its last known state, predicted to the step.
    waypoint_m : ndarray, shape (2,)
        Its last waypoint.
    half_width_m : tuple of float or ndarray, shape (2,)
        Its camera's half widths ``(hx, hy)``.
    """

    state: np.ndarray
    waypoint_m: np.ndarray
    half_width_m: tuple[float, float]


class Target(NamedTuple):
    """A target estimate: state ``(x, y, vx, vy)`` (4,) and covariance (4, 4)."""

    state: np.ndarray
    covariance: np.ndarray


@dataclass(frozen=True, eq=False)
class Own:
    """The planning agent itself.

    Attributes
    ----------
    state : ndarray, shape (4,)
    limits : MotionLimits
        Its max speed (travel cost, gradient window), max acceleration (input clamp), walls
        and region bounds (predictions).
    last_u_mps2 : ndarray, shape (2,) or None
        Input of the previous step, used on the first step of the own prediction (None: zero).
    """

    state: np.ndarray
    limits: MotionLimits
    last_u_mps2: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Maps:
    """The maps a plan is made on.

    Attributes
    ----------
    knowledge : ndarray, shape (ny, nx)
        Consolidated knowledge map ``K``.
    base : BaseMap
        From :func:`base_map` for the region's grid (computed once per region).
    route : RouteMap or None
        The zones' visibility graph (``agent.control.route``): the waypoint follower steers at
        the first corner of the shortest path around the zones instead of straight at the
        waypoint (thesis 4.3, end: a route "with maze theory"); None, or a free line of
        sight, steers at the waypoint itself.
    """

    knowledge: np.ndarray
    base: BaseMap
    route: RouteMap | None = None

    @property
    def grid(self) -> Grid:
        return self.base.grid


@dataclass(frozen=True)
class PlanConfig:
    """The planner's parameters, built once from the scenario (:func:`plan_config`).

    Attributes
    ----------
    weights : CostWeights
        ``w_i`` of eq. 4.14 (an operator may change them during a run).
    gains : ControllerGains
        Follower gains, horizon, and the attraction's ``target_amplitude`` rule and
        ``tracked_sigma_fraction`` gate (:func:`target_amplitude`).
    dt_s : float
    target_accel_sigma_mps2 : float
        Process noise of the target filters, to predict their covariance.
    camera_half_width_m : tuple of float or None
        The own camera's half widths ``(hx, hy)``, for the tracked-well-enough gate
        (:func:`tracked_sigma`); None: no gate.
    """

    weights: CostWeights
    gains: ControllerGains
    dt_s: float
    target_accel_sigma_mps2: float
    camera_half_width_m: tuple[float, float] | None = None


def plan_config(weights: CostWeights, gains: ControllerGains, dt_s: float, tracking: TrackingConfig,
                camera: CameraConfig | None) -> PlanConfig:
    """The :class:`PlanConfig` of a scenario's sections (``camera`` None: no tracked-well-enough gate)."""
    hw = None if camera is None else tuple(float(h) for h in camera.half_width_m)
    return PlanConfig(weights=weights, gains=gains, dt_s=float(dt_s),
                      target_accel_sigma_mps2=float(tracking.accel_sigma_mps2), camera_half_width_m=hw)


@dataclass(frozen=True, eq=False)
class BaseMap:
    """The region's base map (createBaseMap plus no-fly zones), computed once per region.

    Attributes
    ----------
    grid : Grid
    values : ndarray, shape (ny, nx), float64
        ``C_base``: ``|r - center|^2 / max |r - center|^2``, ``NFZ_COST`` in no-fly zones.
    eligible : ndarray, shape (ny, nx), bool
        Cells outside every no-fly zone (possible waypoints).
    x_part : ndarray, shape (nx,)
    y_part : ndarray, shape (ny,)
        ``values = x_part[None, :] + y_part[:, None]`` outside no-fly zones.
    nfz_flat : ndarray of int, shape (k,)
        Flat (row-major) indices of the no-fly cells.
    nfz_extra : ndarray, shape (k,)
        ``values - (x_part + y_part)`` at those cells.
    """

    grid: Grid
    values: np.ndarray
    eligible: np.ndarray
    x_part: np.ndarray
    y_part: np.ndarray
    nfz_flat: np.ndarray
    nfz_extra: np.ndarray


@dataclass(frozen=True)
class TargetBlob:
    """A target as the cost map sees it: predicted ``horizon_s`` ahead.

    Attributes
    ----------
    position_m : ndarray, shape (2,)
    sigma_m : ndarray, shape (2,)
        Gaussian standard deviations, floored at one cell.
    amplitude : float
        ``sqrt(|sigma_state|)`` (eq. 4.9).
    velocity_mps : ndarray, shape (2,)
    """

    position_m: np.ndarray
    sigma_m: np.ndarray
    amplitude: float
    velocity_mps: np.ndarray


@dataclass(frozen=True, eq=False)
class Plan:
    """One planning step's result.

    Attributes
    ----------
    waypoint_m : ndarray, shape (2,)
    u_mps2 : ndarray, shape (2,)
        Commanded acceleration, norm at most the agent's maximum.
    cost_map : ndarray, shape (ny, nx) or None
        ``C_local`` when asked for.
    gradient : ndarray, shape (2,)
        ``grad J`` at the predicted position (cost per metre).
    waypoint_velocity_mps : ndarray, shape (2,)
        ``v_wp`` of eq. 4.2 (zero unless ``gains.velocity_feedforward`` finds a target).
    targets_mean : float
        Mean over the grid of ``C_targets`` as this plan predicted the targets, so that
        ``mean(K) + targets_mean`` is the mission achievement (eq. 4.10).
    steer_m : ndarray, shape (2,) or None
        What the waypoint follower steered at: the waypoint, or the route's next corner.
    """

    waypoint_m: np.ndarray
    u_mps2: np.ndarray
    cost_map: np.ndarray | None = None
    gradient: np.ndarray = field(default_factory=lambda: np.zeros(2))
    waypoint_velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros(2))
    targets_mean: float = 0.0
    steer_m: np.ndarray | None = None


class Workspace:
    """Scratch memory for :func:`plan` on one grid, owned by the caller (the agent node keeps one
    and passes it to every step; results never alias it, so it carries nothing between calls)."""

    def __init__(self, grid: Grid):
        self.grid = grid
        self.cost = np.empty(grid.shape, dtype=np.float32)
        self._rank = 0
        self.gx = self.gy = np.empty((0, 0), dtype=np.float32)

    def factors(self, rank: int) -> tuple[np.ndarray, np.ndarray]:
        """Fortran-order float32 buffers ``(nx, rank)`` and ``(ny, rank)`` for the separable factors."""
        if rank > self._rank:
            # an eighth of headroom, not double: the rank creeps up a target or a peer at a time,
            # and doubling holds many more columns than a large team ever uses
            self._rank = max(rank, self._rank + self._rank // 8)
            self.gx = np.empty((self.grid.nx, self._rank), dtype=np.float32, order="F")
            self.gy = np.empty((self.grid.ny, self._rank), dtype=np.float32, order="F")
        return self.gx[:, :rank], self.gy[:, :rank]


# --------------------------------------------------------------------------- predictions (4.3)


def _free_limits(walls: WallMode, bounds_m) -> MotionLimits:
    return MotionLimits(max_speed_mps=math.inf, max_accel_mps2=math.inf, walls=walls, bounds_m=tuple(bounds_m))


def _steps(horizon_s: float, dt_s: float) -> int:
    return int(round(horizon_s / dt_s))


def predict_states(states: np.ndarray, n: int, dt_s: float, walls: WallMode, bounds_m) -> np.ndarray:
    """States ``(m, 4)`` predicted ``n`` steps with zero input (MovingObject.predict); returns (m, 4).

    With zero input the path is a straight line, ``x_n = F^n x``; the region is convex, so
    a path that starts and ends inside never meets a wall. The others are redone step by
    step by ``common.motion.predict`` with the wall mode (no speed bound: nothing speeds up).
    """
    fn, _ = propagation(dt_s, n, 0.0)
    s = np.asarray(states, dtype=float).reshape(-1, 4)
    # x_n = F^n x (3.10, u = 0)
    cur = s @ fn.T
    if walls is not WallMode.NONE:
        x_min, x_max, y_min, y_max = bounds_m
        # the usual case first: every start and end inside (a NaN fails it and takes the rows' test)
        lo = np.minimum(cur[:, :2], s[:, :2]).min(axis=0, initial=np.inf).tolist()
        hi = np.maximum(cur[:, :2], s[:, :2]).max(axis=0, initial=-np.inf).tolist()
        if lo[0] >= x_min and lo[1] >= y_min and hi[0] <= x_max and hi[1] <= y_max:
            return cur
        lo, hi = (x_min, y_min), (x_max, y_max)
        # outside at the start or the end, either axis (both axes in one comparison)
        out = ((cur[:, :2] < lo) | (cur[:, :2] > hi) | (s[:, :2] < lo) | (s[:, :2] > hi)).any(axis=1)
        if out.any():
            cur[out] = predict(s[out], n * dt_s, dt_s, _free_limits(walls, bounds_m))
    return cur


@dataclass(frozen=True, eq=False)
class _Targets:
    """Predicted targets as arrays: position, sigma, velocity (m, 2); amplitude (m,)."""

    position_m: np.ndarray
    sigma_m: np.ndarray
    amplitude: np.ndarray
    velocity_mps: np.ndarray

    def blobs(self) -> list[TargetBlob]:
        return [TargetBlob(self.position_m[i], self.sigma_m[i], float(self.amplitude[i]), self.velocity_mps[i])
                for i in range(len(self.amplitude))]


def _check_rule(rule: str) -> str:
    if rule not in AMPLITUDE_RULES:
        raise ValueError(f"amplitude_rule must be one of {', '.join(AMPLITUDE_RULES)} (got {rule!r})")
    return rule


def target_amplitude(sd: np.ndarray, *, amplitude_rule: str, tracked_sigma_m=None) -> np.ndarray:
    """Peak ``a`` of each target's Gaussian (eq. 4.9) from its predicted standard deviations.

    Parameters
    ----------
    sd : ndarray, shape (m, 4)
        Standard deviations of the predicted state ``(x, y, vx, vy)`` (m, m/s).
    amplitude_rule : {"norm", "mean"}
        ``"norm"``: ``sqrt(|sigma_state|)`` (eq. 4.9 as printed); ``"mean"``:
        ``sqrt(mean sigma_state)`` (the text above it: "derived from the mean value of the
        standard deviation of the full state estimate").
    tracked_sigma_m : ndarray, shape (2,), optional
        Position standard deviations ``s_0`` (per axis) of a target tracked well enough;
        None: no gate (every target attracts with the full amplitude).

    Returns
    -------
    ndarray, shape (m,)
        Without the gate the rule's value. With it ``a = g A(sigma')``, the gate
        ``g = clip(r - 1, 0, 1)``, ``r = max(sigma_x / s_0x, sigma_y / s_0y)``, and ``sigma'``
        the standard deviations with the position ones capped at ``s_0``: zero while the
        target is tracked well enough (``r <= 1``), full from ``r = 2`` on, linear between;
        continuous, non-decreasing in every standard deviation, and never above the
        rule's value at ``s_0``.

    Notes
    -----
    Why the gate (issue 12, item 5): eq. 4.9's amplitude only shrinks like ``sqrt(sigma)``,
    so a target just seen still pulls with ``w a ~ 4.5-6.8`` (the horizon's process noise
    alone gives it ``sigma ~ 2 m``), more than the contrast of unexplored space
    (``w_r K``, a few units), and a target unseen for a minute pulls with ``~20-40``: with
    static targets the team circles the first ones found. ``s_0 = hw / 3`` (fraction 1/3)
    puts 3 sigma of the position inside the footprint of an agent over the prediction, so
    the target is found again when an agent returns; the cap keeps a lost target from
    pulling harder than one just tracked well enough.
    """
    sd = np.asarray(sd, dtype=float).reshape(-1, 4)
    rule = _check_rule(amplitude_rule)
    if tracked_sigma_m is None:
        return _thesis_amplitude(sd, rule)
    s0 = np.asarray(tracked_sigma_m, dtype=float).reshape(2)
    # g = clip(max(sigma / s_0) - 1, 0, 1)
    gate = np.clip(np.max(sd[:, :2] / s0, axis=1) - 1.0, 0.0, 1.0)
    # the amplitude of eq. 4.9 with the position sigmas capped at s_0
    capped = np.concatenate([np.minimum(sd[:, :2], s0), sd[:, 2:]], axis=1)
    return gate * _thesis_amplitude(capped, rule)


def _thesis_amplitude(sd: np.ndarray, rule: str) -> np.ndarray:
    if rule == "mean":
        # a = sqrt(mean sigma_state) (4.2 text)
        return np.sqrt(sd.mean(axis=1))
    # a = sqrt(|sigma_state|) (4.9); |s| = sqrt(sum s^2), np.linalg.norm's arithmetic without its wrapper
    return np.sqrt(np.sqrt(np.add.reduce(sd * sd, axis=1)))


def tracked_sigma(camera_half_width_m, fraction: float):
    """``s_0 = fraction * (hx, hy)``: the position standard deviations below which a target counts
    as tracked well enough (shape (2,)), or None (no gate) without a camera or with ``fraction = 0``."""
    if camera_half_width_m is None or fraction <= 0.0:
        return None
    return fraction * np.asarray(camera_half_width_m, dtype=float).reshape(2)


def _predict_targets(targets: Sequence[Target], grid: Grid, horizon_s: float, dt_s: float,
                     accel_sigma_mps2: float, amplitude_rule: str, tracked_sigma_m=None) -> _Targets:
    states, covs = zip(*targets) if targets else ((), ())
    states = np.array(states, dtype=float).reshape(-1, 4)
    covs = np.array(covs, dtype=float).reshape(-1, 4, 4)
    n = _steps(horizon_s, dt_s)
    fn, qn = propagation(dt_s, n, accel_sigma_mps2)
    xp = predict_states(states, n, dt_s, WallMode.BOUNCE, grid.bounds_m)
    # P_n = F^n P F^nT + Q_n (3.17 applied n times)
    p = fn @ covs @ fn.T + qn
    sd = np.sqrt(np.maximum(np.diagonal(p, axis1=1, axis2=2), 0.0))
    sigma = np.maximum(sd[:, :2], np.array([grid.dx_m, grid.dy_m]))
    amp = target_amplitude(sd, amplitude_rule=amplitude_rule, tracked_sigma_m=tracked_sigma_m)
    return _Targets(position_m=xp[:, :2], sigma_m=sigma, amplitude=amp, velocity_mps=xp[:, 2:])


def predict_target(state, covariance, grid: Grid, horizon_s: float, dt_s: float,
                   accel_sigma_mps2: float, *, amplitude_rule: str, tracked_sigma_m=None) -> TargetBlob:
    """A target estimate predicted ``horizon_s`` ahead, as the cost map's Gaussian (eq. 4.9).

    Position: the motion model with walls that bounce; covariance:
    ``P = F P F^T + Q`` repeated (the filter's prediction, eq. 3.17); amplitude:
    :func:`target_amplitude` of the predicted standard deviations.

    Public API for one estimate (analysis, tests): the step predicts all its targets at once,
    by the same arithmetic.
    """
    return _predict_targets([(state, covariance)], grid, horizon_s, dt_s, accel_sigma_mps2, amplitude_rule,
                            tracked_sigma_m).blobs()[0]


def predict_own(state, last_u_mps2, horizon_s: float, dt_s: float, limits: MotionLimits) -> np.ndarray:
    """The agent's own state ``horizon_s`` ahead (MovingObject.predict: last input on the first step).

    The steps of ``common.motion.predict`` with ``apply_limits`` (walls, then the speed
    bound) on Python floats: equal to it up to rounding, and cheaper than its per-step small
    numpy calls.
    """
    x, y, vx, vy = np.asarray(state, dtype=float).tolist()
    ux, uy = np.asarray(last_u_mps2, dtype=float).tolist()
    x_min, x_max, y_min, y_max = limits.bounds_m
    bounce, walls = limits.walls is WallMode.BOUNCE, limits.walls is not WallMode.NONE
    vmax = limits.max_speed_mps
    h = dt_s ** 2 / 2.0
    for _ in range(int(round(horizon_s / dt_s))):
        # x_k = F x_{k-1} + B u_{k-1} (3.10), the input on the first step only
        x, y, vx, vy = x + dt_s * vx + h * ux, y + dt_s * vy + h * uy, vx + dt_s * ux, vy + dt_s * uy
        ux = uy = 0.0
        if walls and (x < x_min or x > x_max):
            if bounce:
                x, vx = min(max(2 * x_min - x if x < x_min else 2 * x_max - x, x_min), x_max), -vx
            else:
                x, vx = min(max(x, x_min), x_max), 0.0
        if walls and (y < y_min or y > y_max):
            if bounce:
                y, vy = min(max(2 * y_min - y if y < y_min else 2 * y_max - y, y_min), y_max), -vy
            else:
                y, vy = min(max(y, y_min), y_max), 0.0
        speed = math.hypot(vx, vy)
        if speed > vmax:
            vx, vy = vx * (vmax / speed), vy * (vmax / speed)
    return np.array([x, y, vx, vy])


# --------------------------------------------------------------------------- cost terms


def base_map(grid: Grid, center_m, no_fly_zones: Sequence[NoFlyZone] = ()) -> BaseMap:
    """``C_base`` of a region (createBaseMap) with its no-fly zones.

    Raises ValueError when the no-fly zones cover every cell (no waypoint possible).
    """
    cx, cy = (float(c) for c in center_m)
    x2 = (grid.x_centers_m - cx) ** 2
    y2 = (grid.y_centers_m - cy) ** 2
    top = float(x2.max() + y2.max())
    x_part, y_part = x2 / top, y2 / top
    # C_base = |r - c|^2 / max |r - c|^2
    values = x_part[None, :] + y_part[:, None]
    nfz = np.zeros(grid.shape, dtype=bool)
    if no_fly_zones:
        x, y = grid.mesh()
        for z in no_fly_zones:
            verts = np.asarray(z.vertices_m, dtype=float)
            if verts.ndim != 2 or verts.shape[0] < 3 or verts.shape[1] != 2 or not np.all(np.isfinite(verts)):
                raise ValueError(f"no-fly zone {z.name!r} needs at least 3 finite (x, y) vertices")
            nfz |= points_in_polygon(x, y, verts)
    if nfz.all():
        raise ValueError("the no-fly zones cover the whole region: no cell can be a waypoint")
    values[nfz] = NFZ_COST
    flat = np.flatnonzero(nfz)
    values.flags.writeable = False
    eligible = ~nfz
    eligible.flags.writeable = False
    return BaseMap(grid=grid, values=values, eligible=eligible, x_part=x_part, y_part=y_part, nfz_flat=flat,
                   nfz_extra=NFZ_COST - (x_part[flat % grid.nx] + y_part[flat // grid.nx]))


def exploration(knowledge: np.ndarray) -> np.ndarray:
    """``C_region = K`` (eq. 4.8), float64."""
    return np.array(knowledge, dtype=np.float64)


def target_attraction(grid: Grid, targets: Sequence[TargetBlob]) -> np.ndarray:
    """``C_targets = -sum a G(position, sigma)`` (eq. 4.9), full grid, float64."""
    x, y = grid.mesh()
    out = np.zeros(grid.shape)
    for t in targets:
        (mx, my), (sx, sy) = t.position_m, t.sigma_m
        out -= t.amplitude * np.exp(-0.5 * (((x - mx) / sx) ** 2 + ((y - my) / sy) ** 2))
    return out


def agent_repulsion(grid: Grid, positions_m: Sequence, half_widths_m: Sequence) -> np.ndarray:
    """``C_agents = sum min(10, 1 / ((dx/hx)^2 + (dy/hy)^2))`` (eq. 4.11), full grid, float64."""
    x, y = grid.mesh()
    out = np.zeros(grid.shape)
    for (px, py), (hx, hy) in zip(positions_m, half_widths_m):
        q = ((x - px) / hx) ** 2 + ((y - py) / hy) ** 2
        # min(10, 1/q) without dividing by zero
        out += 1.0 / np.maximum(q, 1.0 / REPULSION_CAP)
    return out


def waypoint_repulsion(grid: Grid, waypoints_m: Sequence, half_widths_m: Sequence) -> np.ndarray:
    """``C_waypoints = sum G(waypoint, sigma = half widths)`` (eq. 4.12), peak 1, full grid, float64."""
    x, y = grid.mesh()
    out = np.zeros(grid.shape)
    for (wx, wy), (hx, hy) in zip(waypoints_m, half_widths_m):
        out += np.exp(-0.5 * (((x - wx) / hx) ** 2 + ((y - wy) / hy) ** 2))
    return out


def state_deviation(grid: Grid, predicted_m, max_speed_mps: float) -> np.ndarray:
    """``C_time = 1e-2 |r - r_pred|^2 / (2 v_max^2)`` (eq. 4.13, getStateDeviationMap), float64."""
    px, py = (float(c) for c in predicted_m)
    x, y = grid.mesh()
    return STATE_DEVIATION_SCALE * ((x - px) ** 2 + (y - py) ** 2) / (2.0 * max_speed_mps ** 2)


def _targets_mean(grid: Grid, t: _Targets) -> float:
    """Mean over the grid of ``C_targets`` (eq. 4.9), from the separable sums."""
    if len(t.amplitude) == 0:
        return 0.0
    gx = _gauss_cols(grid.x_centers_m, t.position_m[:, 0], t.sigma_m[:, 0]).sum(axis=0)
    gy = _gauss_cols(grid.y_centers_m, t.position_m[:, 1], t.sigma_m[:, 1]).sum(axis=0)
    return -float(np.sum(t.amplitude * gx * gy)) / (grid.nx * grid.ny)


# --------------------------------------------------------------------------- exponential sum for 1/q


@lru_cache(maxsize=32)
def inverse_exp_sum(log2_ratio: int) -> tuple[np.ndarray, np.ndarray, float]:
    """``1/u ~= sum_m c_m exp(-t_m u)`` on ``1 <= u <= 2^log2_ratio``, relative error <= REPULSION_RTOL
    (the exponential sum that makes the agent repulsion separable; cached per range).

    Exponents log-spaced from ``exp(-ln R - 1)`` to ``exp(1.5)``, weights by least squares on
    the relative error; terms are added until the bound holds on a dense check with all
    weights positive (a sum of positive terms has no cancellation in float32). When no
    such fit exists the fit for twice the range is used (it covers this one).

    Returns
    -------
    t, c : ndarray, shape (m,), read-only
        Exponents (ascending) and weights, all positive.
    err : float
        The largest relative error on the check points, at most ``REPULSION_RTOL``.
    """
    if log2_ratio > 40:
        raise ValueError(f"agent repulsion range 2^{log2_ratio} is too large for the exponential sum")
    ratio = 2.0 ** log2_ratio
    u = np.geomspace(1.0, ratio, 4000)
    check = np.geomspace(1.0, ratio, 40000)
    for m in range(4, 41):
        t = np.exp(np.linspace(-math.log(ratio) - 1.0, 1.5, m))
        a = u[:, None] * np.exp(-np.outer(u, t))
        c, *_ = np.linalg.lstsq(a, np.ones_like(u), rcond=None)
        err = float(np.abs(check * (np.exp(-np.outer(check, t)) @ c) - 1.0).max())
        if err <= REPULSION_RTOL and np.all(c > 0):
            t.flags.writeable = False
            c.flags.writeable = False
            return t, c, err
    return inverse_exp_sum(log2_ratio + 1)


def _repulsion_ratio(grid: Grid, positions: np.ndarray, half_widths: np.ndarray) -> int:
    """``ceil(log2(max q / q_near))``, at least 1, over all cells and agents.

    The distance per axis is at least the grid's span, so agents inside the region always
    get the same range (one fit per grid and camera, see :func:`warm_up`).
    """
    xs, ys = grid.x_centers_m, grid.y_centers_m
    span_x, span_y = xs[-1] - xs[0], ys[-1] - ys[0]
    dx = np.maximum(np.maximum(np.abs(xs[0] - positions[:, 0]), np.abs(xs[-1] - positions[:, 0])),
                    span_x) / half_widths[:, 0]
    dy = np.maximum(np.maximum(np.abs(ys[0] - positions[:, 1]), np.abs(ys[-1] - positions[:, 1])),
                    span_y) / half_widths[:, 1]
    qmax = float((dx * dx + dy * dy).max()) / _Q_NEAR
    return max(1, int(math.ceil(math.log2(max(qmax, 2.0)))))


def warm_up(grid: Grid, half_width_m) -> None:
    """Fit the agent-repulsion exponential sum for this grid and camera now (cached per
    process) rather than in the first :func:`plan` (which would be the slowest step), and on large grids
    build the far field's interpolation bases."""
    hw = np.asarray(half_width_m, dtype=float)
    inverse_exp_sum(_repulsion_ratio(grid, np.array([grid.center_m]), hw[None, :]))
    if grid.nx * grid.ny >= _FAR_MIN_CELLS:
        _chebyshev_basis(grid, 0)
        _chebyshev_basis(grid, 1)


def fast_tolerance(weights: CostWeights, n_peers: int, cost_scale: float) -> float:
    """Bound on ``|plan cost map - local_cost(cost_terms)|`` per cell (the float64 map).

    ``cost_scale`` is ``max |C_local|``. Float32 assembly rounds to about ``_COST_RTOL`` of it;
    the exponential sum errs by at most ``REPULSION_RTOL / q <= REPULSION_RTOL`` per agent
    outside the agents' rectangles (exact inside), and on large grids its wide terms, merged
    by interpolation (:func:`_far_field`), by at most ``FARFIELD_ATOL`` more.
    """
    return (_COST_RTOL * cost_scale + weights.agent_repulsion * n_peers * (REPULSION_RTOL * 1.01 + FARFIELD_ATOL)
            + 1e-6)


# --------------------------------------------------------------------------- planning


@dataclass(frozen=True, eq=False)
class _Inputs:
    k: np.ndarray
    state: np.ndarray
    own_pred: np.ndarray   # (2,)
    peer_pos: np.ndarray   # (p, 2), predicted
    peer_wp: np.ndarray    # (p, 2)
    peer_hw: np.ndarray    # (p, 2)
    targets: _Targets


def _prepare(own: Own, peers: Sequence[Peer], targets: Sequence[Target], maps: Maps, cfg: PlanConfig) -> _Inputs:
    if np.shape(maps.knowledge) != maps.grid.shape:
        raise ValueError(f"the knowledge map {np.shape(maps.knowledge)} is not on the base map's grid "
                         f"{maps.grid.shape}")
    gains, dt_s, limits = cfg.gains, cfg.dt_s, own.limits
    state = np.asarray(own.state, dtype=float)
    u_last = np.zeros(2) if own.last_u_mps2 is None else own.last_u_mps2
    own_pred = predict_own(state, u_last, gains.horizon_s, dt_s, limits)[:2]
    # the columns in one pass (unpacking a tuple subclass element by element is slower)
    states, waypoints, half_widths = zip(*peers) if peers else ((), (), ())
    ps = np.array(states, dtype=float).reshape(-1, 4)
    pw = np.array(waypoints, dtype=float).reshape(-1, 2)
    ph = np.array(half_widths, dtype=float).reshape(-1, 2)
    peer_pos = predict_states(ps, _steps(gains.horizon_s, dt_s), dt_s, limits.walls, limits.bounds_m)[:, :2]
    # the amplitude rule and s_0 of target_amplitude
    s0 = tracked_sigma(cfg.camera_half_width_m, float(gains.tracked_sigma_fraction))
    tg = _predict_targets(targets, maps.grid, gains.horizon_s, dt_s, cfg.target_accel_sigma_mps2,
                          _check_rule(gains.target_amplitude), s0)
    return _Inputs(k=np.asarray(maps.knowledge), state=state, own_pred=own_pred, peer_pos=peer_pos, peer_wp=pw,
                   peer_hw=ph, targets=tg)


def local_gradient(grid: Grid, cost: np.ndarray, pos: np.ndarray, radius_m: float) -> np.ndarray:
    """``grad J`` (computeLocalGradient): the mean ``np.gradient`` of ``cost`` (ny, nx) over the
    cells within ``radius_m`` of ``pos`` (2,), per metre, shape (2,); zero when ``pos`` is outside
    the region or the window is thinner than two cells."""
    if not grid.contains(pos[0], pos[1]):
        return np.zeros(2)
    rows, cols = grid.window(pos[0] - radius_m, pos[0] + radius_m, pos[1] - radius_m, pos[1] + radius_m)
    win = np.asarray(cost[rows, cols], dtype=np.float64)
    if win.shape[0] < 2 or win.shape[1] < 2:
        return np.zeros(2)
    # mean of np.gradient (one-sided at the edges, central inside): the central differences
    # telescope, leaving 1.5 (w_last - w_0) - 0.5 (w_last-1 - w_1) per line
    h, w = win.shape
    c, r = win.sum(axis=0).tolist(), win.sum(axis=1).tolist()
    sx = 1.5 * (c[-1] - c[0]) - 0.5 * (c[-2] - c[1])
    sy = 1.5 * (r[-1] - r[0]) - 0.5 * (r[-2] - r[1])
    return np.array([sx / (grid.dx_m * h * w), sy / (grid.dy_m * h * w)])


def _input(state, waypoint, wp_velocity, gradient, gains: ControllerGains, max_accel: float) -> np.ndarray:
    r, v = state[:2], state[2:]
    if gains.velocity_feedforward:
        # u_wp = K (r_wp - r + K_vel (v_wp - v))  (4.2)
        u_wp = gains.feedback_gain * (waypoint - r + gains.velocity_gain * (wp_velocity - v))
    else:
        # u_wp = K (r_wp - r - K_vel v)  (4.1)
        u_wp = gains.feedback_gain * (waypoint - r - gains.velocity_gain * v)
    # u = u_wp + u_grad, u_grad = -K_grad grad J  (4.3, 4.4)
    return clamp_input(u_wp - gains.gradient_gain * gradient, max_accel)


def _waypoint_velocity(waypoint: np.ndarray, t: _Targets, gains: ControllerGains) -> np.ndarray:
    """``v_wp`` of eq. 4.2: the velocity of the target the waypoint sits on, else zero."""
    if not gains.velocity_feedforward or len(t.amplitude) == 0:
        return np.zeros(2)
    m2 = np.sum(((waypoint[None, :] - t.position_m) / t.sigma_m) ** 2, axis=1)
    pull = np.where(m2 <= FEEDFORWARD_SIGMAS ** 2, t.amplitude * np.exp(-0.5 * m2), -1.0)
    best = int(np.argmax(pull))
    return t.velocity_mps[best].copy() if pull[best] >= 0 else np.zeros(2)


def _argmin_eligible(cost: np.ndarray, eligible: np.ndarray) -> int:
    idx = int(np.argmin(cost))
    if eligible.reshape(-1)[idx]:
        return idx
    return int(np.argmin(np.where(eligible, cost, np.inf)))


def _cell_centre(grid: Grid, idx: int) -> np.ndarray:
    i, j = divmod(idx, grid.nx)
    return np.array([grid.x_centers_m[j], grid.y_centers_m[i]])


def cost_terms(own: Own, peers: Sequence[Peer], targets: Sequence[Target], maps: Maps, cfg: PlanConfig) -> dict:
    """The unweighted cost terms of a plan, each over the full grid in float64 (for plots and
    map queries; :func:`plan` sums them by the fast path).

    Returns
    -------
    dict name -> ndarray, shape (ny, nx), float64
        ``base, region, targets, agents, waypoints, deviation`` (the module docstring's terms),
        with the peers and targets predicted ``gains.horizon_s`` ahead as :func:`plan` does.
    """
    grid, inp = maps.grid, _prepare(own, peers, targets, maps, cfg)
    return {
        "base": np.array(maps.base.values),
        "region": exploration(inp.k),
        "targets": target_attraction(grid, inp.targets.blobs()),
        "agents": agent_repulsion(grid, inp.peer_pos, inp.peer_hw),
        "waypoints": waypoint_repulsion(grid, inp.peer_wp, inp.peer_hw),
        "deviation": state_deviation(grid, inp.own_pred, own.limits.max_speed_mps),
    }


def local_cost(terms: dict, weights: CostWeights) -> np.ndarray:
    """``C_local = sum w_i C_i`` (eq. 4.14) of :func:`cost_terms`' terms, float64 (ny, nx)."""
    w = weights
    return (w.base_multiplier * terms["base"] + w.region_exploration * terms["region"]
            + w.target_attraction * terms["targets"] + w.agent_repulsion * terms["agents"]
            + w.waypoint_repulsion * terms["waypoints"] + w.state_deviation * terms["deviation"])


def _finish(grid: Grid, cost: np.ndarray, base: BaseMap, inp: _Inputs, own_limits: MotionLimits,
            gains: ControllerGains, dt_s: float, route: RouteMap | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    wp = _cell_centre(grid, _argmin_eligible(cost, base.eligible))
    grad = local_gradient(grid, cost, inp.own_pred, own_limits.max_speed_mps * dt_s)
    v_wp = _waypoint_velocity(wp, inp.targets, gains)
    # the follower steers at the route's next corner while a zone stands between us and the waypoint
    steer = wp if route is None else next_point(route, inp.state[:2], wp)
    if steer is not wp and np.any(steer != wp):
        v_wp = np.zeros(2)
    u = _input(inp.state, steer, v_wp, grad, gains, own_limits.max_accel_mps2)
    return wp, u, grad, v_wp, steer


def _gauss_cols(centres: np.ndarray, means: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """``exp(-(c - mu)^2 / 2 sigma^2)``, shape (len(centres), len(means)), float64."""
    z = (centres[:, None] - means[None, :]) / sigmas[None, :]
    # exp(-700) is still normal in float64: no slow underflow for far-away cells; the cap
    # stays clear of exp's range edge (near -708 numpy's vector exp takes a much slower path).
    # Capped entries get the constant and exp runs only on the others: the same values as
    # exp(-min(z^2 / 2, 700)), half the time on a fine grid where most cells are far.
    arg = np.multiply(-0.5 * z, z, out=z)
    return np.exp(arg, out=np.full(arg.shape, _EXP_CAP64), where=arg > -_EXP_ARG_CAP64)


def _exp_neg32(arg: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``exp(-arg)`` in float32 for ``arg >= 0``, the argument capped at ``_EXP_ARG_CAP``.

    The cap keeps every factor of the matrix product a normal float32 (>= 2e-16), so that
    no product is subnormal: subnormal arithmetic slows BLAS down by an order of magnitude.
    The values it raises were below 2e-16 of their term's peak.
    """
    a = np.minimum(arg, np.float32(_EXP_ARG_CAP), out=out, dtype=np.float32)
    np.negative(a, out=a)
    return np.exp(a, out=a)


def _fast_cost(grid: Grid, base: BaseMap, weights: CostWeights, inp: _Inputs, vmax: float,
               ws: Workspace) -> None:
    """``C_local`` into ``ws.cost`` (float32, C order): ``w_r K + GX GY^T`` plus exact corrections.

    Columns of ``GX`` / ``GY``: two for the separable quadratic part, then one axis-aligned
    Gaussian ``w exp(-(x - mu)^2 / 2 s^2)`` per target, per peer waypoint and per term of
    each peer's exponential sum (``exp(-t (dx/hx)^2)`` is a Gaussian of ``s = hx / sqrt(2 t)``).
    """
    xs, ys = grid.x_centers_m, grid.y_centers_m
    xs32, ys32 = _centres32(grid)
    w = weights
    tg = inp.targets
    n_p = len(inp.peer_pos)
    repel = n_p > 0 and w.agent_repulsion != 0.0
    mu_x, mu_y, s_x, s_y, amp = [tg.position_m[:, 0]], [tg.position_m[:, 1]], [tg.sigma_m[:, 0]], \
        [tg.sigma_m[:, 1]], [-w.target_attraction * tg.amplitude]
    if n_p:
        mu_x.append(inp.peer_wp[:, 0])
        mu_y.append(inp.peer_wp[:, 1])
        s_x.append(inp.peer_hw[:, 0])
        s_y.append(inp.peer_hw[:, 1])
        amp.append(np.full(n_p, w.waypoint_repulsion))
    n_m = n_w = 0
    if repel:
        t, c, _ = inverse_exp_sum(_repulsion_ratio(grid, inp.peer_pos, inp.peer_hw))
        tq, cq = t / _Q_NEAR, w.agent_repulsion * c / _Q_NEAR
        n_m = len(t)
        n_w = _wide_terms(grid, tq, inp.peer_hw)
        if n_w:
            # narrow terms first, the wide ones last: the product below skips those columns
            tq, cq = tq[::-1], cq[::-1]
    mu_x, mu_y = np.concatenate(mu_x), np.concatenate(mu_y)
    inv_x, inv_y = 1.0 / (math.sqrt(2.0) * np.concatenate(s_x)), 1.0 / (math.sqrt(2.0) * np.concatenate(s_y))
    amp = np.concatenate(amp)
    # columns: the merged far field (n_far), base and travel (2), Gaussians, the exponential sum
    n_far = _FAR_DEGREE + 1 if n_w else 0
    first = n_far + 2 + len(amp)
    rank = first + n_p * n_m
    out = ws.cost
    gx_all, gy_all = ws.factors(rank)
    gx, gy = gx_all[:, n_far:], gy_all[:, n_far:]
    # base and travel terms: f(x) + g(y) = [f, 1] . [1, g]  (createBaseMap, 4.13)
    dev = w.state_deviation * STATE_DEVIATION_SCALE / (2.0 * vmax * vmax)
    gx[:, 0] = w.base_multiplier * base.x_part + dev * (xs - inp.own_pred[0]) ** 2
    gy[:, 0] = 1.0
    gx[:, 1] = 1.0
    gy[:, 1] = w.base_multiplier * base.y_part + dev * (ys - inp.own_pred[1]) ** 2
    g0 = first - n_far
    if g0 > 2:
        # targets (4.9), waypoints (4.12): a exp(-((x - mu) / (sqrt2 s))^2)
        _gaussian_columns(xs32, mu_x, inv_x, amp, gx[:, 2:g0])
        _gaussian_columns(ys32, mu_y, inv_y, None, gy[:, 2:g0])
    if repel:
        # 1/q ~= sum_m c_m exp(-t_m (dx/hx)^2) exp(-t_m (dy/hy)^2)  (4.11, exponential sum)
        # only the terms the product holds: the wide ones (last) are merged below, and the
        # correction evaluates them on its rectangles alone
        n_in = n_m - n_w
        _exp_sum_columns(xs32, inp.peer_pos[:, 0], inp.peer_hw[:, 0], tq[:n_in], cq[:n_in], gx[:, g0:g0 + n_in * n_p])
        _exp_sum_columns(ys32, inp.peer_pos[:, 1], inp.peer_hw[:, 1], tq[:n_in], None, gy[:, g0:g0 + n_in * n_p])
    if n_w:
        # the wide terms of every agent as one interpolated block of n_far columns
        _far_field(grid, inp.peer_pos, inp.peer_hw, tq[-n_w:], cq[-n_w:], gx_all[:, :n_far], gy_all[:, :n_far])
    # C = w_r K  (4.8, 4.14)
    np.multiply(inp.k, np.float32(w.region_exploration), out=out, casting="unsafe")
    # C += GX GY^T; out.T is the Fortran-order (nx, ny) view of the C-order map
    used = rank - n_w * n_p
    res = blas.sgemm(1.0, gx_all[:, :used], gy_all[:, :used], beta=1.0, c=out.T, overwrite_c=True, trans_b=True)
    if not np.shares_memory(res, out):
        out[...] = res.T
    if len(base.nfz_flat):
        flat = out.reshape(-1)
        flat[base.nfz_flat] += (w.base_multiplier * base.nfz_extra).astype(np.float32)
    if repel:
        _repulsion_fix(grid, inp, gx[:, g0:], gy[:, g0:], n_m - n_w, w.agent_repulsion, out, tq[n_m - n_w:],
                       cq[n_m - n_w:])


def _wide_terms(grid: Grid, t: np.ndarray, half_widths: np.ndarray) -> int:
    """How many terms of the exponential sum (``t`` ascending) :func:`_far_field` merges: on grids
    of ``_FAR_MIN_CELLS`` or more, those whose Gaussians (``sigma = h / sqrt(2 t)``, every agent's
    ``h``) are at least ``1 / _FAR_SPAN_SIGMAS`` of the grid's span on both axes; 0 when merging
    them would not save columns."""
    if grid.nx * grid.ny < _FAR_MIN_CELLS:
        return 0
    xs, ys = grid.x_centers_m, grid.y_centers_m
    span = np.array([xs[-1] - xs[0], ys[-1] - ys[0]])
    sigma_min = half_widths.min(axis=0)[None, :] / np.sqrt(2.0 * t)[:, None]   # (m, 2)
    wide = int(np.all(span <= _FAR_SPAN_SIGMAS * sigma_min, axis=1).sum())
    # wide terms come first (t ascending); merging pays when they fill more columns than the basis
    return wide if wide * len(half_widths) > _FAR_DEGREE + 1 else 0


@lru_cache(maxsize=8)
def _chebyshev_basis(grid: Grid, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points (first kind) of degree ``_FAR_DEGREE`` on the span of the grid's cell
    centres along ``axis`` (0: x, 1: y), and the Lagrange basis at the centres (barycentric
    form), shape ``(n, _FAR_DEGREE + 1)``."""
    c = grid.x_centers_m if axis == 0 else grid.y_centers_m
    lo, hi = c[0], c[-1]
    k = np.arange(_FAR_DEGREE + 1)
    theta = np.pi * (k + 0.5) / (_FAR_DEGREE + 1)
    nodes = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.cos(theta)
    weights = (-1.0) ** k * np.sin(theta)
    diff = c[:, None] - nodes[None, :]
    exact = diff == 0.0
    with np.errstate(divide="ignore"):
        basis = np.where(exact.any(axis=1, keepdims=True), exact.astype(float), weights / diff)
    basis /= basis.sum(axis=1, keepdims=True)
    nodes.flags.writeable = basis.flags.writeable = False
    return nodes, basis


def _far_field(grid: Grid, pos: np.ndarray, half: np.ndarray, t: np.ndarray, c: np.ndarray,
               out_x: np.ndarray, out_y: np.ndarray) -> None:
    """The wide terms of every agent's exponential sum as ``out_x out_y^T``, ``_FAR_DEGREE + 1`` columns.

    ``sum_{m, p} c_m exp(-t_m (dx_p/hx_p)^2) exp(-t_m (dy_p/hy_p)^2)`` is, per axis, interpolated
    at the Chebyshev points (``Lx``, ``Ly`` the Lagrange bases at the cell centres):
    ``Lx (Ex Ey^T) Ly^T`` with ``Ex``, ``Ey`` the factors at the points, so ``out_x = Lx M``,
    ``M = Ex Ey^T`` (float64), and ``out_y = Ly``. Gaussians no narrower than
    ``1 / _FAR_SPAN_SIGMAS`` of the span interpolate to ``1e-8`` of their peak at this degree
    (a test checks it); ``FARFIELD_ATOL`` bounds the sum's error per agent.

    Parameters
    ----------
    pos, half : ndarray, shape (p, 2)
        Agents' predicted positions and camera half widths.
    t, c : ndarray, shape (m,)
        The wide terms' exponents and weights.
    out_x : ndarray, shape (nx, _FAR_DEGREE + 1)
    out_y : ndarray, shape (ny, _FAR_DEGREE + 1)
    """
    nodes_x, lx = _chebyshev_basis(grid, 0)
    nodes_y, ly = _chebyshev_basis(grid, 1)
    ax = ((nodes_x[:, None] - pos[None, :, 0]) / half[None, :, 0]) ** 2      # (k, p)
    ay = ((nodes_y[:, None] - pos[None, :, 1]) / half[None, :, 1]) ** 2
    # factors at the points, one column per (term, agent)
    ex = (c[None, :, None] * np.exp(-t[None, :, None] * ax[:, None, :])).reshape(len(nodes_x), -1)
    ey = np.exp(-t[None, :, None] * ay[:, None, :]).reshape(len(nodes_y), -1)
    out_x[...] = lx @ (ex @ ey.T)
    out_y[...] = ly


@lru_cache(maxsize=16)
def _centres32(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """The grid's cell centres along x and y as float32 (read-only), for the float32 factors."""
    xs, ys = grid.x_centers_m.astype(np.float32), grid.y_centers_m.astype(np.float32)
    xs.flags.writeable = ys.flags.writeable = False
    return xs, ys


def _gaussian_columns(centres: np.ndarray, mu: np.ndarray, inv: np.ndarray, amp: np.ndarray | None,
                      out: np.ndarray) -> None:
    """``out[i, c] = amp[c] exp(-((centres[i] - mu[c]) inv[c])^2)`` in float32 (``out`` (n, r)).

    Computed on ``out.T`` (C-ordered for the Fortran-ordered blocks of ``Workspace.factors``):
    numpy's broadcasting is several times faster with one scalar per contiguous row.
    """
    o = out.T
    np.subtract(centres.astype(np.float32, copy=False)[None, :], mu.astype(np.float32)[:, None], out=o)
    np.multiply(o, inv.astype(np.float32)[:, None], out=o)
    np.square(o, out=o)
    _exp_neg32(o, out=o)
    if amp is not None:
        np.multiply(o, amp.astype(np.float32)[:, None], out=o)


def _exp_sum_columns(centres: np.ndarray, pos: np.ndarray, half: np.ndarray, t: np.ndarray, amp: np.ndarray | None,
                     out: np.ndarray) -> None:
    """``out[i, k p_n + p] = amp[k] exp(-t[k] ((centres[i] - pos[p]) / half[p])^2)`` in float32.

    ``out`` (n, m p_n) holds the ``p_n`` agents' columns of term ``k`` side by side (term-major:
    then every pass below runs over contiguous rows with one scalar per term). The squared
    distance ``(dx / hx)^2`` is formed once per agent and scaled by each ``-t_k`` (the argument
    capped as in :func:`_exp_neg32`): two passes over the block fewer than
    :func:`_gaussian_columns`.
    """
    n, n_p, n_m = len(centres), len(pos), len(t)
    d = np.subtract(centres.astype(np.float32, copy=False)[None, :], pos.astype(np.float32)[:, None])
    d /= half.astype(np.float32)[:, None]
    d *= d
    # out.T is C-ordered (m p_n, n) when out is a Fortran-ordered block (Workspace.factors)
    blk = out.T.reshape(n_m, n_p, n) if out.T.flags.c_contiguous else np.empty((n_m, n_p, n), dtype=np.float32)
    # -t_k (dx/hx)^2, capped at -_EXP_ARG_CAP, then exp
    np.multiply((-t).astype(np.float32)[:, None, None], d[None, :, :], out=blk)
    np.maximum(blk, np.float32(-_EXP_ARG_CAP), out=blk)
    np.exp(blk, out=blk)
    if amp is not None:
        np.multiply(blk, amp.astype(np.float32)[:, None, None], out=blk)
    if not np.shares_memory(blk, out):
        out[...] = blk.reshape(n_m * n_p, n).T


def _windows(grid: Grid, centre: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, ...]:
    """:meth:`Grid.window` of ``centre +- half`` for many rectangles: ``i0, i1, j0, j1`` arrays."""
    # both axes at once, columns (x, y): the same arithmetic per element as Grid.window
    origin, cell = _origin_cell(grid)
    lo = np.maximum(np.ceil((centre - half - origin) / cell - 0.5).astype(np.int64), 0)
    hi = np.minimum(np.floor((centre + half - origin) / cell - 0.5).astype(np.int64) + 1, (grid.nx, grid.ny))
    hi = np.maximum(lo, hi)
    return lo[:, 1], hi[:, 1], lo[:, 0], hi[:, 0]


@lru_cache(maxsize=16)
def _origin_cell(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """``(x0, y0)`` and ``(dx, dy)`` of the grid, read-only."""
    origin, cell = np.array([grid.x0_m, grid.y0_m]), np.array([grid.dx_m, grid.dy_m])
    origin.flags.writeable = cell.flags.writeable = False
    return origin, cell


def _exp_sum_at(centres32: np.ndarray, idx: np.ndarray, pos: np.ndarray, half: np.ndarray, t: np.ndarray,
                amp: np.ndarray | None) -> np.ndarray:
    """``out[p, w, k]``: :func:`_exp_sum_columns`' value of agent ``p``'s term ``k`` at cell
    ``idx[p, w]``, by the same float32 operations element by element (so bit for bit the
    column's entry), for the cells of the correction's rectangles only. ``idx`` (p, W); returns
    (p, W, len(t)), C order."""
    d = np.subtract(centres32[idx], pos.astype(np.float32)[:, None])
    d /= half.astype(np.float32)[:, None]
    d *= d
    blk = np.multiply(d[:, :, None], (-t).astype(np.float32)[None, None, :])
    np.maximum(blk, np.float32(-_EXP_ARG_CAP), out=blk)
    np.exp(blk, out=blk)
    if amp is not None:
        np.multiply(blk, amp.astype(np.float32)[None, None, :], out=blk)
    return blk


def _repulsion_fix(grid: Grid, inp: _Inputs, ex: np.ndarray, ey: np.ndarray, n_m: int, weight: float,
                   out: np.ndarray, wide_t: np.ndarray | None = None, wide_c: np.ndarray | None = None) -> None:
    """Inside each agent's camera rectangle replace the exponential sum by the exact ``w min(10, 1/q)``.

    ``ex`` (nx, m p), ``ey`` (ny, m p): the sum's ``n_m`` terms in the columns of ``GX``, ``GY``,
    term-major (weights in ``ex``), read back so that the correction cancels exactly what the
    product added; ``wide_t``, ``wide_c``: the terms merged by :func:`_far_field` (not in the
    columns), evaluated on the rectangles by :func:`_exp_sum_at`, the same values the columns
    would hold, so the sum subtracted is that of every term as before the merge.
    """
    i0, i1, j0, j1 = _windows(grid, inp.peer_pos, inp.peer_hw * math.sqrt(_Q_NEAR))
    hb, wb = i1 - i0, j1 - j0
    if hb.max(initial=0) == 0 or wb.max(initial=0) == 0:
        return
    n_p = len(i0)
    ii = np.minimum(i0[:, None] + np.arange(hb.max()), grid.ny - 1)     # (p, H)
    jj = np.minimum(j0[:, None] + np.arange(wb.max()), grid.nx - 1)     # (p, W)
    ax = (((grid.x_centers_m[jj] - inp.peer_pos[:, :1]) / inp.peer_hw[:, :1]) ** 2).astype(np.float32)
    ay = (((grid.y_centers_m[ii] - inp.peer_pos[:, 1:]) / inp.peer_hw[:, 1:]) ** 2).astype(np.float32)
    # w min(10, 1/q), float32
    fix = np.add(ay[:, :, None], ax[:, None, :])
    np.maximum(fix, np.float32(1.0 / REPULSION_CAP), out=fix)
    np.divide(np.float32(weight), fix, out=fix)
    # minus the product's value there: sum_m ey[i, (m, p)] ex[j, (m, p)]
    cols = np.arange(n_m)[None, None, :] * n_p + np.arange(n_p)[:, None, None]   # (p, 1, m), term-major
    ey_b = ey[ii[:, :, None], cols]                                               # (p, H, m)
    ex_b = ex[jj[:, :, None], cols]                                               # (p, W, m)
    if wide_t is not None and len(wide_t):
        # the merged wide terms, not in the columns: evaluated here, after the others (term order)
        xs32, ys32 = _centres32(grid)
        ey_b = np.concatenate([ey_b, _exp_sum_at(ys32, ii, inp.peer_pos[:, 1], inp.peer_hw[:, 1], wide_t, None)],
                              axis=2)
        ex_b = np.concatenate([ex_b, _exp_sum_at(xs32, jj, inp.peer_pos[:, 0], inp.peer_hw[:, 0], wide_t, wide_c)],
                              axis=2)
    fix -= ey_b @ np.swapaxes(ex_b, 1, 2)
    if fix.size <= _SCATTER_MAX_CELLS:
        # one scatter-add for all rectangles (they may overlap: added in agent order)
        valid = (np.arange(ii.shape[1]) < hb[:, None])[:, :, None] & (np.arange(jj.shape[1]) < wb[:, None])[:, None, :]
        flat = ii[:, :, None] * grid.nx + jj[:, None, :]
        np.add.at(out.reshape(-1), flat[valid], fix[valid])
        return
    for p in range(n_p):
        if hb[p] and wb[p]:
            out[i0[p]:i1[p], j0[p]:j1[p]] += fix[p, :hb[p], :wb[p]]


def plan(own: Own, peers: Sequence[Peer], targets: Sequence[Target], maps: Maps, cfg: PlanConfig, *,
         want_cost_map: bool = False, workspace: Workspace | None = None) -> Plan:
    """Waypoint and input of one agent (thesis 4.1-4.3).

    The cost map by the fast path (module docstring): within :func:`fast_tolerance` of the
    float64 sum of :func:`cost_terms` weighted by :func:`local_cost`.

    Parameters
    ----------
    own : Own
        The agent's state, motion limits and last input.
    peers : sequence of Peer
        The other agents: last known state, waypoint and camera half widths.
    targets : sequence of Target
        Target estimates (predicted here ``gains.horizon_s`` ahead).
    maps : Maps
        The knowledge map, the region's base map and route map.
    cfg : PlanConfig
        Weights, gains, step and the targets' process noise (:func:`plan_config`).
    want_cost_map : bool
        Return ``C_local`` (float64 of the fast path's float32 map).
    workspace : Workspace, optional
        Scratch memory for this grid, reused between calls.
    """
    inp = _prepare(own, peers, targets, maps, cfg)
    grid, base = maps.grid, maps.base
    if workspace is None or workspace.grid != grid:
        workspace = Workspace(grid)
    _fast_cost(grid, base, cfg.weights, inp, own.limits.max_speed_mps, workspace)
    cost = workspace.cost
    wp, u, grad, v_wp, steer = _finish(grid, cost, base, inp, own.limits, cfg.gains, cfg.dt_s, maps.route)
    return Plan(waypoint_m=wp, u_mps2=u, cost_map=cost.astype(np.float64) if want_cost_map else None,
                gradient=grad, waypoint_velocity_mps=v_wp, targets_mean=_targets_mean(grid, inp.targets),
                steer_m=steer)
