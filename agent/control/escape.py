"""The way out of a no-fly zone that stays in the region (the safety layer's ``ESCAPE``).

A vehicle inside a zone (a start there, or pushed in) leaves it by the shortest straight way
whose far side is free: for each edge of the zone, nearest first, the ray from the vehicle
through the edge's nearest point must leave the zone there (not earlier, as a concave zone
may), and beyond it have room to stop ``clearance_m`` past the edge, ``clearance_m`` before
the next zone edge, and inside the region shrunk by ``clearance_m``. The first such ray is
the way; none means the vehicle cannot get out inside the region (``TRAPPED``).

Along the way the vehicle accelerates fully unless the braking segment after the step
would end beyond the room; then it takes the largest smaller push that fits (down to full
braking), so it never overshoots into the border or the next zone. A zone on the region's
border, or two zones that touch, thus send it out through the free side.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math

import numpy as np

from common.grid import points_in_polygon

_TOL_M = 1e-6
_PUSHES = (1.0, 0.75, 0.5, 0.25, 0.0)   # fractions of full acceleration along the way, tried in order


def _ray_hits(p: np.ndarray, d: np.ndarray, edge_a: np.ndarray, edge_b: np.ndarray) -> np.ndarray:
    """Distance along the ray ``p + t d`` (``|d| = 1``) to each edge ``[a, b]``, inf where it
    misses or runs parallel, shape (E,)."""
    e = edge_b - edge_a
    w = edge_a - p
    den = d[0] * e[:, 1] - d[1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
        s = (w[:, 0] * d[1] - w[:, 1] * d[0]) / den
    hit = (np.abs(den) > 1e-12) & (s >= -1e-9) & (s <= 1.0 + 1e-9) & (t > _TOL_M)
    return np.where(hit, t, np.inf)


def _box_interval(p: np.ndarray, d: np.ndarray, box) -> tuple[float, float]:
    """``[t_in, t_out]`` of the ray ``p + t d`` inside the box ``(x0, x1, y0, y1)`` (slabs);
    empty when ``t_in > t_out``."""
    lo, hi = -math.inf, math.inf
    for axis, (b0, b1) in enumerate(((box[0], box[1]), (box[2], box[3]))):
        if abs(d[axis]) < 1e-12:
            if not b0 <= p[axis] <= b1:
                return math.inf, -math.inf
            continue
        t0, t1 = (b0 - p[axis]) / d[axis], (b1 - p[axis]) / d[axis]
        lo, hi = max(lo, min(t0, t1)), min(hi, max(t0, t1))
    return lo, hi


def exit_way(zones: tuple, edge_a: np.ndarray, edge_b: np.ndarray, bounds_m, zone: int, p: np.ndarray,
             clearance_m: float) -> tuple[np.ndarray, float, float] | None:
    """The shortest way out of ``zones[zone]`` from ``p`` (module docstring).

    Parameters
    ----------
    zones : tuple of ndarray, each (k, 2)
    edge_a, edge_b : ndarray, shape (E, 2)
        Every zone's edges (``agent.control.safety.SafetyGeometry``).
    bounds_m : (x0, x1, y0, y1)
    zone : int
        The zone ``p`` is inside of.
    p : ndarray, shape (2,)
    clearance_m : float

    Returns
    -------
    (direction (2,), exit_m, room_m) or None
        Unit direction, the distance to the zone's edge along it, and how far along it the
        vehicle may stop; None when no way out stays inside the region.
    """
    z = zones[zone]
    a, b = z, np.roll(z, -1, axis=0)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
    foot = a + t[:, None] * ab
    dist = np.hypot(*(foot - p).T)
    x0, x1, y0, y1 = bounds_m
    inner = (x0 + clearance_m, x1 - clearance_m, y0 + clearance_m, y1 - clearance_m)
    for i in np.argsort(dist, kind="stable"):
        length = float(dist[i])
        if length > 1e-9:
            d = (foot[i] - p) / length
        else:
            # on the edge: out along the edge's normal, away from the zone's inside
            e = ab[i] / max(math.hypot(*ab[i]), 1e-300)
            d = np.array([e[1], -e[0]])
            probe = p + d * clearance_m
            if points_in_polygon(np.array([probe[0]]), np.array([probe[1]]), z)[0]:
                d = -d
        hits = _ray_hits(p, d, edge_a, edge_b)
        if np.any(hits < length - 1e-6):
            continue     # the ray meets an edge before this one's: not the way out here
        probe = p + d * (length + 0.5 * clearance_m)
        if any(points_in_polygon(probe[:1], probe[1:], other)[0] for other in zones):
            continue     # out of this zone straight into another (they touch)
        beyond = hits[hits > length + 1e-6]
        next_m = float(beyond.min()) if len(beyond) else math.inf
        t_in, t_out = _box_interval(p, d, inner)
        room = min(next_m - clearance_m, t_out)
        if max(length + clearance_m, t_in) <= room:
            return d, length, room
    return None


def escape_push(state: np.ndarray, direction: np.ndarray, room_m: float, max_accel_mps2: float,
                max_speed_mps: float, dt_s: float) -> np.ndarray:
    """The input along ``direction`` that gets out fastest and can still stop within
    ``room_m`` of the present position: the largest of ``_PUSHES`` whose braking segment after
    the step ends there, else full braking, shape (2,)."""
    p, v = state[:2], state[2:4]
    a = max_accel_mps2
    for f in _PUSHES:
        u = direction * (f * a)
        # eq. 3.10, then the speed bound; the stop after the step: L(|v'|) along v'
        p1 = p + v * dt_s + u * (dt_s * dt_s / 2.0)
        v1 = v + u * dt_s
        speed = math.hypot(v1[0], v1[1])
        if speed > max_speed_mps:
            v1, speed = v1 * (max_speed_mps / speed), max_speed_mps
        length = speed * speed / (2.0 * a) + a * dt_s * dt_s / 8.0
        stop = p1 + (v1 / speed * length if speed > 0.0 else 0.0)
        if float((stop - p) @ direction) <= room_m:
            return u
    s = math.hypot(v[0], v[1])
    return -v * (min(a, s / dt_s) / s) if s > 0.0 else np.zeros(2)
