"""Safety layer: between the cost-map controller's input and what the agent commands.

It guarantees, within the motion model of thesis 3.3 (``common.motion``: exact double
integrator per step, input bound ``a``, speed bound, step ``dt``), that the vehicle

- never enters a no-fly zone nor leaves the region, and
- never comes closer than ``safety.separation_m`` (``d``) to a peer,

whatever the controller asks for. Where no constraint binds, the controller's input passes
unchanged (bit for bit), so the thesis's controller is what flies in open space.

Method: braking-distance admissibility (the *dynamic window* of Fox, Burgard & Thrun, IEEE
RAM 4(1), 1997) with pairwise separating lines (the idea of buffered Voronoi cells, Zhou et
al., IEEE RA-L 2(2), 2017, applied to braking trajectories instead of positions). Chosen over
a CBF-QP because zones are arbitrary (concave) polygons, for which the admissible inputs are
not convex: a barrier QP would need a convex inner approximation per step, while admissibility
is an exact test of a few segments; chosen over ORCA because ORCA's guarantee is for velocity-
controlled (single-integrator) agents, ours are acceleration-controlled.

The contingency
---------------
From a state ``(p, v)``, full braking ``u_b = -v/|v| min(a, |v|/dt)`` moves the vehicle along
the straight *braking segment* ``[p, p + v/|v| L(|v|)]`` with
``L(s) = s^2 / (2 a) + a dt^2 / 8`` (the continuous braking distance plus the most the last,
partial, step can add), and after one braking step the new braking segment is a part of the
old one. So a state whose braking segment is clear stays clear under braking: the set of
such states is invariant, and full braking is always an admissible input.

Each step the layer forms the *polyline* of a candidate input ``u``: the arc of this step to
``p' = p + v dt + u dt^2/2`` (exact), then the braking segment from ``(p', v')``. A candidate is
admissible when its polyline

1. keeps ``margin_m = a dt^2 / 8 + ZONE_MARGIN_M`` from every zone edge (the arc bulges at
   most ``|u| dt^2 / 8`` from its chord) and stays that far inside the region, and
2. stays on this agent's side of every peer's separating line, ``d / 2`` from it.

The input is the admissible candidate nearest to the controller's (the controller's own when
admissible; else the nearest of a polar set of inputs, refined once around the best), so
full braking is the fallback the search always has.

Separating lines (the guarantee between peers)
----------------------------------------------
A peer's share of step ``k - 1`` carries its state and its commanded input, so at step ``k``
both agents know both states of step ``k`` exactly, and both compute the same line: the
perpendicular bisector of the closest points of the two braking segments (computed in the
order of the two ids, so that both get the same numbers). Each keeps its polyline ``d / 2``
on its side. Induction: if both braking segments of step ``k`` are ``d`` apart (true at rest
at starts ``d`` apart), the bisector is ``d / 2`` from each (closest-point property of convex
sets), braking is admissible for both, and the polylines each chooses keep the two vehicles
``>= d`` apart over the whole step and make the next braking segments ``d`` apart again. So
with every share delivered (lockstep), separation holds at all times, not only at samples.

Peers heard from late (loss, realtime): the newest share of step ``s < k - 1`` gives the
peer's state at ``s + 1`` exactly and nothing after; it is treated as that braking segment
grown by ``v_max (k - s - 1) dt`` (the farthest it can have gone since), and the bisector is
taken to that grown set. That keeps the agent clear of where the peer can be, but the peer,
not knowing which line we use, no longer mirrors it: with loss the guarantee is the one the
tests state, not the lockstep one. A peer of the roster never heard from makes the agent
hold (brake) for its first ``UNHEARD_HOLD_STEPS`` steps. That is ``safety.lost_link = "none"``;
the default, ``"hold"``, gives a silent peer's reach to ``reach_lines`` instead (half-planes
never relaxed: full braking, ``LOST_LINK``, where braking breaks one; the unheard hold lasts
while the peer is unheard), and with it separation holds whatever the links do
(``agent.control.separation``, docs/safety.md).

When no candidate meets every requirement (the invariant was broken: a start inside a zone,
starts closer than ``d``, a grown peer set over us) the layer relaxes, never fails:

- inside a zone (``ESCAPE``): the shortest way out that stays in the region and out of the
  other zones (``agent.control.escape``), full acceleration unless it could then not stop
  before the next obstacle, keeping the peer lines; once out, the invariant holds and the
  vehicle does not re-enter; no way out: full braking (``TRAPPED``);
- beyond the border (``ESCAPE``): full acceleration towards the nearest point inside;
- a peer line that braking itself cannot meet is moved to where braking gets (``RELAXED``):
  the agent comes no closer to that line than braking would;
- zones that braking cannot clear: the candidate with most clearance (``RELAXED``).

Everything here is pure: arrays in, a :class:`SafeInput` out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent.control import escape as zone_escape
from common.grid import points_in_polygon
from common.messages import SafetyFlags
from common.motion import MotionLimits, step_batch

ZONE_MARGIN_M = 1.0         # clearance kept from zone edges and the border, beyond the arc's bulge
UNHEARD_HOLD_STEPS = 10     # brake while a roster peer was never heard from, for at most this many steps
_ANGLES = 24                # directions of the polar candidate set
_FRACTIONS = (1.0, 0.6, 0.3)   # input magnitudes of the polar set, of max_accel_mps2
_TOL_M = 1e-6               # rounding slack of the geometric tests


# --------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class SafetyGeometry:
    """The static part: zone edges and the region, built once per agent.

    Attributes
    ----------
    zones : tuple of ndarray, each shape (k, 2)
        Zone corners in order.
    edge_a, edge_b : ndarray, shape (E, 2)
        Every zone edge ``[a, b]``.
    bounds_m : tuple
        ``(x_min, x_max, y_min, y_max)`` of the region.
    boxes : tuple of (x_min, x_max, y_min, y_max)
        Each zone's bounding box (Python floats: the usual step meets no zone, and a box test
        on floats says so without numpy calls).
    """

    zones: tuple
    edge_a: np.ndarray
    edge_b: np.ndarray
    bounds_m: tuple
    boxes: tuple = ()


@dataclass(frozen=True, eq=False)
class PeerContingency:
    """What the layer uses of one peer at step ``k``.

    Attributes
    ----------
    agent_id : str
    state : ndarray, shape (4,)
        The peer's state at step ``s + 1`` (from its share of step ``s``: state and input).
    grown_m : float
        ``v_max (k - s - 1) dt``: how far it can have gone since (0 for a share of ``k - 1``).
    """

    agent_id: str
    state: np.ndarray
    grown_m: float = 0.0


@dataclass(frozen=True, eq=False)
class PeerSet:
    """Every remembered peer at once, as arrays (what :func:`filter_input` works on).

    Attributes
    ----------
    agent_ids : tuple of str, P of them
    states : ndarray, shape (P, 4)
    grown_m : ndarray, shape (P,)
    """

    agent_ids: tuple
    states: np.ndarray
    grown_m: np.ndarray

    def __len__(self) -> int:
        return len(self.agent_ids)

    def __iter__(self):
        for i, pid in enumerate(self.agent_ids):
            yield PeerContingency(pid, self.states[i], float(self.grown_m[i]))


def peer_set(peers: Sequence[PeerContingency]) -> PeerSet:
    """The peers as one :class:`PeerSet`."""
    if isinstance(peers, PeerSet):
        return peers
    return PeerSet(tuple(pc.agent_id for pc in peers), np.array([pc.state for pc in peers], dtype=float).reshape(-1, 4),
                   np.array([pc.grown_m for pc in peers], dtype=float))


@dataclass(frozen=True, eq=False)
class SafeInput:
    """The layer's result.

    Attributes
    ----------
    u_mps2 : ndarray, shape (2,)
        The input to command (the controller's own, the same object, when no constraint bound).
    flags : int
        :class:`~common.messages.SafetyFlags`.
    """

    u_mps2: np.ndarray
    flags: int = 0

    @property
    def changed(self) -> bool:
        return self.flags != 0


def geometry(zones_vertices_m: Sequence, bounds_m) -> SafetyGeometry:
    """:class:`SafetyGeometry` of a region's zones (each ``(k, 2)`` corners, any orientation)."""
    zones = tuple(np.asarray(z, dtype=float).reshape(-1, 2) for z in zones_vertices_m)
    if zones:
        a = np.concatenate(zones)
        b = np.concatenate([np.roll(z, -1, axis=0) for z in zones])
    else:
        a = b = np.zeros((0, 2))
    boxes = tuple((float(z[:, 0].min()), float(z[:, 0].max()), float(z[:, 1].min()), float(z[:, 1].max()))
                  for z in zones)
    return SafetyGeometry(zones=zones, edge_a=a, edge_b=b, bounds_m=tuple(map(float, bounds_m)), boxes=boxes)


def _box_hits(geom: SafetyGeometry, x_lo: float, x_hi: float, y_lo: float, y_hi: float) -> list[int]:
    """Zones whose bounding box meets the box ``[x_lo, x_hi] x [y_lo, y_hi]``."""
    return [i for i, (a, b, c, d) in enumerate(geom.boxes) if a <= x_hi and x_lo <= b and c <= y_hi and y_lo <= d]


def margin_m(limits: MotionLimits, dt_s: float) -> float:
    """Clearance kept from zones and the border: the arc's largest bulge plus ``ZONE_MARGIN_M``."""
    return limits.max_accel_mps2 * dt_s ** 2 / 8.0 + ZONE_MARGIN_M


# --------------------------------------------------------------------------- kinematics


def braking_input(state, limits: MotionLimits, dt_s: float) -> np.ndarray:
    """``u_b = -v/|v| min(a, |v|/dt)``, shape (2,)."""
    v = np.asarray(state, dtype=float)[2:4]
    s = math.hypot(v[0], v[1])
    if s == 0.0:
        return np.zeros(2)
    return -v * (min(limits.max_accel_mps2, s / dt_s) / s)


# below this speed L(|v|) / |v| could overflow (L is at most ~1e4 m)
_TINY_SPEED_MPS = 1e-290


def braking_segment(states: np.ndarray, max_accel_mps2: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Start and end of the braking segments of states ``(..., 4)``: two arrays ``(..., 2)``.

    End ``p + v/|v| (|v|^2 / 2a + a dt^2 / 8)``; the start itself at rest.
    """
    s = np.asarray(states, dtype=float)
    p, v = s[..., :2], s[..., 2:4]
    speed = np.hypot(v[..., 0], v[..., 1])
    # L(|v|) = |v|^2 / 2a + a dt^2 / 8, along v
    length = speed ** 2 / (2.0 * max_accel_mps2) + max_accel_mps2 * dt_s ** 2 / 8.0
    scale = np.divide(length, speed, out=np.zeros_like(speed), where=speed > _TINY_SPEED_MPS)
    end = p + v * scale[..., None]
    tiny = (speed > 0.0) & (speed <= _TINY_SPEED_MPS)
    if tiny.any():
        # L / |v| overflows for a subnormal |v|: its direction first, from v scaled up exactly
        w = v[tiny] * 2.0 ** 600
        end[tiny] = p[tiny] + (w / np.hypot(w[..., 0], w[..., 1])[..., None]) * length[tiny][..., None]
    return p, end


def _next_states(state: np.ndarray, u: np.ndarray, limits: MotionLimits, dt_s: float) -> np.ndarray:
    """States one step after ``state`` (4,) under inputs ``u`` (m, 2), ``common.motion.step_batch``
    inside the region (eq. 3.10, then the speed bound; the layer keeps the vehicle off the walls);
    shape (m, 4)."""
    return step_batch(state, u, dt_s, limits.max_speed_mps)


# --------------------------------------------------------------------------- geometry


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` to segments ``[a, b]``, broadcast over leading axes (..., 2)."""
    return np.sqrt(_point_segment_d2(p[..., 0], p[..., 1], a[..., 0], a[..., 1], b[..., 0] - a[..., 0],
                                     b[..., 1] - a[..., 1]))


def _point_segment_d2(px, py, ax, ay, dx, dy) -> np.ndarray:
    """Squared distance from points ``(px, py)`` to segments ``a + t d``, ``t`` in [0, 1] (broadcast)."""
    len2 = dx * dx + dy * dy
    t = np.minimum(np.maximum(((px - ax) * dx + (py - ay) * dy) / np.maximum(len2, 1e-300), 0.0), 1.0)
    ex, ey = ax + t * dx - px, ay + t * dy - py
    return ex * ex + ey * ey


def segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Distance between segments ``[p0, p1]`` and ``[q0, q1]``, broadcast (..., 2); 0 where they meet.

    The least of the four end-to-segment distances, or 0 for a proper crossing (each
    segment's ends strictly on both sides of the other's line); on x and y arrays apart
    (several times faster than reducing over a last axis of 2).
    """
    ax, ay, bx, by = p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1]
    cx, cy, ex, ey = q0[..., 0], q0[..., 1], q1[..., 0], q1[..., 1]
    ux, uy, vx, vy = bx - ax, by - ay, ex - cx, ey - cy
    d2 = np.minimum(np.minimum(_point_segment_d2(ax, ay, cx, cy, vx, vy), _point_segment_d2(bx, by, cx, cy, vx, vy)),
                    np.minimum(_point_segment_d2(cx, cy, ax, ay, ux, uy), _point_segment_d2(ex, ey, ax, ay, ux, uy)))
    # the sides of q's ends relative to p's line, and of p's ends relative to q's line
    s1 = ux * (cy - ay) - uy * (cx - ax)
    s2 = ux * (ey - ay) - uy * (ex - ax)
    s3 = vx * (ay - cy) - vy * (ax - cx)
    s4 = vx * (by - cy) - vy * (bx - cx)
    crossing = (s1 * s2 < 0.0) & (s3 * s4 < 0.0)
    return np.where(crossing, 0.0, np.sqrt(d2))


def _closest_pair(ax: float, ay: float, ax1: float, ay1: float, bx: float, by: float, bx1: float, by1: float
                  ) -> tuple[float, float, float, float]:
    """Closest points of two segments on Python floats (Ericson, *Real-Time Collision
    Detection*, 2005, 5.1.9, both parameters clamped; either segment may be a point)."""
    d1x, d1y, d2x, d2y, rx, ry = ax1 - ax, ay1 - ay, bx1 - bx, by1 - by, ax - bx, ay - by
    aa, ee, f = d1x * d1x + d1y * d1y, d2x * d2x + d2y * d2y, d2x * rx + d2y * ry
    tiny = 1e-18
    if aa <= tiny and ee <= tiny:
        s = t = 0.0
    elif aa <= tiny:
        s, t = 0.0, min(max(f / ee, 0.0), 1.0)
    else:
        c = d1x * rx + d1y * ry
        if ee <= tiny:
            s, t = min(max(-c / aa, 0.0), 1.0), 0.0
        else:
            b = d1x * d2x + d1y * d2y
            den = aa * ee - b * b
            s = min(max((b * f - c * ee) / den, 0.0), 1.0) if den > tiny * aa * ee else 0.0
            t = (b * s + f) / ee
            if t < 0.0:
                s, t = min(max(-c / aa, 0.0), 1.0), 0.0
            elif t > 1.0:
                s, t = min(max((b - c) / aa, 0.0), 1.0), 1.0
    return ax + s * d1x, ay + s * d1y, bx + t * d2x, by + t * d2y


def closest_points(a0, a1, b0, b1) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of segments ``[a0, a1]`` and ``[b0, b1]``, batched over leading axes (..., 2).

    Ericson, *Real-Time Collision Detection* (2005), 5.1.9, with both parameters clamped;
    either segment may be a point. One pair at a time on floats: a team has a few dozen
    pairs, for which numpy's per-call cost exceeds the arithmetic tenfold.
    """
    arrays = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (a0, a1, b0, b1)))
    shape = arrays[0].shape
    flat = [x.reshape(-1, 2).tolist() for x in arrays]
    pts = np.array([_closest_pair(*p, *q, *r, *w) for p, q, r, w in zip(*flat)], dtype=float).reshape(-1, 4)
    return pts[:, :2].reshape(shape), pts[:, 2:].reshape(shape)


