"""Ground-truth dynamics of targets and agents (thesis 3.3, 3.4, 3.5).

Everything moves with the one point-mass model of :mod:`common.motion` (eq. 3.10):

- Random targets (thesis 3.4) start at a uniform position in the standard region (the
  scenario's first region, as the thesis's ``Environment.Region``) with a velocity uniform
  over the disc of radius ``targets.speed_of(i)``. Each step they get no input and a white
  acceleration ``a ~ N(0, accel_sigma^2 I2)`` applied as ``w = B a`` with the ``B`` of eq. 3.10,
  then the walls (default bounce) and the speed bound. A target whose speed bound is 0 is
  static: it starts at rest and stays put (it still draws its noise, so that the other
  targets' paths do not depend on it).
- Scripted targets follow ``routes[i]``: they start on its first waypoint and travel the
  polyline at ``speed_mps`` (the closing leg back to the first waypoint when ``loop``;
  otherwise they stop on the last one). They ignore walls and speed bounds. A route speed of
  0 keeps the target on its first waypoint.
- Scheduled targets (``[[targets.schedule]]``) move all the time like the others, but exist
  only from ``appear_step`` until before ``leave_step``: :func:`present_targets` is what the
  cameras see and the Truth reports.
- Agents (thesis 3.5) start at rest, at ``agents.start_positions_m`` or at uniform positions
  in the agents' region at least ``safety.separation_m`` from every no-fly zone and from each
  other (when uniform draws find no room, at random points of the scenario's start lattice).
  Each step they take their commanded acceleration (clamped to ``max_accel_mps2``), then the
  walls (default stop) and the speed bound ``agents.speed_of(i)``. Agents have no process
  noise (the thesis sets ``agent.Noise = 0``).

Randomness: targets and agents draw from separate Generators, e.g.
``common.rng.stream(seed, "world", "targets")`` (target init, then target noise each step)
and ``common.rng.stream(seed, "world", "agents")`` (agent init), so that changing the
number of agents never changes the targets' paths (:func:`init_truth` spawns the agents'
stream from the targets' one when it is given only one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping

import numpy as np

from common.config import RouteConfig, Scenario, ScenarioError, start_lattice_m, start_room_problem
from common.grid import zone_clearance_m
from common.motion import MotionLimits, WallMode, clamp_inputs, step_batch

_MAX_PLACEMENT_TRIES = 10_000


@dataclass(frozen=True, eq=False)
class TruthState:
    """The world's true state at one step. Treat as immutable (functions return new ones).

    Attributes
    ----------
    targets : dict target id -> ndarray, shape (4,)
        ``[x, y, vx, vy]`` of each target.
    route_progress_m : dict target id -> float
        Distance travelled along its route, for scripted targets only.
    agents : dict agent id -> ndarray, shape (4,)
        True state of each live agent.
    step : int
    """

    targets: dict[int, np.ndarray]
    route_progress_m: dict[int, float]
    agents: dict[str, np.ndarray]
    step: int = 0


# --------------------------------------------------------------------------- limits


def target_limits(scenario: Scenario, index: int) -> MotionLimits:
    """Motion limits of the ``index``-th target (no input; walls in the standard region)."""
    t = scenario.targets
    return MotionLimits(max_speed_mps=t.speed_of(index), max_accel_mps2=0.0, walls=WallMode(t.walls),
                        bounds_m=scenario.regions[0].to_grid().bounds_m)


def agent_limits(scenario: Scenario, agent_id: str) -> MotionLimits:
    """Motion limits of one agent (by id ``uav_<i>``), in the agents' region."""
    a = scenario.agents
    return MotionLimits(max_speed_mps=a.speed_of(_agent_index(scenario, agent_id)),
                        max_accel_mps2=a.max_accel_mps2, walls=WallMode(a.walls),
                        bounds_m=scenario.region(a.region).to_grid().bounds_m)


def _agent_index(scenario: Scenario, agent_id: str) -> int:
    ids = scenario.agent_ids()
    if agent_id not in ids:
        raise KeyError(f"unknown agent {agent_id!r} (scenario has {', '.join(ids)})")
    return ids.index(agent_id)


