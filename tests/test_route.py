"""Route to the waypoint around no-fly zones (agent/control/route.py): the goal itself on a free line,
closed-form lengths, U-shaped pockets, valid and near-shortest routes on random zones
(against an 8-connected grid Dijkstra), and a kinematic follower that gets out of a U."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from agent.control import route as R
from common.grid import points_in_polygon, zone_clearance_m

BOUNDS = (0.0, 600.0, 0.0, 600.0)
C = 15.0                       # clearance_m of the random cases
GRID_H = 3.0                   # cell of the reference grid
DIAGONAL_EXCESS = 1.0 / math.cos(math.pi / 8)  # an 8-connected path is at most this much longer


def rect(x0, y0, x1, y1):
    return np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], dtype=float)


def u_shape(x0, y0, width, height, wall, opening="up"):
    """A U of outer size ``width x height`` with walls ``wall`` thick, open towards ``opening``."""
    x1, y1 = x0 + width, y0 + height
    up = np.array([(x0, y0), (x1, y0), (x1, y1), (x1 - wall, y1), (x1 - wall, y0 + wall),
                   (x0 + wall, y0 + wall), (x0 + wall, y1), (x0, y1)], dtype=float)
    if opening == "up":
        return up
    if opening == "down":  # mirror in y about the centre
        return np.column_stack([up[:, 0], y0 + y1 - up[:, 1]])
    raise ValueError(opening)


def length(poly: np.ndarray) -> float:
    return float(np.hypot(*np.diff(poly, axis=0).T).sum())


def samples(a, b, spacing_m=0.5):
    """Points along the open segment a -> b, at most ``spacing_m`` apart; shape (k, 2)."""
    k = max(2, int(math.ceil(np.hypot(*(b - a)) / spacing_m)))
    t = (np.arange(1, k) / k)[:, None]
    return a + t * (b - a)


def inside_any(points, zones):
    return np.any([points_in_polygon(points[:, 0], points[:, 1], z) for z in zones], axis=0)


def clearance(points, zones):
    return np.min([zone_clearance_m(points[:, 0], points[:, 1], z) for z in zones], axis=0)


def assert_valid(poly, zones, route, start_inside=False):
    """No segment enters a zone (a start inside a zone may only leave it); node-to-node
    segments keep NODE_CLEARANCE * clearance."""
    for i, (a, b) in enumerate(zip(poly[:-1], poly[1:])):
        pts = samples(a, b)
        bad = inside_any(pts, zones)
        if i == 0 and start_inside:
            # the way out: inside only on an initial stretch
            first_out = np.argmin(bad) if not bad.all() else len(bad)
            bad = bad[first_out:]
        assert not bad.any(), f"segment {i} {a} -> {b} enters a zone at {pts[np.argmax(bad)]}"
        if 0 < i < len(poly) - 2:
            assert clearance(pts, zones).min() >= R.NODE_CLEARANCE * route.clearance_m * (1 - 1e-9), i


def grid_length(zones, p, g, clearance_m, bounds=BOUNDS, h=GRID_H):
    """Shortest 8-connected path over cell centres keeping ``clearance_m`` from the zones
    (0: outside them), plus the legs from ``p``, ``g`` to their cells; inf if none."""
    x0, x1, y0, y1 = bounds
    xs, ys = np.arange(x0 + h / 2, x1, h), np.arange(y0 + h / 2, y1, h)
    X, Y = np.meshgrid(xs, ys)
    margin = clearance(np.column_stack([X.ravel(), Y.ravel()]), zones).reshape(X.shape)
    free = margin >= clearance_m if clearance_m > 0 else margin > 0
    idx = np.arange(free.size).reshape(free.shape)
    ny, nx = free.shape
    rows, cols, w = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        i, j = np.arange(ny - di)[:, None], np.arange(max(0, -dj), nx - max(0, dj))[None, :]
        both = free[i, j] & free[i + di, j + dj]
        rows.append(idx[i, j][both]), cols.append(idx[i + di, j + dj][both])
        w.append(np.full(int(both.sum()), h * math.hypot(di, dj)))
    graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(free.size, free.size)).tocsr()

    def cell(q):
        i, j = int((q[1] - y0) // h), int((q[0] - x0) // h)
        assert free[i, j], q
        return idx[i, j], math.hypot(q[0] - xs[j], q[1] - ys[i])

    (s, ds), (t, dt) = cell(p), cell(g)
    return float(dijkstra(graph, directed=False, indices=s)[t]) + ds + dt


def straight_blocked(p, g, zones):
    return bool(inside_any(samples(np.asarray(p, float), np.asarray(g, float)), zones).any())


# --------------------------------------------------------------------------- by hand


def test_free_line_returns_the_goal_exactly():
    route = R.route_map([rect(200, 200, 400, 400)], BOUNDS, 20.0)
    goal = np.array([550.123456789, 100.000000001])
    out = R.next_point(route, [50.0, 120.0], goal)
    assert out.shape == (2,) and out.dtype == np.float64
    assert np.array_equal(out, goal) and out is not goal
    assert np.array_equal(R.path(route, [50.0, 120.0], goal), [[50.0, 120.0], goal])
    # no zones at all: always the goal
    empty = R.route_map([], BOUNDS, 20.0)
    assert len(empty.nodes_m) == 0
    assert np.array_equal(R.next_point(empty, [10.0, 10.0], [590.0, 590.0]), [590.0, 590.0])
    # at the goal
    assert np.array_equal(R.next_point(route, goal, goal), goal)


def test_around_one_rectangle_the_length_is_closed_form_in_either_orientation():
    ccw = rect(400, 300, 600, 700)
    p, g = np.array([300.0, 800.0]), np.array([700.0, 500.0])
    corner = np.array([600.0 + 20.0, 700.0 + 20.0])  # top-right corner pushed out by c along both normals
    for zone in (ccw, ccw[::-1], np.roll(ccw[::-1], 1, axis=0)):
        route = R.route_map([zone], (0.0, 1000.0, 0.0, 1000.0), 20.0)
        assert sorted(map(tuple, route.nodes_m)) == [(380, 280), (380, 720), (620, 280), (620, 720)]
        assert np.allclose(R.next_point(route, p, g), corner, rtol=0, atol=1e-12)
        poly = R.path(route, p, g)
        assert np.allclose(poly, [p, corner, g], rtol=0, atol=1e-12)
        assert length(poly) == pytest.approx(np.hypot(*(corner - p)) + np.hypot(*(g - corner)), rel=1e-12)


def test_around_one_rectangle_two_corners_when_the_goal_is_straight_behind():
    route = R.route_map([rect(400, 300, 600, 700)], (0.0, 1000.0, 0.0, 1000.0), 20.0)
    p, g = np.array([300.0, 480.0]), np.array([700.0, 470.0])
    poly = R.path(route, p, g)
    # below is shorter (the line sits below the middle): (380, 280) and (620, 280)
    assert np.allclose(poly[1:-1], [[380, 280], [620, 280]])
    assert length(poly) == pytest.approx(np.hypot(80, 200) + 240 + np.hypot(80, 190), rel=1e-12)


def test_a_sharp_corner_gets_two_nodes_within_c_sqrt2():
    spike = np.array([(0.0, 0.0), (300.0, 40.0), (0.0, 80.0)])  # about 15 degrees at (300, 40)
    route = R.route_map([spike], (-500.0, 500.0, -500.0, 500.0), 10.0)
    near = route.nodes_m[np.hypot(*(route.nodes_m - [300.0, 40.0]).T) < 50]
    assert len(near) == 2
    d = np.hypot(*(near - [300.0, 40.0]).T)
    assert np.all(d >= 10.0 - 1e-9) and np.all(d <= 10.0 * math.sqrt(2) + 1e-9)
    assert np.all(zone_clearance_m(near[:, 0], near[:, 1], spike) >= 10.0 - 1e-9)


def test_reflex_corners_give_no_node_and_close_corners_are_dropped():
    u = u_shape(100, 100, 300, 300, 60)
    route = R.route_map([u], BOUNDS, 20.0)
    # 8 corners, 2 reflex (pocket bottom): 6 nodes, all outside and clear
    assert len(route.nodes_m) == 6
    assert clearance(route.nodes_m, [u]).min() >= 20.0 - 1e-9
    # a second zone 10 m from the U's right wall: the U's right corners' nodes are within 0.5 c of it
    other = rect(410, 50, 500, 450)
    both = R.route_map([u, other], BOUNDS, 20.0)
    assert clearance(both.nodes_m, [u, other]).min() >= 10.0
    assert not np.any(np.all(np.isclose(both.nodes_m, [420.0, 80.0]), axis=1))


def test_node_edges_keep_half_the_clearance():
    zones = [rect(100, 100, 250, 300), rect(300, 150, 450, 500), u_shape(100, 350, 150, 200, 40, "down")]
    route = R.route_map(zones, BOUNDS, 20.0)
    i, j = np.nonzero(np.triu(route.visible))
    assert len(i) > 10
    for a, b in zip(route.nodes_m[i], route.nodes_m[j]):
        assert clearance(samples(a, b), zones).min() >= 10.0 * (1 - 1e-9)
    # and the pairs left out are the ones that come closer (or cross)
    k, l_ = np.nonzero(np.triu(~route.visible, 1))
    for a, b in zip(route.nodes_m[k], route.nodes_m[l_]):
        assert clearance(np.vstack([samples(a, b, 0.05), a, b]), zones).min() < 10.0 + 1e-6


@pytest.mark.parametrize("opening", ["up", "down"])
def test_a_u_shape_is_no_trap(opening):
    u = u_shape(150, 150, 300, 300, 50, opening)
    route = R.route_map([u], BOUNDS, 20.0)
    below, above = np.array([300.0, 60.0]), np.array([300.0, 540.0])
    pocket = np.array([300.0, 300.0])
    cases = [(below, above), (above, below), (pocket, below if opening == "up" else above),
             (pocket, above if opening == "up" else below)]
    for p, g in cases:
        poly = R.path(route, p, g)
        assert np.array_equal(poly[0], p) and np.array_equal(poly[-1], g)
        assert_valid(poly, [u], route)
        blocked = straight_blocked(p, g, [u])
        assert (len(poly) > 2) == blocked
        if blocked:
            assert not np.array_equal(R.next_point(route, p, g), g)


def test_overlapping_zones_are_routed_around_as_one():
    plus = [rect(200, 270, 400, 330), rect(270, 200, 330, 400)]
    route = R.route_map(plus, BOUNDS, 15.0)
    # the plus's 8 outer corners; the 4 inner (crossing) corners are inside the other bar
    assert len(route.nodes_m) == 8
    for p, g in [((300, 100), (300, 500)), ((100, 300), (500, 300)), ((220, 220), (380, 380))]:
        poly = R.path(route, p, g)
        assert len(poly) > 2
        assert_valid(poly, plus, route)


def test_an_agent_inside_a_zone_is_led_out_and_around():
    u = u_shape(150, 150, 300, 300, 50)                  # open upward, walls 50 m
    route = R.route_map([u], BOUNDS, 20.0)
    p = np.array([175.0, 300.0])                         # inside the left wall
    # out through the wall's side, then straight: the goal
    assert np.array_equal(R.next_point(route, p, [100.0, 300.0]), [100.0, 300.0])
    assert np.array_equal(R.next_point(route, p, [300.0, 300.0]), [300.0, 300.0])  # into the pocket
    # across the pocket and through the right wall: around instead
    g = np.array([560.0, 300.0])
    poly = R.path(route, p, g)
    assert len(poly) > 2
    assert_valid(poly, [u], route, start_inside=True)
    # a goal in the same zone with the line staying inside: straight
    assert np.array_equal(R.next_point(route, p, [175.0, 420.0]), [175.0, 420.0])


def test_touching_is_not_crossing_but_a_line_through_two_corners_is():
    square = rect(0, 0, 100, 100)
    route = R.route_map([square], (-300.0, 300.0, -300.0, 300.0), 10.0)
    # along an edge, through a lone corner, collinear with an edge far away: free
    for p, g in [((-50, 0), (150, 0)), ((0, -50), (0, 150)), ((-50, 50), (50, 150)), ((0, 150), (0, 250)),
                 ((-50, 100), (-10, 100))]:
        assert np.array_equal(R.next_point(route, p, g), g), (p, g)
    # corner to corner through the inside: blocked, though no edge is crossed properly
    for p, g in [((-50, -50), (150, 150)), ((-50, 150), (150, -50)), ((-100, -50), (200, 100))]:
        poly = R.path(route, p, g)
        assert len(poly) > 2, (p, g)
        assert_valid(poly, [square], route)


def test_same_inputs_give_bit_identical_outputs():
    zones = [u_shape(150, 150, 300, 300, 50), rect(480, 100, 560, 500)]
    a = R.route_map(zones, BOUNDS, 20.0)
    b = R.route_map([z.copy() for z in zones], BOUNDS, 20.0)
    for name in ("nodes_m", "visible", "distances_m", "predecessors", "node_corner_terms"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    rng = np.random.default_rng(3)
    for p, g in rng.uniform(0, 600, size=(50, 2, 2)):
        assert R.next_point(a, p, g).tobytes() == R.next_point(b, p, g).tobytes()
        assert R.path(a, p, g).tobytes() == R.path(b, p, g).tobytes()


def test_ties_go_to_the_lowest_node_index():
    route = R.route_map([rect(200, 200, 400, 400)], BOUNDS, 20.0)
    p, g = np.array([300.0, 100.0]), np.array([300.0, 500.0])  # left and right are equally long
    bottom = [i for i, n in enumerate(route.nodes_m) if n[1] < 300]
    assert len(bottom) == 2
    assert np.array_equal(R.next_point(route, p, g), route.nodes_m[min(bottom)])


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="zones_vertices_m\\[1\\]"):
        R.route_map([rect(0, 0, 10, 10), [(0, 0), (1, 1)]], BOUNDS, 5.0)
    with pytest.raises(ValueError, match="zones_vertices_m\\[0\\]"):
        R.route_map([[(0, 0), (1, 1), (2, 2)]], BOUNDS, 5.0)
    with pytest.raises(ValueError, match="clearance_m"):
        R.route_map([], BOUNDS, 0.0)
    with pytest.raises(ValueError, match="bounds_m"):
        R.route_map([], (0.0, 0.0, 0.0, 1.0), 5.0)
    route = R.route_map([], BOUNDS, 5.0)
    with pytest.raises(ValueError, match="goal_m"):
        R.next_point(route, [0.0, 0.0], [1.0, 2.0, 3.0])


def test_a_kinematic_follower_gets_out_of_a_u_and_reaches_the_goal():
    """Move a fixed distance toward next_point each step: out of the pocket, around, behind."""
    u = u_shape(150, 150, 300, 300, 50)     # open upward; the goal is below the bottom wall
    route = R.route_map([u], BOUNDS, 20.0)
    start, goal, step_m = np.array([300.0, 260.0]), np.array([300.0, 80.0]), 5.0
    planned = length(R.path(route, start, goal))
    limit = int(math.ceil(planned / step_m)) + 2
    pos, trail = start.copy(), [start.copy()]
    for _ in range(limit):
        target = R.next_point(route, pos, goal)
        d = np.hypot(*(target - pos))
        pos = target.copy() if d <= step_m else pos + step_m * (target - pos) / d
        trail.append(pos)
        if np.array_equal(pos, goal):
            break
    assert np.array_equal(pos, goal), f"not there after {limit} steps: {pos}"
    trail = np.array(trail)
    assert not inside_any(np.vstack([samples(a, b, 0.25) for a, b in zip(trail[:-1], trail[1:])]), [u]).any()
    # the plain waypoint follower would fly straight into the pocket's bottom
    assert straight_blocked(start, goal, [u])


# --------------------------------------------------------------------------- random zones


def zone_in_slot(rng, x0, y0, size):
    """A rectangle, a star-shaped (concave) polygon or a rotated U inside the square slot
    ``[x0, x0 + size] x [y0, y0 + size]`` with a margin of 2 C; either orientation."""
    m = 2 * C
    cx, cy = x0 + size / 2, y0 + size / 2
    kind = rng.choice(["rect", "star", "u"])
    if kind == "rect":
        a, b = rng.uniform(m, size / 2 - 10, size=2)
        w, h = rng.uniform(size / 2 + 10, size - m, size=2)
        z = rect(x0 + a, y0 + b, x0 + w, y0 + h)
    elif kind == "star":
        k = int(rng.integers(5, 10))
        radii = rng.uniform(0.45, 1.0, size=k) * (size / 2 - m)
        ang = (np.arange(k) + rng.uniform(-0.3, 0.3, size=k)) * 2 * math.pi / k + rng.uniform(0, 2 * math.pi)
        z = np.column_stack([cx + radii * np.cos(ang), cy + radii * np.sin(ang)])
    else:
        side = size - 2 * m
        u = u_shape(-side / 2, -side / 2, side, side * rng.uniform(0.7, 1.0), rng.uniform(15.0, side / 5))
        th = rng.uniform(0, 2 * math.pi)
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        z = u @ rot.T / math.sqrt(2) + [cx, cy]   # scaled so any rotation fits the slot
    return z[::-1].copy() if rng.random() < 0.5 else z


def scene(seed):
    """1-4 zones, one per quadrant of the region, and a start and goal at least 2 C from them."""
    rng = np.random.default_rng(seed)
    slots = rng.permutation(4)[:int(rng.integers(1, 5))]
    zones = [zone_in_slot(rng, 300.0 * (s % 2), 300.0 * (s // 2), 300.0) for s in slots]
    want_blocked = rng.random() < 0.75   # mostly a zone in the way
    pts, tries = [], 0
    while len(pts) < 2:
        q = rng.uniform(10.0, 590.0, size=2)
        tries += 1
        if clearance(q[None], zones)[0] < 2 * C:
            continue
        if pts and want_blocked and tries < 200 and not straight_blocked(pts[0], q, zones):
            continue
        pts.append(q)
    return zones, pts[0], pts[1]


SEEDS = st.integers(0, 2 ** 32 - 1)
SETTINGS = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(SEEDS)
def test_random_routes_enter_no_zone_and_free_lines_go_straight(seed):
    zones, p, g = scene(seed)
    route = R.route_map(zones, BOUNDS, C)
    poly = R.path(route, p, g)
    blocked = straight_blocked(p, g, zones)
    assert (len(poly) > 2) == blocked       # a route always exists here (wide gaps)
    assert np.array_equal(poly[0], p) and np.array_equal(poly[-1], g)
    assert_valid(poly, zones, route)
    assert np.array_equal(R.next_point(route, p, g), poly[1])


@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(SEEDS)
def test_random_routes_are_near_the_grid_shortest_path(seed):
    zones, p, g = scene(seed)
    route = R.route_map(zones, BOUNDS, C)
    mine = length(R.path(route, p, g))
    kept = grid_length(zones, p, g, C)       # keeping the clearance, as the route's nodes do
    # never much longer than the grid path keeping c (a miter point adds <= 0.43 c per corner) ...
    assert mine <= 1.1 * kept + 2 * GRID_H
    # ... and never shorter than the shortest path that only stays out of the zones
    touching = grid_length(zones, p, g, 0.0)
    assert mine >= touching / DIAGONAL_EXCESS - 2 * GRID_H


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(SEEDS)
def test_overlapping_random_zones_give_valid_routes_or_none_when_no_wide_way_exists(seed):
    rng = np.random.default_rng(seed)
    zones = [zone_in_slot(rng, *rng.uniform(0, 300, size=2), 300.0) for _ in range(int(rng.integers(2, 6)))]
    route = R.route_map(zones, BOUNDS, C)
    pts = [q for q in rng.uniform(10, 590, size=(40, 2)) if clearance(q[None], zones)[0] >= 2 * C][:2]
    if len(pts) < 2:
        return
    p, g = pts
    poly = R.path(route, p, g)
    if len(poly) > 2 or not straight_blocked(p, g, zones):
        assert_valid(poly, zones, route)
    else:  # no route: not even a corridor twice the clearance wide
        assert grid_length(zones, p, g, 2 * C - GRID_H) == math.inf


def test_route_lengths_are_within_a_few_percent_of_the_grid_on_average():
    rng = np.random.default_rng(9)
    zones = [u_shape(60, 60, 220, 220, 40), rect(350, 80, 520, 250),
             np.array([(100, 350), (250, 380), (200, 450), (260, 540), (90, 520), (140, 440)]),
             u_shape(340, 330, 200, 220, 35, "down")]
    route = R.route_map(zones, BOUNDS, C)
    ratios = []
    while len(ratios) < 8:
        p, g = rng.uniform(10, 590, size=(2, 2))
        if clearance(np.array([p, g]), zones).min() < 2 * C or not straight_blocked(p, g, zones):
            continue
        ratios.append(length(R.path(route, p, g)) / grid_length(zones, p, g, C))
    # an 8-connected grid path is 0-8 % longer than the shortest one
    assert 0.92 <= np.mean(ratios) <= 1.03, ratios