def separating_lines(own_segment, peer_starts: np.ndarray, peer_ends: np.ndarray, own_id: str,
                     peer_ids: Sequence[str], grown_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lines between our braking segment and each peer's (grown by ``grown_m``).

    Each pair is computed in the order of the two ids (so both agents of a pair get the same
    numbers), then oriented for us.

    Parameters
    ----------
    own_segment : (start (2,), end (2,))
    peer_starts, peer_ends : ndarray, shape (P, 2)
    grown_m : ndarray, shape (P,)

    Returns
    -------
    normals : ndarray, shape (P, 2)
        Unit normals pointing from us to each peer.
    offsets : ndarray, shape (P,)
        Line ``P``: ``normals[P] . x = offsets[P]``, halfway across the gap.
    gaps_m : ndarray, shape (P,)
        Distance between our segment and each peer's grown set (negative when they overlap).
    """
    o0x, o0y = float(own_segment[0][0]), float(own_segment[0][1])
    o1x, o1y = float(own_segment[1][0]), float(own_segment[1][1])
    out = []
    for (s0x, s0y), (s1x, s1y), pid, grown in zip(np.asarray(peer_starts).tolist(), np.asarray(peer_ends).tolist(),
                                                 peer_ids, np.asarray(grown_m, dtype=float).tolist()):
        first = own_id < pid
        if first:
            ax, ay, bx, by = _closest_pair(o0x, o0y, o1x, o1y, s0x, s0y, s1x, s1y)
            dpx, dpy = s0x - o0x, s0y - o0y
        else:
            ax, ay, bx, by = _closest_pair(s0x, s0y, s1x, s1y, o0x, o0y, o1x, o1y)
            dpx, dpy = o0x - s0x, o0y - s0y
        dx, dy = bx - ax, by - ay
        dist = math.hypot(dx, dy)
        if dist > 1e-9:
            nx, ny = dx / dist, dy / dist
        else:
            # touching segments: the line of the starts, else a fixed direction
            norm = math.hypot(dpx, dpy)
            nx, ny = (dpx / norm, dpy / norm) if norm > 1e-9 else (1.0, 0.0)
        if first:
            own_x, own_y, peer_x, peer_y = ax, ay, bx, by
        else:
            nx, ny, own_x, own_y, peer_x, peer_y = -nx, -ny, bx, by, ax, ay
        # the grown set's nearest point moves towards us by grown; bisect the gap that is left
        mx, my = 0.5 * (own_x + peer_x - nx * grown), 0.5 * (own_y + peer_y - ny * grown)
        out.append((nx, ny, nx * mx + ny * my, dist - grown))
    res = np.array(out, dtype=float).reshape(-1, 4)
    return res[:, :2], res[:, 2], res[:, 3]


# --------------------------------------------------------------------------- the layer


def _polar_candidates(a: float) -> np.ndarray:
    ang = np.arange(_ANGLES) * (2.0 * math.pi / _ANGLES)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return np.concatenate([ring * (f * a) for f in _FRACTIONS])


def _polylines(state: np.ndarray, u: np.ndarray, limits: MotionLimits, dt_s: float):
    """``p'`` (m, 2) and the braking-segment end ``stop'`` (m, 2) of each candidate input."""
    nxt = _next_states(state, u, limits, dt_s)
    _, stop = braking_segment(nxt, limits.max_accel_mps2, dt_s)
    return nxt[:, :2], stop


def _line_excess(state: np.ndarray, u: np.ndarray, p1: np.ndarray, stop: np.ndarray, normals: np.ndarray,
                 dt_s: float) -> np.ndarray:
    """``max over the polyline of n . x`` per line and candidate, shape (P, m), the arc's exact.

    ``n . p(t) = n.p + (n.v) t + (n.u) t^2 / 2`` on the arc (concave when ``n.u < 0``, with
    its vertex maybe inside the step); the braking segment is straight.
    """
    p, v = state[:2], state[2:4]
    np_, nv = normals @ p, normals @ v              # (P,)
    nu = normals @ u.T                              # (P, m)
    ends = np.maximum(np.maximum(np_[:, None], normals @ p1.T), normals @ stop.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(nu < 0.0, -nv[:, None] / nu, -1.0)
    inside = (t > 0.0) & (t < dt_s)
    vertex = np_[:, None] + nv[:, None] * t + 0.5 * nu * t * t
    return np.where(inside, np.maximum(ends, vertex), ends)


def _zone_clearance(geom: SafetyGeometry, p: np.ndarray, p1: np.ndarray, stop: np.ndarray, reach_m: float,
                    margin: float) -> np.ndarray:
    """Least distance from each candidate's polyline ``[p, p1, stop]`` to any zone edge, (m,).

    Only edges within ``reach_m`` of ``p`` can be met; inf when none is, or when no zone's
    box comes within ``margin`` of the polylines' box (clearance beyond the margin never counts).
    """
    m = len(p1)
    lo = np.minimum(np.minimum(p1.min(0), stop.min(0)), p) - margin
    hi = np.maximum(np.maximum(p1.max(0), stop.max(0)), p) + margin
    if not _box_hits(geom, lo[0], hi[0], lo[1], hi[1]):
        return np.full(m, np.inf)
    near = _point_segment_distance(p[None, :], geom.edge_a, geom.edge_b) <= reach_m
    if not near.any():
        return np.full(m, np.inf)
    ea, eb = geom.edge_a[near][None, :, :], geom.edge_b[near][None, :, :]
    # the arc's chord and the braking segment of every candidate, stacked: (2m, 1, 2)
    starts = np.concatenate([np.broadcast_to(p, p1.shape), p1])[:, None, :]
    ends = np.concatenate([p1, stop])[:, None, :]
    d = segment_distance(starts, ends, ea, eb).min(axis=1)
    return np.minimum(d[:m], d[m:])


def _border_clearance(geom: SafetyGeometry, p1: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """Least distance of ``p1`` and ``stop`` (m, 2) inside the border, negative outside (m,).

    The region is convex: a polyline whose corners are inside stays inside.
    """
    x0, x1, y0, y1 = geom.bounds_m
    pts = np.stack([p1, stop], axis=1)
    d = np.minimum(np.minimum(pts[..., 0] - x0, x1 - pts[..., 0]), np.minimum(pts[..., 1] - y0, y1 - pts[..., 1]))
    return d.min(axis=1)


def _inside_zone(geom: SafetyGeometry, p: np.ndarray) -> int | None:
    """Index of the first zone that ``p`` is inside of, else None."""
    x, y = float(p[0]), float(p[1])
    for i in _box_hits(geom, x, x, y, y):
        z = geom.zones[i]
        if points_in_polygon(np.array([p[0]]), np.array([p[1]]), z)[0]:
            return i
    return None


def _escape_input(geom: SafetyGeometry, zone: int | None, state: np.ndarray, limits: MotionLimits,
                  margin: float, dt_s: float) -> np.ndarray | None:
    """Out of the zone the shortest way that stays in the region (``agent.control.escape``;
    None: there is none), or from beyond the border fully towards the nearest point inside."""
    p = state[:2]
    if zone is not None:
        way = zone_escape.exit_way(geom.zones, geom.edge_a, geom.edge_b, geom.bounds_m, zone, p,
                                   margin + ZONE_MARGIN_M)
        if way is None:
            return None
        direction, _, room = way
        return zone_escape.escape_push(state, direction, room, limits.max_accel_mps2, limits.max_speed_mps, dt_s)
    x0, x1, y0, y1 = geom.bounds_m
    inner = margin + ZONE_MARGIN_M
    goal = np.array([min(max(p[0], x0 + inner), x1 - inner), min(max(p[1], y0 + inner), y1 - inner)])
    direction = goal - p
    norm = math.hypot(direction[0], direction[1])
    return direction * (limits.max_accel_mps2 / norm) if norm > 0.0 else np.zeros(2)


def _clear_of_zones_fast(geom: SafetyGeometry, state: np.ndarray, u: np.ndarray, limits: MotionLimits,
                        dt_s: float, margin: float) -> tuple[bool, tuple]:
    """Whether the polyline of ``u`` is clear of the border and of every zone's box, on Python
    floats (the usual step, far cheaper than the array path); and that polyline
    ``(p1, stop)``. False only means the array path must decide."""
    x, y, vx, vy = (float(c) for c in state)
    ux, uy = float(u[0]), float(u[1])
    h = dt_s * dt_s / 2.0
    # p' = p + v dt + u dt^2/2, v' = v + u dt, then the speed bound (3.10)
    x1, y1, vx1, vy1 = x + vx * dt_s + ux * h, y + vy * dt_s + uy * h, vx + ux * dt_s, vy + uy * dt_s
    speed = math.hypot(vx1, vy1)
    if speed > limits.max_speed_mps:
        vx1, vy1 = vx1 * (limits.max_speed_mps / speed), vy1 * (limits.max_speed_mps / speed)
        speed = limits.max_speed_mps
    a = limits.max_accel_mps2
    scale = (speed * speed / (2.0 * a) + a * dt_s * dt_s / 8.0) / speed if speed > 0.0 else 0.0
    xs, ys = x1 + vx1 * scale, y1 + vy1 * scale
    polyline = ((x1, y1), (xs, ys))
    x0, xe, y0, ye = geom.bounds_m
    lo_x, hi_x, lo_y, hi_y = min(x, x1, xs), max(x, x1, xs), min(y, y1, ys), max(y, y1, ys)
    if lo_x < x0 + margin or hi_x > xe - margin or lo_y < y0 + margin or hi_y > ye - margin:
        return False, polyline
    return not _box_hits(geom, lo_x - margin, hi_x + margin, lo_y - margin, hi_y + margin), polyline


def filter_input(u_nominal_mps2: np.ndarray, state, own_id: str, peers: PeerSet | Sequence[PeerContingency],
                 geom: SafetyGeometry, limits: MotionLimits, dt_s: float, separation_m: float, *,
                 hold: bool = False, reach_lines: tuple[np.ndarray, np.ndarray] | None = None) -> SafeInput:
    """The input to command this step (see the module docstring).

    Parameters
    ----------
    u_nominal_mps2 : ndarray, shape (2,)
        The controller's input (norm at most ``limits.max_accel_mps2``).
    state : ndarray, shape (4,)
        Own state at this step.
    own_id : str
    peers : PeerSet or sequence of PeerContingency
        Every remembered peer (their max speeds already in ``grown_m``).
    geom : SafetyGeometry
    limits : MotionLimits
        Own bounds (input, speed, region).
    dt_s, separation_m : float
    hold : bool
        Brake (a roster peer was never heard from).
    reach_lines : (normals (Q, 2), need (Q,)), optional
        ``agent.control.separation.reach_lines`` of the silent peers: the polyline must keep
        ``n . x <= need``, and where braking itself cannot, the input is full braking
        (``LOST_LINK``); never relaxed (docs/safety.md).
    """
    state = np.asarray(state, dtype=float)
    a = limits.max_accel_mps2
    margin = margin_m(limits, dt_s)
    p = state[:2]
    brake = braking_input(state, limits, dt_s)
    # the usual step: nothing near, no peer (the polyline's box inside the border, off every zone's box)
    fast, (p1_nom, stop_nom) = _clear_of_zones_fast(geom, state, u_nominal_mps2, limits, dt_s, margin)
    hard_n, hard_need = reach_lines if reach_lines is not None else (np.zeros((0, 2)), np.zeros(0))
    if len(hard_need) and fast:
        u_nom = np.asarray(u_nominal_mps2, dtype=float)[None, :]
        fast = bool(np.all(_line_excess(state, u_nom, np.array([p1_nom]), np.array([stop_nom]), hard_n, dt_s)[:, 0]
                           <= hard_need + _TOL_M))
    if fast and not len(peers) and not hold:
        return SafeInput(u_nominal_mps2)
    flags = SafetyFlags.NONE
    zone = None if fast else _inside_zone(geom, p)
    x0, x1, y0, y1 = geom.bounds_m
    outside = not (x0 + margin - _TOL_M <= p[0] <= x1 - margin + _TOL_M
                   and y0 + margin - _TOL_M <= p[1] <= y1 - margin + _TOL_M)
    escape = zone is not None or outside
    if hold and not escape:
        # leaving a zone comes first; otherwise wait for the unheard peer braking
        return SafeInput(brake, int(SafetyFlags.SEPARATION)) if np.any(brake != u_nominal_mps2) \
            else SafeInput(u_nominal_mps2)
    target = u_nominal_mps2
    if escape:
        target = _escape_input(geom, zone, state, limits, margin, dt_s)
        if target is None:
            # no way out inside the region: braking, and the summary says so
            return SafeInput(brake, int(SafetyFlags.TRAPPED))
        flags |= SafetyFlags.ESCAPE

    # the farthest a polyline of this step reaches: the step's travel plus the longest braking
    reach = (math.hypot(state[2], state[3]) * dt_s + a * dt_s ** 2
             + limits.max_speed_mps ** 2 / (2.0 * a) + a * dt_s ** 2 / 8.0 + margin)
    normals, need = np.zeros((0, 2)), np.zeros(0)
    if len(peers):
        peers = peer_set(peers)
        # our braking segment and the peers' in one call
        starts, ends = braking_segment(np.concatenate([state[None, :], peers.states]), a, dt_s)
        # a line is at least half the gap from us: a peer whose gap (bounded below by the
        # segments' midpoints and half lengths) exceeds d + 2 R cannot bind a polyline within R
        mid, half = 0.5 * (starts + ends), 0.5 * np.hypot(*(ends - starts).T)
        gap_lb = np.hypot(*(mid[1:] - mid[0]).T) - half[0] - half[1:] - peers.grown_m
        if fast:
            r_nom = max(math.hypot(p1_nom[0] - p[0], p1_nom[1] - p[1]),
                        math.hypot(stop_nom[0] - p[0], stop_nom[1] - p[1])) + a * dt_s ** 2 / 8.0
            near = np.flatnonzero(gap_lb < separation_m + 2.0 * r_nom + _TOL_M)
            if len(near):
                n_near, off_near, _ = separating_lines((starts[0], ends[0]), starts[1 + near], ends[1 + near],
                                                       own_id, [peers.agent_ids[i] for i in near],
                                                       peers.grown_m[near])
                u_nom = np.asarray(u_nominal_mps2, dtype=float)[None, :]
                ok = np.all(_line_excess(state, u_nom, np.array([p1_nom]), np.array([stop_nom]), n_near, dt_s)[:, 0]
                            <= off_near - separation_m / 2.0 + _TOL_M)
            if not len(near) or ok:
                return SafeInput(u_nominal_mps2)
        near = np.flatnonzero(gap_lb < separation_m + 2.0 * reach + _TOL_M)
        if len(near):
            normals, offsets, _ = separating_lines((starts[0], ends[0]), starts[1 + near], ends[1 + near], own_id,
                                                   [peers.agent_ids[i] for i in near], peers.grown_m[near])
            need = offsets - separation_m / 2.0
    elif fast:
        return SafeInput(u_nominal_mps2)
    n_soft = len(need)
    if len(hard_need):
        normals, need = np.concatenate([normals, hard_n]), np.concatenate([need, hard_need])

    def admissible(u: np.ndarray):
        """Per candidate: meets every (relaxed) peer line; its zone and border clearance."""
        p1, stop = _polylines(state, u, limits, dt_s)
        zone_d = np.full(len(u), np.inf)
        if not escape:
            zone_d = np.minimum(_zone_clearance(geom, p, p1, stop, reach, margin), _border_clearance(geom, p1, stop))
        return _line_excess(state, u, p1, stop, normals, dt_s), zone_d

    # first the target and braking alone (the usual case ends here), then a polar set
    cands = np.stack([np.asarray(target, dtype=float), brake])
    excess, zone_d = admissible(cands)
    # a peer line braking cannot meet (candidate 1) moves to where braking gets
    brake_excess = excess[:, 1]
    if not escape and np.any(brake_excess[n_soft:] > need[n_soft:] + _TOL_M):
        # a silent peer's reach meets even braking's polyline: braking is what stays safe
        return SafeInput(brake, int(SafetyFlags.LOST_LINK)) if np.any(brake != u_nominal_mps2) \
            else SafeInput(u_nominal_mps2)
    relaxed = bool(np.any(brake_excess > need + _TOL_M))
    need = np.maximum(need, brake_excess)
    lines_ok = np.all(excess <= need[:, None] + _TOL_M, axis=0)
    zone_need = margin - _TOL_M
    if not escape and not np.any(lines_ok & (zone_d >= zone_need)):
        # braking does not clear the zones either: most clearance wins
        relaxed = True
        zone_need = float(zone_d[lines_ok].max()) - _TOL_M
    ok = lines_ok & (zone_d >= zone_need)
    if relaxed:
        flags |= SafetyFlags.RELAXED
    if ok[0]:
        if flags == SafetyFlags.NONE:
            return SafeInput(u_nominal_mps2)
        return SafeInput(np.array(target, dtype=float), int(flags))

    if not escape and zone_d[0] < zone_need:
        flags |= SafetyFlags.ZONE
    if not lines_ok[0]:
        flags |= SafetyFlags.SEPARATION
    polar = _polar_candidates(a)
    p_excess, p_zone = admissible(polar)
    cands = np.concatenate([cands, polar])
    excess, zone_d = np.concatenate([excess, p_excess], axis=1), np.concatenate([zone_d, p_zone])
    ok = np.all(excess <= need[:, None] + _TOL_M, axis=0) & (zone_d >= zone_need)
    dist = np.hypot(*(cands - target).T)
    dist[~ok] = np.inf
    best = cands[int(np.argmin(dist))]
    # refine once: a ring of half the polar set's spacing around the best, clipped to the bound
    ang = np.arange(16) * (2.0 * math.pi / 16)
    fine = best + (0.5 * a * _FRACTIONS[-1]) * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    norms = np.hypot(*fine.T)
    fine[norms > a] *= (a / norms[norms > a])[:, None]
    f_excess, f_zone = admissible(fine)
    f_ok = np.all(f_excess <= need[:, None] + _TOL_M, axis=0) & (f_zone >= zone_need)
    f_dist = np.hypot(*(fine - target).T)
    f_dist[~f_ok] = np.inf
    if f_dist.min() < dist.min():
        best = fine[int(np.argmin(f_dist))]
    return SafeInput(np.array(best, dtype=float), int(flags))
