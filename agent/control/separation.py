"""Separation that rests only on what an agent knows, with its age (``safety.lost_link``).

``agent.control.safety`` keeps a pair apart by a separating line that both agents compute
from the same two exact states: that needs each agent's share of the step before. This
module supplies what the layer uses for a peer whose newest share is older (lost, delayed,
partitioned): the disc that holds every place the peer can be during this step and its
braking segment at the end of it, given only its last exact state and its bounds, and the
half-plane that keeps this agent's polyline ``d`` clear of that disc. A peer whose disc the
vehicle cannot keep clear of makes it brake (``SafetyFlags.LOST_LINK``). docs/safety.md
proves that, with every agent following the rule, no two come closer than ``d``, whatever
the links lose. With ``[agents.proximity]`` a peer's disc may come from the proximity sense
instead (:func:`proximity_reach`: its report's position and velocity within their stated
noise bounds), whichever disc is smaller; separation then holds whatever the mesh does,
within the noise bound (docs/safety.md).

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from agent.control import safety
from common.motion import MotionLimits

LOST_LINK_HOLD = "hold"   # the sound rule (docs/safety.md)
LOST_LINK_NONE = "none"   # the grown bisector and a memory of PEER_MEMORY_STEPS (no guarantee)


@dataclass(frozen=True, eq=False)
class ReachSet:
    """Where silent peers can be during step ``k`` (positions, then their braking segments).

    Attributes
    ----------
    agent_ids : tuple of str, Q of them
    centers_m : ndarray, shape (Q, 2)
        Each peer's exactly known position (its state of ``s + 1`` from its share of ``s``).
    radii_m : ndarray, shape (Q,)
        :func:`reach_radius_m` of the steps since.
    """

    agent_ids: tuple
    centers_m: np.ndarray
    radii_m: np.ndarray

    def __len__(self) -> int:
        return len(self.agent_ids)


EMPTY = ReachSet((), np.zeros((0, 2)), np.zeros(0))


def braking_length_m(speed_mps: float, max_accel_mps2: float, dt_s: float) -> float:
    """``L(s) = s^2 / 2a + a dt^2 / 8``: how far full braking goes (``agent.control.safety``)."""
    return speed_mps ** 2 / (2.0 * max_accel_mps2) + max_accel_mps2 * dt_s ** 2 / 8.0


def reach_radius_m(speed_mps: float, steps: int, max_speed_mps: float, max_accel_mps2: float,
                   dt_s: float) -> float:
    """The farthest a vehicle whose state is known exactly can be, ``steps`` unknown inputs on,
    or its braking segment then reach.

    Step ``j`` moves it ``v_j dt + u_j dt^2 / 2`` (eq. 3.10) with
    ``|v_j| <= min(v_max, |v_0| + j a dt)`` (the speed bound is applied after each step), so at
    most ``(min(v_max, |v_0| + j a dt) + a dt / 2) dt``; the braking segment after the last
    step adds at most ``L(min(v_max, |v_0| + steps a dt))``.
    """
    a = max_accel_mps2
    far = 0.0
    for j in range(steps):
        far += (min(max_speed_mps, speed_mps + j * a * dt_s) + a * dt_s / 2.0) * dt_s
    return far + braking_length_m(min(max_speed_mps, speed_mps + steps * a * dt_s), a, dt_s)


def split_peers(peers: safety.PeerSet, record_steps: Mapping[str, int], k: int, after_steps: int,
                peer_max_speed_mps: Mapping[str, float], limits: MotionLimits, dt_s: float
                ) -> tuple[safety.PeerSet, ReachSet]:
    """The peers the separating lines take (heard from less than ``after_steps`` steps ago),
    and the reach of the others.

    Parameters
    ----------
    peers : PeerSet
        ``agent.core.peer_contingencies`` at step ``k``: each peer's state of ``s + 1``.
    record_steps : mapping id -> s
        The step of each peer's newest share.
    k, after_steps : int
        A peer is silent for ``k - 1 - s`` steps; ``after_steps`` or more: its reach.
    peer_max_speed_mps : mapping id -> float
        The peers' speed bounds (missing: our own).
    """
    silent = np.array([k - 1 - record_steps[i] >= after_steps for i in peers.agent_ids], dtype=bool)
    if not silent.any():
        return peers, EMPTY
    keep = np.flatnonzero(~silent)
    lines = safety.PeerSet(tuple(peers.agent_ids[i] for i in keep), peers.states[keep], peers.grown_m[keep])
    ids, centers, radii = [], [], []
    for i in np.flatnonzero(silent):
        pid = peers.agent_ids[i]
        st = peers.states[i]
        ids.append(pid)
        centers.append(st[:2])
        radii.append(reach_radius_m(float(np.hypot(st[2], st[3])), k - record_steps[pid],
                                    peer_max_speed_mps.get(pid, limits.max_speed_mps), limits.max_accel_mps2, dt_s))
    return lines, ReachSet(tuple(ids), np.array(centers, dtype=float), np.array(radii, dtype=float))


def proximity_reach(reports: Mapping, k: int, position_bound_m: float, velocity_bound_mps: float,
                    peer_max_speed_mps: Mapping[str, float], limits: MotionLimits, dt_s: float) -> ReachSet:
    """The reach at step ``k`` of the vehicles the proximity sense reported (``[agents.proximity]``).

    A report of step ``s`` gives the position ``p_r`` within ``b = position_bound_m`` and the
    velocity ``v_r`` within ``b_v = velocity_bound_mps`` (the stated noise bounds), nothing of
    the inputs. After the (unknown) input of step ``s`` the vehicle is within
    ``e = b + b_v dt + a dt^2 / 2`` of ``c = p_r + v_r dt`` (eq. 3.10) at a speed of at most
    ``s_1 = min(v_max, |v_r| + b_v + a dt)``. The disc is centred at ``c`` (inside the region:
    the truth's walls only project a position onto it) with radius

    - ``e + max(|v_r| dt, L(s_1))`` for a report of this step (``s = k``: the arc of step ``k``
      runs from ``p`` to about ``c``, then its braking segment from there), else
    - ``e + reach_radius_m(s_1, k - s)`` (the ``k - s`` steps since, then the braking),

    which holds every place the vehicle can be during step ``k`` and its braking segment after
    it whenever both errors are within their bounds.

    Parameters
    ----------
    reports : mapping id -> ProximityReport
        The newest report of each vehicle (steps ``<= k``).
    peer_max_speed_mps : mapping id -> float
        The vehicles' speed bounds (missing: our own).
    """
    if not reports:
        return EMPTY
    a = limits.max_accel_mps2
    x0, x1, y0, y1 = limits.bounds_m
    spread = position_bound_m + velocity_bound_mps * dt_s + a * dt_s ** 2 / 2.0
    ids = tuple(sorted(reports))
    centers, radii = [], []
    for pid in ids:
        rep = reports[pid]
        vmax = peer_max_speed_mps.get(pid, limits.max_speed_mps)
        (px, py), (vx, vy) = rep.position_m, rep.velocity_mps
        speed = math.hypot(vx, vy)
        s1 = min(vmax, speed + velocity_bound_mps + a * dt_s)
        centers.append((min(max(px + vx * dt_s, x0), x1), min(max(py + vy * dt_s, y0), y1)))
        steps = k - rep.step
        far = max(speed * dt_s, braking_length_m(s1, a, dt_s)) if steps == 0 else \
            reach_radius_m(s1, steps, vmax, a, dt_s)
        radii.append(spread + far)
    return ReachSet(ids, np.array(centers, dtype=float).reshape(-1, 2), np.array(radii, dtype=float))


def tightest(reach: ReachSet, other: ReachSet, skip=frozenset()) -> ReachSet:
    """Per vehicle the smaller of its discs in ``reach`` and ``other`` (each holds it, so keeping
    clear of either one keeps clear of it), leaving out the ids in ``skip`` (peers the
    separating lines take), sorted by id."""
    best: dict = {}
    for rs in (reach, other):
        for i, pid in enumerate(rs.agent_ids):
            if pid not in skip and (pid not in best or rs.radii_m[i] < best[pid][1]):
                best[pid] = (rs.centers_m[i], float(rs.radii_m[i]))
    if not best:
        return EMPTY
    ids = tuple(sorted(best))
    return ReachSet(ids, np.array([best[i][0] for i in ids], dtype=float).reshape(-1, 2),
                    np.array([best[i][1] for i in ids], dtype=float))


def reach_lines(state: np.ndarray, reach: ReachSet, limits: MotionLimits, dt_s: float, separation_m: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes ``n . x <= need`` that keep a polyline ``separation_m`` clear of each disc
    that this step's polylines can come near, shape (Q', 2) and (Q',).

    ``n`` points from the closest point ``q`` of our braking segment to the disc's centre
    ``c``, and ``need = n . c - r - d``: the line is ``d`` from the disc, and our braking
    segment lies on our side of it exactly when it is ``r + d`` from ``c`` (``q`` is its
    closest point to ``c``).
    """
    if not len(reach):
        return np.zeros((0, 2)), np.zeros(0)
    state = np.asarray(state, dtype=float)
    a = limits.max_accel_mps2
    # the farthest a polyline of this step gets from p (as in filter_input)
    far = (float(np.hypot(state[2], state[3])) * dt_s + a * dt_s ** 2
           + limits.max_speed_mps ** 2 / (2.0 * a) + a * dt_s ** 2 / 8.0 + safety.margin_m(limits, dt_s))
    gap = np.hypot(*(reach.centers_m - state[:2]).T) - reach.radii_m - separation_m
    near = np.flatnonzero(gap <= far)
    if not len(near):
        return np.zeros((0, 2)), np.zeros(0)
    start, end = safety.braking_segment(state, a, dt_s)
    c = reach.centers_m[near]
    q, _ = safety.closest_points(np.broadcast_to(start, c.shape), np.broadcast_to(end, c.shape), c, c)
    off = c - q
    dist = np.hypot(*off.T)
    fallback = c - state[:2]
    off = np.where((dist > 1e-9)[:, None], off, fallback)
    norm = np.hypot(*off.T)
    n = np.where((norm > 1e-9)[:, None], off / np.maximum(norm, 1e-300)[:, None], np.array([1.0, 0.0]))
    need = (n * c).sum(1) - reach.radii_m[near] - separation_m
    return n, need