# --------------------------------------------------------------------------- routes


def _route_points(scenario: Scenario, index: int) -> tuple[np.ndarray, np.ndarray, bool, float]:
    """Route polyline vertices (closed when looping), cumulative lengths, loop flag, speed."""
    return _route_geometry(scenario.targets.routes[index])


@lru_cache(maxsize=1024)
def _route_geometry(route: RouteConfig) -> tuple[np.ndarray, np.ndarray, bool, float]:
    """:func:`_route_points` of one route, built once (every scripted target, every step);
    the arrays read-only."""
    pts = np.asarray(route.waypoints_m, dtype=float).reshape(-1, 2)
    if route.loop and len(pts) > 1:
        pts = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    pts.flags.writeable = cum.flags.writeable = False
    return pts, cum, route.loop, float(route.speed_mps)


def _route_state(scenario: Scenario, index: int, progress_m: float) -> tuple[np.ndarray, float]:
    """State on the route after travelling ``progress_m`` and the wrapped progress."""
    pts, cum, loop, speed = _route_points(scenario, index)
    total = float(cum[-1])
    if total == 0.0:
        return np.array([pts[0, 0], pts[0, 1], 0.0, 0.0]), 0.0
    if loop:
        progress_m = math.fmod(progress_m, total)
    elif progress_m >= total:
        return np.array([pts[-1, 0], pts[-1, 1], 0.0, 0.0]), total
    leg = int(np.searchsorted(cum, progress_m, side="right")) - 1
    # cum[leg] <= progress < cum[leg + 1], so the leg has positive length
    leg = min(max(leg, 0), len(pts) - 2)
    d = pts[leg + 1] - pts[leg]
    length = float(cum[leg + 1] - cum[leg])
    frac = (progress_m - cum[leg]) / length
    pos = pts[leg] + frac * d
    vel = d / length * speed
    return np.array([pos[0], pos[1], vel[0], vel[1]]), progress_m


# --------------------------------------------------------------------------- targets


def init_targets(scenario: Scenario, rng: np.random.Generator) -> tuple[dict[int, np.ndarray], dict[int, float]]:
    """Initial target states and route progress.

    Returns
    -------
    targets : dict target id -> ndarray, shape (4,)
    route_progress_m : dict target id -> float (scripted targets only)
    """
    t = scenario.targets
    targets: dict[int, np.ndarray] = {}
    progress: dict[int, float] = {}
    if t.mode == "scripted":
        if len(t.routes) < t.count:
            raise ValueError(f"targets: scripted mode needs one route per target ({t.count}), got {len(t.routes)}")
        for i, tid in enumerate(scenario.target_ids()):
            targets[tid], progress[tid] = _route_state(scenario, i, 0.0)
        return targets, progress
    x0, x1, y0, y1 = scenario.regions[0].to_grid().bounds_m
    for i, tid in enumerate(scenario.target_ids()):
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        # velocity uniform over the disc |v| <= v_max
        speed = t.speed_of(i) * math.sqrt(rng.uniform())
        heading = rng.uniform(0.0, 2.0 * math.pi)
        targets[tid] = np.array([x, y, speed * math.cos(heading), speed * math.sin(heading)])
    return targets, progress


