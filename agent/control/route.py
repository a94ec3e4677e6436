"""A route to the waypoint around the no-fly zones (thesis 4.3 end, 6.4): the point the
waypoint follower steers at, so that no pocket of any zone shape is a trap.

Method: a visibility graph (Lozano-Perez & Wesley 1979). A Euclidean-shortest path among
polygonal obstacles is a polyline whose inner corners are convex corners of the obstacles,
so the graph of mutually visible convex corners holds it; the answer is exact for polygons
and the graphs here are tiny (tens of corners). Grid A* would search some 16 000 cells per
call and give 8-connected, up to 8 % longer paths; thesis 6.4's "maze theory" wall
follower finds a way, not a short one.

Construction (:func:`route_map`, once per agent)
------------------------------------------------
- Nodes: every convex corner of every zone pushed outward by ``clearance_m``: the miter
  point ``v + c (n_in + n_out) / (1 + n_in . n_out)`` of the two edges' outward unit normals,
  at distance ``c`` from both edge lines; a corner sharper than 90 degrees gets two miter
  points (normals turned by half the angle each), so no node is farther than ``c sqrt 2``
  from its corner. Reflex corners are never on a shortest path and give none. Nodes inside
  a zone, closer than ``NODE_CLEARANCE * c`` to any zone, or outside the region are dropped
  (a gap narrower than about ``1.5 c`` is closed to the route).
- Edges: node pairs whose segment keeps at least ``NODE_CLEARANCE * c`` from every zone
  (no grazing), weighted by length; all-pairs shortest paths by Dijkstra
  (``scipy.sparse.csgraph``), ``inf`` where none.

Query (:func:`next_point`, every step)
--------------------------------------
The straight segment position -> goal is tested against all zone edges in one vectorised
step; when it crosses no zone the goal itself is returned, exactly, and the thesis
controller is unchanged. Otherwise the route is ``p -> a -> ... -> b -> g`` minimising
``|p - a| + D[a, b] + |b - g|`` over nodes ``a`` visible from ``p`` and ``b`` visible from
``g`` (``a == b`` allowed), and the first node ``a`` is returned; ties go to the lowest
``(a, b)`` in row-major order. With no route at all the goal is returned (the safety layer
still keeps the vehicle out of the zones).

A connection ``q -> r`` from an end point (position or goal) "crosses a zone" when the
segment meets the zone's interior (a proper crossing of an edge). An end point may lie
near a zone or inside one (an agent started in a zone): only the segment's part outside
the zones holding its end points counts, so for each zone at most one crossing per end
point inside it is allowed (the way out), i.e. ``crossings <= [p in Z] + [g in Z]``. A
connection that touches an edge without crossing it (through a corner, along an edge,
an end point on an edge line) is degenerate: the direct segment is then decided exactly
(split at every boundary point, each piece's midpoint tested against the interiors);
a node connection is simply not used. An end point exactly on a boundary is inside or
outside by the even-odd rule of ``common.grid.points_in_polygon``.

Length: the route is at most ``(2 tan(phi/2) - phi) c <= 0.43 c`` longer per corner than the
shortest path keeping ``c`` from the zones (``phi <= 90`` degrees the turn at one miter
point), and never shorter than the shortest path avoiding the zones' interiors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from common.grid import zone_clearance_m

NODE_CLEARANCE = 0.5     # nodes and node-to-node edges keep this fraction of clearance_m
_CONVEX_SIN = 1e-9       # a corner with |sin| of its turn below this is straight: no node
_INTERIOR_RTOL = 1e-9    # exact test: a piece is inside a zone deeper than this times the region size


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RouteMap:
    """The visibility graph over a region's no-fly zones (computed once per agent).

    With ``V`` nodes, ``Z`` zones, ``N`` zone corners, the zones' corners are laid out as one
    chain of ``N + Z`` points (each zone's ring closed by repeating its first corner) and
    its ``E = N + Z - 1`` consecutive pairs; ``Z - 1`` of these join two zones and are no
    edge (their ``edge_zone`` row is zero and they never count as crossed).

    Attributes
    ----------
    nodes_m : ndarray, shape (V, 2)
        Convex corners pushed outward by ``clearance_m``.
    visible : ndarray of bool, shape (V, V)
        Node pairs joined by a segment keeping ``NODE_CLEARANCE * clearance_m`` from every
        zone (diagonal False).
    distances_m : ndarray, shape (V, V)
        Shortest path lengths over the node graph, ``inf`` where none, 0 on the diagonal.
    predecessors : ndarray of int, shape (V, V)
        ``predecessors[a, j]``: the node before ``j`` on the shortest path from ``a``
        (-9999 where none, scipy's convention).
    zones_m : tuple of ndarray, each shape (k, 2)
        The zones' corners (repeated corners removed).
    bounds_m : tuple of float
        Region ``(x_min, x_max, y_min, y_max)``.
    clearance_m : float
    chain_x_m, chain_y_m : ndarray, shape (N + Z,)
        The corner chain.
    edge_x_m, edge_y_m : ndarray, shape (E,)
        Pair directions ``w - u`` (0 for the joins).
    edge_y_safe_m : ndarray, shape (E,)
        ``edge_y_m`` with its zeros replaced by 1 (the point-in-zone test divides by it).
    edge_offset_m2 : ndarray, shape (E,)
        ``e x u = ex uy - ey ux``, so that ``e x (q - u) = ex qy - ey qx - edge_offset_m2``
        (-1 for the joins, whose orientation is then always +1).
    edge_zone : ndarray, shape (E, Z)
        1.0 where the pair is an edge of that zone, else 0.
    edge_zone_id : ndarray of int, shape (E,)
        The zone of each pair (-1 for the joins).
    edge_sign : ndarray, shape (E,)
        +1 where the pair's zone runs counter-clockwise (its inside left of the edge), -1
        clockwise, 0 for the joins.
    edge_box_m : ndarray, shape (2, 2, E)
        ``[[x_min, y_min], [x_max, y_max]]`` of each pair.
    segment_terms : ndarray, shape (3, N + Z + E)
        ``[[chain_y, edge_x], [chain_x, edge_y], [1, edge_offset]]``: the orientations to a
        line and the sides of edge lines are one product with it.
    node_side_m2 : ndarray, shape (V, E)
        ``e x (node - u)``: which side of each edge line each node lies on.
    node_corner_terms : ndarray, shape (3, V * (N + Z))
        ``n x c``, ``c_x - n_x`` and ``n_y - c_y`` for every node ``n`` and chain point ``c``
        (row-major over ``(V, N + Z)``), so that
        ``(n - q) x (c - q) = [1, q_y, q_x] @ node_corner_terms``.
    """

    nodes_m: np.ndarray
    visible: np.ndarray
    distances_m: np.ndarray
    predecessors: np.ndarray
    zones_m: tuple
    bounds_m: tuple
    clearance_m: float
    chain_x_m: np.ndarray
    chain_y_m: np.ndarray
    edge_x_m: np.ndarray
    edge_y_m: np.ndarray
    edge_y_safe_m: np.ndarray
    edge_offset_m2: np.ndarray
    edge_zone: np.ndarray
    edge_zone_id: np.ndarray
    edge_sign: np.ndarray
    edge_box_m: np.ndarray
    segment_terms: np.ndarray
    node_side_m2: np.ndarray
    node_corner_terms: np.ndarray


# --------------------------------------------------------------------------- construction


def _clean_zone(vertices_m, index: int) -> np.ndarray:
    """A zone's corners ``(k, 2)`` with repeated (and closing) corners removed; ValueError if unusable."""
    z = np.asarray(vertices_m, dtype=float)
    if z.ndim != 2 or z.shape[1] != 2 or not np.isfinite(z).all():
        raise ValueError(f"zones_vertices_m[{index}]: expected finite corners of shape (k, 2), got {z.shape}")
    keep = np.any(z != np.roll(z, 1, axis=0), axis=1)
    z = z[keep] if keep.any() else z[:1]
    if len(z) < 3 or abs(_signed_area2(z)) == 0.0:
        raise ValueError(f"zones_vertices_m[{index}]: needs 3 or more distinct corners enclosing an area")
    return z


def _signed_area2(z: np.ndarray) -> float:
    """Twice the signed area (> 0 counter-clockwise) of a ring ``(k, 2)``."""
    x, y = z[:, 0], z[:, 1]
    return float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _corner_nodes(z: np.ndarray, clearance_m: float) -> np.ndarray:
    """Miter points ``(m, 2)`` at the convex corners of one zone ``(k, 2)``, in corner order."""
    s = 1.0 if _signed_area2(z) > 0 else -1.0
    e_in = z - np.roll(z, 1, axis=0)
    e_out = np.roll(z, -1, axis=0) - z
    len_in = np.hypot(e_in[:, 0], e_in[:, 1])
    len_out = np.hypot(e_out[:, 0], e_out[:, 1])
    # outward unit normal of an edge e: s (ey, -ex) / |e| (right of a counter-clockwise ring)
    n_in = s * np.column_stack([e_in[:, 1], -e_in[:, 0]]) / len_in[:, None]
    n_out = s * np.column_stack([e_out[:, 1], -e_out[:, 0]]) / len_out[:, None]
    turn = s * (e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]) / (len_in * len_out)
    out = []
    for i in np.flatnonzero(turn > _CONVEX_SIN):
        a, b = n_in[i], n_out[i]
        # phi: angle the outward normal turns through at this corner, in (0, pi)
        phi = math.atan2(s * (a[0] * b[1] - a[1] * b[0]), float(a @ b))
        if phi <= math.pi / 2:
            normals = [(a, b)]
        else:
            half = s * phi / 2
            mid = np.array([a[0] * math.cos(half) - a[1] * math.sin(half),
                            a[0] * math.sin(half) + a[1] * math.cos(half)])
            normals = [(a, mid), (mid, b)]
        for na, nb in normals:
            # miter point: distance c from both lines with outward normals na, nb
            out.append(z[i] + clearance_m * (na + nb) / (1.0 + float(na @ nb)))
    return np.array(out, dtype=float).reshape(-1, 2)


def _chain(zones: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """The corner chain and its pairs (see :class:`RouteMap`)."""
    rings = [np.vstack([z, z[:1]]) for z in zones]
    chain = np.vstack(rings)
    u, w = chain[:-1], chain[1:]
    e = w - u
    zone_of = np.full(len(u), -1)
    start = 0
    for k, ring in enumerate(rings):
        zone_of[start:start + len(ring) - 1] = k
        start += len(ring)
    join = zone_of < 0
    e[join] = 0.0
    offset = e[:, 0] * u[:, 1] - e[:, 1] * u[:, 0]
    offset[join] = -1.0
    edge_zone = np.zeros((len(u), len(zones)))
    edge_zone[~join, zone_of[~join]] = 1.0
    signs = np.array([np.sign(_signed_area2(z)) for z in zones] + [0.0])
    return chain, e, offset, edge_zone, zone_of, signs[zone_of]


def _side(ex: np.ndarray, ey: np.ndarray, offset: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``e x (q - u)`` for points ``q (m, 2)`` and every pair; shape (m, E)."""
    return ex * q[:, 1:2] - ey * q[:, 0:1] - offset


def _node_visibility(nodes: np.ndarray, chain: np.ndarray, corners: np.ndarray, side: np.ndarray,
                     min_gap_m: float) -> np.ndarray:
    """Node pairs ``(V, V)`` whose segment keeps ``min_gap_m`` from every zone.

    The nodes already keep that gap, so a segment does when it crosses no edge and every
    zone corner ``(N, 2)`` is at least ``min_gap_m`` from it.
    """
    v = len(nodes)
    vis = np.zeros((v, v), dtype=bool)
    cx, cy = chain[:, 0], chain[:, 1]
    for i in range(v - 1):
        a, b = nodes[i], nodes[i + 1:]
        d = b - a                                                    # (J, 2)
        # orientation of every chain point to the line a -> b; a pair crosses it when its ends differ
        o = d[:, :1] * (cy - a[1]) - d[:, 1:] * (cx - a[0])          # (J, N + Z)
        cross = ((o[:, :-1] * o[:, 1:]) <= 0) & ((side[i] * side[i + 1:]) <= 0)
        # distance of each corner to the segment: foot t in [0, 1]
        rel = corners[None, :, :] - a                                # (1, N, 2)
        t = np.clip((rel[..., 0] * d[:, :1] + rel[..., 1] * d[:, 1:]) / (d ** 2).sum(1, keepdims=True), 0.0, 1.0)
        gap = np.hypot(rel[..., 0] - t * d[:, :1], rel[..., 1] - t * d[:, 1:]).min(axis=1)
        vis[i, i + 1:] = ~cross.any(axis=1) & (gap >= min_gap_m)
    return vis | vis.T


def route_map(zones_vertices_m: Sequence[np.ndarray], bounds_m: tuple[float, float, float, float],
              clearance_m: float) -> RouteMap:
    """Build the visibility graph over the no-fly zones of a region.

    Parameters
    ----------
    zones_vertices_m : sequence of array-like, each shape (k, 2)
        The zones' corners in order (either orientation, closing corner optional; simple
        polygons, concave allowed). Empty: every :func:`next_point` is the goal.
    bounds_m : (x_min, x_max, y_min, y_max)
        The region; nodes outside it are dropped.
    clearance_m : float
        How far (> 0) the nodes are pushed out of the corners.

    Returns
    -------
    RouteMap

    Raises
    ------
    ValueError
        A zone that is not ``(k, 2)`` finite with 3 or more distinct corners and an area,
        bounds that are not finite and increasing, a clearance that is not finite and > 0.
    """
    c = float(clearance_m)
    if not (math.isfinite(c) and c > 0):
        raise ValueError(f"clearance_m must be finite and > 0, got {clearance_m!r}")
    x0, x1, y0, y1 = (float(b) for b in bounds_m)
    if not (all(map(math.isfinite, (x0, x1, y0, y1))) and x0 < x1 and y0 < y1):
        raise ValueError(f"bounds_m must be finite (x_min, x_max, y_min, y_max) with min < max, got {bounds_m!r}")
    zones = [_clean_zone(z, i) for i, z in enumerate(zones_vertices_m)]
    gap = NODE_CLEARANCE * c
    if zones:
        nodes = np.vstack([_corner_nodes(z, c) for z in zones])
        keep = ((nodes[:, 0] >= x0) & (nodes[:, 0] <= x1) & (nodes[:, 1] >= y0) & (nodes[:, 1] <= y1))
        for z in zones:
            keep &= zone_clearance_m(nodes[:, 0], nodes[:, 1], z) >= gap
        nodes = nodes[keep]
        chain, e, offset, edge_zone, zone_of, sign = _chain(zones)
    else:
        nodes = np.zeros((0, 2))
        chain, e, offset, edge_zone = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 0))
        zone_of, sign = np.zeros(0, dtype=int), np.zeros(0)
    side = _side(e[:, 0], e[:, 1], offset, nodes)
    visible = _node_visibility(nodes, chain, np.vstack(zones) if zones else chain, side, gap)
    i, j = np.nonzero(visible)
    lengths = np.hypot(*(nodes[i] - nodes[j]).T)
    if len(nodes):
        graph = csr_matrix((lengths, (i, j)), shape=(len(nodes),) * 2)
        dist, pred = shortest_path(graph, method="D", directed=False, return_predecessors=True)
    else:
        dist, pred = np.zeros((0, 0)), np.zeros((0, 0), dtype=np.int32)
    return RouteMap(nodes_m=_readonly(nodes), visible=_readonly(visible),
                    distances_m=_readonly(dist.reshape(len(nodes), len(nodes))),
                    predecessors=_readonly(pred.reshape(len(nodes), len(nodes))),
                    zones_m=tuple(_readonly(z) for z in zones), bounds_m=(x0, x1, y0, y1), clearance_m=c,
                    chain_x_m=_readonly(chain[:, 0]), chain_y_m=_readonly(chain[:, 1]),
                    edge_x_m=_readonly(e[:, 0]), edge_y_m=_readonly(e[:, 1]),
                    edge_y_safe_m=_readonly(np.where(e[:, 1] == 0, 1.0, e[:, 1])),
                    edge_offset_m2=_readonly(offset), edge_zone=_readonly(edge_zone),
                    edge_zone_id=_readonly(zone_of), edge_sign=_readonly(sign),
                    edge_box_m=_readonly(np.stack([np.minimum(chain[:-1], chain[1:]).T,
                                                   np.maximum(chain[:-1], chain[1:]).T])),
                    segment_terms=_readonly(np.block([[chain[:, 1], e[:, 0]], [chain[:, 0], e[:, 1]],
                                                      [np.ones(len(chain)), offset]])),
                    node_side_m2=_readonly(side),
                    node_corner_terms=_readonly(np.stack([
                        (nodes[:, :1] * chain[:, 1] - nodes[:, 1:] * chain[:, 0]).ravel(),
                        (chain[:, 0] - nodes[:, :1]).ravel(), (nodes[:, 1:] - chain[:, 1]).ravel()])))


# --------------------------------------------------------------------------- queries


def _inside(route: RouteMap, q: np.ndarray) -> np.ndarray:
    """Which zones hold each point of ``q`` (2, 2) by the even-odd rule, with the same
    arithmetic as ``common.grid.points_in_polygon``; (2, Z) float 0/1."""
    ya, yb = route.chain_y_m[:-1], route.chain_y_m[1:]
    qx, qy = q[:, :1], q[:, 1:]
    crosses = (ya > qy) != (yb > qy)
    # where crosses, edge_y_m != 0 and edge_y_safe_m is edge_y_m
    x_cross = route.chain_x_m[:-1] + (qy - ya) * route.edge_x_m / route.edge_y_safe_m
    hits = (crosses & (qx < x_cross)).astype(float)
    return (hits @ route.edge_zone) % 2.0


def _direct_blocked_exact(route: RouteMap, p: np.ndarray, g: np.ndarray, in_p: np.ndarray,
                          in_g: np.ndarray) -> bool:
    """Whether the part of ``p -> g`` outside the zones holding ``p``/``g`` meets a zone's interior.

    The segment is split at every point it shares with a zone boundary; each piece lies
    wholly inside or outside each zone and is judged by its midpoint (inside deeper than
    a rounding tolerance, so a piece along an edge is outside).
    """
    d = g - p
    ts = [0.0, 1.0]
    for z in route.zones_m:
        u, w = z, np.roll(z, -1, axis=0)
        e = w - u
        den = d[0] * e[:, 1] - d[1] * e[:, 0]
        r = u - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (r[:, 0] * e[:, 1] - r[:, 1] * e[:, 0]) / den
            s = (r[:, 0] * d[1] - r[:, 1] * d[0]) / den
        ok = (den != 0) & (t >= 0) & (t <= 1) & (s >= 0) & (s <= 1)
        ts.extend(t[ok].tolist())
        # parallel pairs and the corners themselves: where the corners project onto the segment
        tv = (r @ d) / float(d @ d)
        ts.extend(tv[(tv > 0) & (tv < 1)].tolist())
    ts = np.unique(np.clip(ts, 0.0, 1.0))
    mid = p + 0.5 * (ts[:-1] + ts[1:])[:, None] * d
    tol = _INTERIOR_RTOL * max(route.bounds_m[1] - route.bounds_m[0], route.bounds_m[3] - route.bounds_m[2])
    for k, z in enumerate(route.zones_m):
        deep = zone_clearance_m(mid[:, 0], mid[:, 1], z) < -tol
        lo, hi = 0, len(deep)
        if in_p[k]:
            while lo < hi and deep[lo]:
                lo += 1
        if in_g[k]:
            while hi > lo and deep[hi - 1]:
                hi -= 1
        if deep[lo:hi].any():
            return True
    return False


def _boxes_meet(route: RouteMap, pairs: np.ndarray, p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Whether the bounding boxes of chain pairs ``pairs`` (m,) and of ``p -> g`` overlap; (m,) bool.

    Orientation products of zero also pass collinear segments that do not meet; their boxes
    are apart.
    """
    lo, hi = route.edge_box_m[:, :, pairs]                                    # (2, m) each
    return ((lo[0] <= max(p[0], g[0])) & (hi[0] >= min(p[0], g[0]))
            & (lo[1] <= max(p[1], g[1])) & (hi[1] >= min(p[1], g[1])))


def _endpoint_visibility(route: RouteMap, q: np.ndarray, q_side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodes visible from each end point held by no zone (see the module docstring).

    Parameters
    ----------
    q : ndarray, shape (2, 2)
        Position and goal.
    q_side : ndarray, shape (2, E)
        ``e x (q - u)`` of each end point to each edge line.

    Returns
    -------
    visible : ndarray of bool, shape (2, V)
        The segment end point -> node touches no edge (an end point inside a zone sees none).
    closest : ndarray, shape (2, V, E)
        ``< 0`` where the segment crosses the edge, ``0`` where it touches it without crossing.
    """
    v = len(route.nodes_m)
    # orientation of each corner c to the line q -> node n, (n - q) x (c - q), expanded
    # (one product for both end points); a pair straddles the line where its ends differ
    weights = np.array([[1.0, q[0, 1], q[0, 0]], [1.0, q[1, 1], q[1, 0]]])
    o = (weights @ route.node_corner_terms).reshape(2, v, -1)               # (2, V, N + Z)
    prod_chain = o[..., :-1] * o[..., 1:]
    prod_side = route.node_side_m2 * q_side[:, None, :]                       # (2, V, E)
    # crossing an edge <=> both products < 0; touching it without crossing <=> max == 0
    closest = np.maximum(prod_chain, prod_side)
    return closest.min(axis=2) > 0, closest


def _direct_crossings(route: RouteMap, crossed: np.ndarray, q_side: np.ndarray) -> tuple[bool, bool, bool]:
    """Decide the segment ``p -> g`` from its proper crossings ``crossed`` (m,) (pair indices).

    Along the segment each zone's crossings alternate entry and exit; entering is where
    ``g`` lies on the zone's side of the edge line. A leading exit means ``p`` is inside
    that zone, a trailing entry that ``g`` is; what remains of a zone's crossings after
    dropping those is a piece of the segment through the zone.

    Returns
    -------
    (blocked, p_inside_one, g_inside_one) : bools
    """
    side_p = q_side[0, crossed].tolist()
    side_g = q_side[1, crossed].tolist()
    inward = (route.edge_sign[crossed] * q_side[1, crossed] > 0).tolist()
    by_zone: dict = {}
    for zone, sp, sg, entry in zip(route.edge_zone_id[crossed].tolist(), side_p, side_g, inward):
        # the side of the edge line is affine along the segment: zero at t = sp / (sp - sg)
        by_zone.setdefault(zone, []).append((sp / (sp - sg), entry))
    blocked = p_in = g_in = False
    for crossings in by_zone.values():
        entries = [entry for _, entry in sorted(crossings)]
        if not entries[0]:
            p_in = True
            entries = entries[1:]
        if entries and entries[-1]:
            g_in = True
            entries = entries[:-1]
        blocked = blocked or bool(entries)
    return blocked, p_in, g_in


def _plan(route: RouteMap, p: np.ndarray, g: np.ndarray) -> tuple[int, int] | None:
    """``None`` when the straight segment is free or no route exists, else the route's first
    and last nodes ``(a, b)``."""
    px, py, gx, gy = float(p[0]), float(p[1]), float(g[0]), float(g[1])
    if route.edge_x_m.size == 0 or (px == gx and py == gy):
        return None
    dx, dy = gx - px, gy - py
    # one product gives the orientation of each corner to the line p -> g,
    # (g - p) x (c - p), and of p and g to each edge line, e x (q - u)
    left = np.array([[dx, -dy, dy * px - dx * py], [py, -px, -1.0], [gy, -gx, -1.0]])
    terms = left @ route.segment_terms
    n = route.chain_x_m.size
    o, q_side = terms[0, :n], terms[1:, n:]
    # a pair straddles the line p -> g where its ends' orientations differ, and p, g lie
    # on either side of the pair's line where theirs do: the segments cross properly where
    # both products are < 0, touch without crossing (a corner or an end point on the other's
    # line, collinear) where the larger is 0
    closest = np.maximum(o[:-1] * o[1:], q_side[0] * q_side[1])
    if closest.min() > 0:
        return None
    q = np.array([[px, py], [gx, gy]])
    inside = None
    odd = np.flatnonzero(closest == 0) if np.count_nonzero(closest == 0) else ()
    if len(odd) and _boxes_meet(route, odd, p, g).any():
        inside = _inside(route, q)
        blocked = _direct_blocked_exact(route, p, g, inside[0], inside[1])
        held = inside.any(axis=1).tolist()
    else:
        blocked, *held = _direct_crossings(route, np.flatnonzero(closest < 0), q_side)
    if not blocked or len(route.nodes_m) == 0:
        return None
    vis, closest_nodes = _endpoint_visibility(route, q, q_side)
    for k in (0, 1):
        if held[k] or not vis[k].any():
            # inside a zone (or seeing no node, which is how an end point inside a zone that
            # the segment never leaves shows): one proper crossing of each zone holding it
            # (the way out) is allowed, nothing degenerate
            if inside is None:
                inside = _inside(route, q)
            if inside[k].any():
                counts = (closest_nodes[k] < 0) @ route.edge_zone              # (V, Z)
                vis[k] = ~(closest_nodes[k] == 0).any(axis=1) & (counts <= inside[k]).all(axis=1)
    far = np.hypot(route.nodes_m[None, :, 0] - q[:, :1], route.nodes_m[None, :, 1] - q[:, 1:])
    far = np.where(vis, far, np.inf)                                          # (2, V)
    # |p - a| + D[a, b] + |b - g| over every pair; argmin takes the first (lowest a, then b)
    total = far[0][:, None] + route.distances_m + far[1][None, :]
    best = int(np.argmin(total))
    if not total.flat[best] < np.inf:
        return None
    return divmod(best, len(route.nodes_m))


def _as_point(q, name: str) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {q.shape}")
    return q


def next_point(route: RouteMap, position_m, goal_m) -> np.ndarray:
    """The point the waypoint follower steers at on the way to ``goal_m``.

    Parameters
    ----------
    route : RouteMap
    position_m : array-like, shape (2,)
        The agent's position (may be near or inside a zone).
    goal_m : array-like, shape (2,)
        The waypoint.

    Returns
    -------
    ndarray, shape (2,)
        ``goal_m`` itself (the same values, a new array) when the straight segment crosses
        no zone or no route exists; else the first node of the shortest route.
    """
    p, g = _as_point(position_m, "position_m"), _as_point(goal_m, "goal_m")
    ab = _plan(route, p, g)
    if ab is None:
        return g.copy()
    return route.nodes_m[ab[0]].copy()


def path(route: RouteMap, position_m, goal_m) -> np.ndarray:
    """The whole route from ``position_m`` to ``goal_m`` (for tests and plots).

    Parameters
    ----------
    route : RouteMap
    position_m, goal_m : array-like, shape (2,)

    Returns
    -------
    ndarray, shape (m, 2)
        ``[position, nodes..., goal]``; ``m = 2`` when the straight segment is free or when
        no route exists (what :func:`next_point` steers at then).
    """
    p, g = _as_point(position_m, "position_m"), _as_point(goal_m, "goal_m")
    ab = _plan(route, p, g)
    if ab is None:
        return np.vstack([p, g])
    a, b = ab
    chain = [b]
    while chain[-1] != a:
        chain.append(int(route.predecessors[a, chain[-1]]))
    return np.vstack([p, route.nodes_m[chain[::-1]], g])