def step_targets(targets: Mapping[int, np.ndarray], route_progress_m: Mapping[int, float],
                 scenario: Scenario, rng: np.random.Generator
                 ) -> tuple[dict[int, np.ndarray], dict[int, float]]:
    """Advance every target one step (``scenario.dt_s``); new dicts, inputs untouched.

    Random targets draw two standard normals each, in increasing id.
    """
    t = scenario.targets
    ids = scenario.target_ids()
    new_targets: dict[int, np.ndarray] = {}
    new_progress: dict[int, float] = {}
    if t.mode == "scripted":
        for i, tid in enumerate(ids):
            if tid not in route_progress_m:
                raise KeyError(f"scripted target {tid} has no route progress")
            dist = route_progress_m[tid] + t.routes[i].speed_mps * scenario.dt_s
            new_targets[tid], new_progress[tid] = _route_state(scenario, i, dist)
        return new_targets, new_progress
    for tid in ids:
        if tid not in targets:
            raise KeyError(f"target {tid} has no state")
    n = len(ids)
    if n == 0:
        return new_targets, new_progress
    x = np.array([targets[tid] for tid in ids], dtype=float)
    if x.shape != (n, 4):
        raise ValueError(f"target states: each must have shape (4,) [x, y, vx, vy], got {x.shape[1:]}")
    # a ~ N(0, sigma^2 I2) per target, drawn as n draws of two in increasing id
    a = rng.standard_normal((n, 2)) * t.accel_sigma_mps2
    # x_k = F x_{k-1} + B a (eq. 3.10; no input), then the walls and the speed bound
    max_speed_mps = _cycled(t.max_speed_mps, n)
    nxt = step_batch(x, a, scenario.dt_s, max_speed_mps, WallMode(t.walls), scenario.regions[0].to_grid().bounds_m)
    static = max_speed_mps == 0.0
    nxt[static] = x[static]  # static: its noise drawn, not applied
    return dict(zip(ids, nxt)), new_progress


def _cycled(values: tuple[float, ...], n: int) -> np.ndarray:
    """``values[i % len(values)]`` for ``i`` in ``0 .. n - 1`` (``speed_of``), shape (n,)."""
    return np.asarray(values, dtype=float)[np.arange(n) % len(values)]


def present_targets(targets: Mapping[int, np.ndarray], step: int, scenario: Scenario) -> dict[int, np.ndarray]:
    """The targets that exist at ``step`` (``targets.schedule``), in the order of ``targets``.

    Parameters
    ----------
    targets : dict target id -> ndarray, shape (4,)
        Every target's state (``TruthState.targets``).

    Returns
    -------
    dict target id -> ndarray, shape (4,) (the same arrays, not copies)
    """
    t = scenario.targets
    if not t.schedule:
        return dict(targets)
    # each target's first entry decides, the schedule read once
    window = {e.target: (e.appear_step, e.leave_step) for e in reversed(t.schedule)}
    out = {}
    for tid, x in targets.items():
        appear, leave = window.get(tid, (0, None))
        if appear <= step and (leave is None or step < leave):
            out[tid] = x
    return out


# --------------------------------------------------------------------------- agents


def init_agents(scenario: Scenario, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Initial agent states, at rest.

    ``agents.start == "list"``: the given positions (each must lie in the agents' region).
    ``"random"``: uniform in the agents' region, redrawn until at least ``safety.separation_m``
    from every no-fly zone and from the agents already placed. When an agent finds no room in
    ``_MAX_PLACEMENT_TRIES`` draws, the whole team is placed instead at distinct random points
    of :func:`common.config.start_lattice_m`, which the scenario check makes sure are enough
    (a :class:`~common.config.ScenarioError` on ``agents.count`` for a scenario that was never
    checked).

    Returns
    -------
    dict agent id -> ndarray, shape (4,)
    """
    a = scenario.agents
    x0, x1, y0, y1 = scenario.region(a.region).to_grid().bounds_m
    ids = scenario.agent_ids()
    out: dict[str, np.ndarray] = {}
    if a.start == "list":
        if len(a.start_positions_m) < len(ids):
            raise ValueError(f"agents.start_positions_m: needs one position per agent ({len(ids)})")
        for aid, (x, y) in zip(ids, a.start_positions_m):
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                raise ValueError(f"agents.start_positions_m: {aid} at ({x}, {y}) is outside region "
                                 f"{a.region!r} {(x0, x1, y0, y1)}")
            out[aid] = np.array([x, y, 0.0, 0.0])
        return out
    margin = scenario.safety.separation_m
    zones = [np.asarray(z.vertices_m, dtype=float) for z in scenario.no_fly_zones]
    for aid in ids:
        for _ in range(_MAX_PLACEMENT_TRIES):
            x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
            if all(float(zone_clearance_m(x, y, z)) >= margin for z in zones) and all(
                    math.hypot(x - s[0], y - s[1]) >= margin for s in out.values()):
                out[aid] = np.array([x, y, 0.0, 0.0])
                break
        else:
            return _lattice_starts(scenario, rng)
    return out


def _lattice_starts(scenario: Scenario, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The team at distinct random points of the start lattice (shape (N, 2)), at rest."""
    problem = start_room_problem(scenario)
    if problem:
        raise ScenarioError("scenario", "agents.count", problem, scenario.agents.count)
    points = start_lattice_m(scenario)
    picks = rng.permutation(len(points))[:scenario.agents.count]
    return {aid: np.array([points[p, 0], points[p, 1], 0.0, 0.0]) for aid, p in zip(scenario.agent_ids(), picks)}


def step_agents(agents: Mapping[str, np.ndarray], inputs: Mapping[str, np.ndarray],
                scenario: Scenario) -> dict[str, np.ndarray]:
    """Advance every agent one step with its commanded acceleration (zero when missing).

    Parameters
    ----------
    agents : dict agent id -> ndarray, shape (4,)
    inputs : dict agent id -> ndarray, shape (2,), m/s^2
        Every key must be a live agent.
    """
    unknown = sorted(set(inputs) - set(agents))
    if unknown:
        raise KeyError(f"inputs for agents that are not live: {', '.join(map(str, unknown))}")
    a = scenario.agents
    ids = list(agents)
    index = {aid: i for i, aid in enumerate(scenario.agent_ids())}
    for aid in ids:
        if aid not in index:
            _agent_index(scenario, aid)  # raises, naming the scenario's agents
    n = len(ids)
    if n == 0:
        return {}
    u = clamp_inputs(_inputs_of(ids, inputs), a.max_accel_mps2)
    x = np.array([agents[aid] for aid in ids], dtype=float)
    if x.shape != (n, 4):
        raise ValueError(f"agent states: each must have shape (4,) [x, y, vx, vy], got {x.shape[1:]}")
    # x_k = F x_{k-1} + B u_{k-1} (eq. 3.10), then the walls and the speed bound
    speeds = _cycled(a.max_speed_mps, len(index))[[index[aid] for aid in ids]]
    nxt = step_batch(x, u, scenario.dt_s, speeds, WallMode(a.walls), scenario.region(a.region).to_grid().bounds_m)
    return dict(zip(ids, nxt))


def _inputs_of(ids: list[str], inputs: Mapping[str, np.ndarray]) -> np.ndarray:
    """The agents' inputs as a new array, shape (n, 2) (zero when missing); a ValueError
    naming the agent whose input is not 2 finite numbers."""
    zero = np.zeros(2)
    if not ids:
        return np.zeros((0, 2))
    try:
        # stacking gives shape (n, 2) only when every input has shape (2,)
        u = np.array([inputs.get(aid, zero) for aid in ids], dtype=float)
        if u.shape == (len(ids), 2) and np.isfinite(u).all():
            return u
    except (TypeError, ValueError):
        pass
    for aid in ids:
        v = np.asarray(inputs.get(aid, zero), dtype=float)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise ValueError(f"input of {aid}: must be 2 finite numbers [ax, ay], got {v.tolist()}")
    raise AssertionError("unreachable: every input is valid")


# --------------------------------------------------------------------------- whole world


def init_truth(scenario: Scenario, rng: np.random.Generator,
               agent_rng: np.random.Generator | None = None) -> TruthState:
    """The world at step 0.

    ``rng`` places the targets and ``agent_rng`` the agents. Without ``agent_rng`` the agents
    draw from a child stream spawned from ``rng`` (``rng.spawn(1)``, which consumes none of
    ``rng``'s numbers), so either way the number of agents never shifts the targets.
    """
    if agent_rng is None:
        agent_rng = rng.spawn(1)[0]
    targets, progress = init_targets(scenario, rng)
    return TruthState(targets=targets, route_progress_m=progress, agents=init_agents(scenario, agent_rng), step=0)


def advance_truth(truth: TruthState, inputs: Mapping[str, np.ndarray], scenario: Scenario,
                  rng: np.random.Generator) -> TruthState:
    """The world one step later. ``rng`` drives the target noise (the targets' stream)."""
    targets, progress = step_targets(truth.targets, truth.route_progress_m, scenario, rng)
    return TruthState(targets=targets, route_progress_m=progress,
                      agents=step_agents(truth.agents, inputs, scenario), step=truth.step + 1)
