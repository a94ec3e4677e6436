"""Unit and property tests of the safety layer (agent/control/safety.py), without the agent core.

The layer's claims, tested here against ``common.motion.step`` (the world's motion model):
braking segments only shrink under braking; the closest points and separating lines are
exact and the same for both agents of a pair; the input passes unchanged (the very object)
when nothing binds and never exceeds the input bound; a vehicle pushed at a zone never
enters it nor leaves the region; two or more vehicles with the layer on every side keep
``separation_m`` over the whole continuous arc of each step; the flags say when the input
changed.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, settings, strategies as st, given

from agent.control import safety
from agent.control.safety import PeerContingency, SafetyGeometry, filter_input
from common.grid import points_in_polygon, zone_clearance_m
from common.messages import SafetyFlags
from common.motion import MotionLimits, WallMode, step as motion_step

A_MPS2 = 5.0
DT_S = 1.0
BOUNDS_M = (-600.0, 600.0, -450.0, 450.0)
SUBSTEPS = np.linspace(0.0, DT_S, 17)      # times within a step at which the arc is checked
SLACK_M = 1e-3                             # rounding slack on separations (the brief's 1e-3 m)
SEEDS = st.integers(0, 2 ** 32 - 1)
FAST = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def limits(max_speed_mps: float = 30.0, walls: WallMode = WallMode.STOP) -> MotionLimits:
    return MotionLimits(max_speed_mps=max_speed_mps, max_accel_mps2=A_MPS2, walls=walls, bounds_m=BOUNDS_M)


def arc(state: np.ndarray, u: np.ndarray, ts: np.ndarray = SUBSTEPS) -> np.ndarray:
    """Positions ``p + v t + u t^2 / 2`` at times ``ts`` of one step, shape (len(ts), 2)."""
    return state[None, :2] + state[None, 2:4] * ts[:, None] + 0.5 * np.asarray(u)[None, :] * ts[:, None] ** 2


def braking_length_m(speed_mps: float) -> float:
    """``L(s) = s^2 / 2a + a dt^2 / 8`` (the module docstring's braking distance)."""
    return speed_mps ** 2 / (2.0 * A_MPS2) + A_MPS2 * DT_S ** 2 / 8.0


def point_segment_distance(p, a, b) -> float:
    """Plain-Python distance from point ``p`` to segment ``[a, b]`` (the brute-force reference)."""
    ax, ay, bx, by, px, py = float(a[0]), float(a[1]), float(b[0]), float(b[1]), float(p[0]), float(p[1])
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    t = 0.0 if den == 0.0 else min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / den))
    return math.hypot(ax + t * dx - px, ay + t * dy - py)


def check_flags(u_nominal: np.ndarray, res: safety.SafeInput) -> None:
    """Flags 0 exactly when the controller's own input object is returned."""
    if res.flags == 0:
        assert res.u_mps2 is u_nominal
    else:
        assert res.u_mps2 is not u_nominal
    assert np.all(np.isfinite(res.u_mps2)) and res.u_mps2.shape == (2,)


# --------------------------------------------------------------------------- zones


def rect(cx, cy, sx, sy) -> np.ndarray:
    return np.array([(cx - sx / 2, cy - sy / 2), (cx + sx / 2, cy - sy / 2), (cx + sx / 2, cy + sy / 2),
                     (cx - sx / 2, cy + sy / 2)])


def u_shape(cx, cy, size, wall, angle) -> np.ndarray:
    """A U of outer side ``size``, walls ``wall`` thick, opening towards ``angle + pi``."""
    h, w = size / 2, wall
    pts = np.array([(-h, -h), (h, -h), (h, h), (-h, h), (-h, h - w), (h - w, h - w), (h - w, -h + w), (-h, -h + w)])
    c, s = math.cos(angle), math.sin(angle)
    return pts @ np.array([[c, s], [-s, c]]) + (cx, cy)


def random_zone(rng: np.random.Generator, kind: str, center=(0.0, 0.0)) -> np.ndarray:
    """A zone of about 150-300 m: ``rect``, ``convex`` (corners on a circle), ``star`` or ``u``
    (both concave)."""
    cx, cy = center
    size = rng.uniform(150.0, 300.0)
    if kind == "rect":
        return rect(cx, cy, size, rng.uniform(0.5, 1.0) * size)
    if kind == "convex":
        ang = np.sort(rng.uniform(0.0, 2 * math.pi, int(rng.integers(3, 9))))
        if np.max(np.diff(np.concatenate([ang, [ang[0] + 2 * math.pi]]))) > 0.8 * math.pi:
            ang = np.linspace(0.0, 2 * math.pi, 6, endpoint=False) + ang[0]
        return np.stack([cx + size / 2 * np.cos(ang), cy + size / 2 * np.sin(ang)], axis=1)
    if kind == "star":
        n = int(rng.integers(4, 8))
        ang = np.arange(2 * n) * math.pi / n + rng.uniform(0, math.pi)
        r = np.where(np.arange(2 * n) % 2 == 0, size / 2, size / 2 * rng.uniform(0.35, 0.7))
        return np.stack([cx + r * np.cos(ang), cy + r * np.sin(ang)], axis=1)
    return u_shape(cx, cy, size, rng.uniform(0.2, 0.35) * size, rng.uniform(0, 2 * math.pi))


def inside_any(zones, pts: np.ndarray) -> np.ndarray:
    out = np.zeros(len(pts), dtype=bool)
    for z in zones:
        out |= points_in_polygon(pts[:, 0], pts[:, 1], z)
    return out


def clearance(zones, pts: np.ndarray) -> np.ndarray:
    """Signed distance of points to the nearest zone boundary (negative inside), shape (n,)."""
    if not zones:
        return np.full(len(pts), np.inf)
    return np.min([zone_clearance_m(pts[:, 0], pts[:, 1], z) for z in zones], axis=0)


def border_clearance(pts: np.ndarray) -> np.ndarray:
    x0, x1, y0, y1 = BOUNDS_M
    return np.minimum(np.minimum(pts[:, 0] - x0, x1 - pts[:, 0]), np.minimum(pts[:, 1] - y0, y1 - pts[:, 1]))


def segment_clear(zones, start: np.ndarray, end: np.ndarray, need_m: float) -> bool:
    """Whether ``[start, end]`` keeps ``need_m`` from every zone edge and the border, outside all zones."""
    pts = start + np.linspace(0.0, 1.0, 65)[:, None] * (end - start)
    if inside_any(zones, pts).any() or border_clearance(pts).min() < need_m:
        return False
    for z in zones:
        for a, b in zip(z, np.roll(z, -1, axis=0)):
            if min(point_segment_distance(start, a, b), point_segment_distance(end, a, b),
                   point_segment_distance(a, start, end), point_segment_distance(b, start, end)) < need_m:
                return False
    return True


# --------------------------------------------------------------------------- braking segments


def test_braking_segment_closed_form():
    # L(20) = 400 / 10 + 5 / 8 = 40.625 along v
    start, end = safety.braking_segment(np.array([3.0, -2.0, 20.0, 0.0]), A_MPS2, DT_S)
    np.testing.assert_array_equal(start, [3.0, -2.0])
    np.testing.assert_allclose(end, [3.0 + 40.625, -2.0], rtol=0, atol=1e-12)
    # at rest the segment is the point itself
    start, end = safety.braking_segment(np.array([1.0, 2.0, 0.0, 0.0]), A_MPS2, DT_S)
    np.testing.assert_array_equal(end, start)
    # full braking keeps the end fixed: p' + L(|v| - a dt) = p + |v| dt - a dt^2/2 + (|v| - a dt)^2/2a + a dt^2/8
    lim = limits(walls=WallMode.NONE)
    s = np.array([0.0, 0.0, 20.0, 0.0])
    nxt = motion_step(s, safety.braking_input(s, lim, DT_S), DT_S, lim)
    np.testing.assert_allclose(nxt, [17.5, 0.0, 15.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(safety.braking_segment(nxt, A_MPS2, DT_S)[1], [40.625, 0.0], atol=1e-12)
    # the last, partial step (|v| < a dt) stops on the segment: 3/2 <= 9/10 + 5/8
    s = np.array([0.0, 0.0, 3.0, 0.0])
    nxt = motion_step(s, safety.braking_input(s, lim, DT_S), DT_S, lim)
    np.testing.assert_allclose(nxt, [1.5, 0.0, 0.0, 0.0], atol=1e-12)
    assert 1.5 <= braking_length_m(3.0)


def test_a_subnormal_speed_brakes_along_its_direction_without_overflow():
    """|v| a few 1e-310 m/s: L / |v| would overflow to inf (and v * inf to NaN); the segment
    is then the rest length along v's direction, finite, with no floating-point warning."""
    import warnings

    states = np.array([[0.0, 0.0, 1e-310, 0.0], [2.0, 1.0, 5e-324, -5e-324], [0.0, 0.0, 3e-300, 4e-300]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, end = safety.braking_segment(states, A_MPS2, DT_S)
    rest_m = A_MPS2 * DT_S ** 2 / 8.0
    np.testing.assert_allclose(end, [[rest_m, 0.0], [2.0 + rest_m / np.sqrt(2), 1.0 - rest_m / np.sqrt(2)],
                                     [0.6 * rest_m, 0.8 * rest_m]], rtol=1e-12)


@settings(max_examples=300, **FAST)
@given(SEEDS)
def test_a_braking_step_keeps_the_new_segment_within_the_old_one(seed):
    rng = np.random.default_rng(seed)
    vmax = rng.uniform(5.0, 60.0)
    lim = limits(vmax, walls=WallMode.NONE)
    speed = vmax * rng.choice([0.0, rng.uniform(0, 0.2), rng.uniform(0, 1), 1.0])
    h = rng.uniform(0, 2 * math.pi)
    s = np.array([*rng.uniform(-500, 500, 2), speed * math.cos(h), speed * math.sin(h)])
    old0, old1 = safety.braking_segment(s, A_MPS2, DT_S)
    tol = 1e-9 * (1.0 + np.abs(s).max() + braking_length_m(vmax))
    for _ in range(int(math.ceil(vmax / (A_MPS2 * DT_S))) + 2):
        nxt = motion_step(s, safety.braking_input(s, lim, DT_S), DT_S, lim)
        new0, new1 = safety.braking_segment(nxt, A_MPS2, DT_S)
        assert point_segment_distance(new0, old0, old1) <= tol
        assert point_segment_distance(new1, old0, old1) <= tol
        # and the step's own arc (straight, braking along -v) lies on it too
        for q in arc(s, safety.braking_input(s, lim, DT_S)):
            assert point_segment_distance(q, old0, old1) <= tol
        s, old0, old1 = nxt, new0, new1
    assert np.hypot(*s[2:]) == 0.0


# --------------------------------------------------------------------------- closest points


def random_segment_pair(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Two segments, often degenerate: points, parallel, collinear overlapping, crossing, shared ends."""
    a0, a1, b0, b1 = (rng.uniform(-100, 100, 2) for _ in range(4))
    case = rng.integers(0, 8)
    if case == 0:
        a1 = a0.copy()
    elif case == 1:
        b1 = b0.copy()
    elif case == 2:
        a1, b1 = a0.copy(), b0.copy()
    elif case == 3:       # parallel
        b1 = b0 + (a1 - a0) * rng.uniform(-2, 2)
    elif case == 4:       # collinear, overlapping
        d = a1 - a0
        b0, b1 = a0 + d * rng.uniform(-1, 2), a0 + d * rng.uniform(-1, 2)
    elif case == 5:       # shared end
        b0 = a1.copy()
    elif case == 6:       # tiny segment
        a1 = a0 + rng.normal(size=2) * 1e-7
    return a0, a1, b0, b1


def brute_distance(a0, a1, b0, b1, n: int = 401) -> float:
    """Least distance over a dense sampling of both segments."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    pa, pb = a0 + t * (a1 - a0), b0 + t * (b1 - b0)
    d = pa[:, None, :] - pb[None, :, :]
    return float(np.hypot(d[..., 0], d[..., 1]).min())


def exact_distance(a0, a1, b0, b1) -> float:
    """End point to segment (four ways), zero when the segments cross."""
    d = min(point_segment_distance(a0, b0, b1), point_segment_distance(a1, b0, b1),
            point_segment_distance(b0, a0, a1), point_segment_distance(b1, a0, a1))

    def orient(o, p, q):
        return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])
    if orient(a0, a1, b0) * orient(a0, a1, b1) < 0 and orient(b0, b1, a0) * orient(b0, b1, a1) < 0:
        return 0.0
    return d


@settings(max_examples=250, **FAST)
@given(SEEDS)
def test_closest_points_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    a0, a1, b0, b1 = random_segment_pair(rng)
    ca, cb = safety.closest_points(a0, a1, b0, b1)
    got = float(np.hypot(*(cb - ca)))
    tol = 1e-9 * 400.0
    # each point lies on its own segment
    assert point_segment_distance(ca, a0, a1) <= tol and point_segment_distance(cb, b0, b1) <= tol
    # and their distance is the least: the exact reference and a dense sampling agree
    assert abs(got - exact_distance(a0, a1, b0, b1)) <= tol
    spacing = (np.hypot(*(a1 - a0)) + np.hypot(*(b1 - b0))) / 400
    assert got - tol <= brute_distance(a0, a1, b0, b1) <= got + spacing + tol
    # segment_distance is the same number
    assert abs(float(safety.segment_distance(a0, a1, b0, b1)) - got) <= tol


def test_closest_points_batched_rows_equal_single_calls():
    rng = np.random.default_rng(7)
    pairs = [random_segment_pair(rng) for _ in range(200)]
    a0, a1, b0, b1 = (np.array([p[i] for p in pairs]) for i in range(4))
    ca, cb = safety.closest_points(a0, a1, b0, b1)
    assert ca.shape == cb.shape == (200, 2)
    for i in range(200):
        one_a, one_b = safety.closest_points(a0[i], a1[i], b0[i], b1[i])
        np.testing.assert_array_equal(ca[i], one_a)
        np.testing.assert_array_equal(cb[i], one_b)
    # hand cases: two points; a point over a segment's middle; crossing segments
    ca, cb = safety.closest_points([0, 0], [0, 0], [3, 4], [3, 4])
    np.testing.assert_array_equal(ca, [0, 0]) and np.testing.assert_array_equal(cb, [3, 4])
    ca, cb = safety.closest_points([5, 2], [5, 2], [0, 0], [10, 0])
    np.testing.assert_allclose(cb, [5, 0], atol=1e-12)
    ca, cb = safety.closest_points([-1, -1], [1, 1], [-1, 1], [1, -1])
    np.testing.assert_allclose(ca, [0, 0], atol=1e-12) and np.testing.assert_allclose(cb, [0, 0], atol=1e-12)


# --------------------------------------------------------------------------- separating lines


IDS = ("uav_0", "uav_1", "uav_2", "uav_10", "uav_7", "a", "uav_3")


def random_state(rng, vmax=40.0, spread=300.0) -> np.ndarray:
    speed, h = rng.uniform(0, vmax) * rng.choice([0.0, 1.0, 1.0]), rng.uniform(0, 2 * math.pi)
    return np.array([*rng.uniform(-spread, spread, 2), speed * math.cos(h), speed * math.sin(h)])


@settings(max_examples=300, **FAST)
@given(SEEDS)
def test_separating_lines_are_the_same_for_both_agents_of_a_pair(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    ids = list(rng.choice(IDS, n, replace=False))
    states = [random_state(rng) for _ in range(n)]
    if rng.random() < 0.2:
        states[1] = states[0].copy()          # the same braking segment: touching
    segs = [safety.braking_segment(s, A_MPS2, DT_S) for s in states]
    lines = {}
    for i in range(n):
        others = [j for j in range(n) if j != i]
        rng.shuffle(others)
        starts, ends = np.array([segs[j][0] for j in others]), np.array([segs[j][1] for j in others])
        normals, offsets, gaps = safety.separating_lines(segs[i], starts, ends, ids[i], [ids[j] for j in others],
                                                         np.zeros(len(others)))
        for row, j in enumerate(others):
            lines[i, j] = normals[row], offsets[row], gaps[row]
    for i in range(n):
        for j in range(i + 1, n):
            (ni, oi, gi), (nj, oj, gj) = lines[i, j], lines[j, i]
            # one line, opposite normals, bit for bit, whatever the id order and the peers' order
            np.testing.assert_array_equal(ni, -nj)
            assert oi == -oj and gi == gj
            assert abs(np.hypot(*ni) - 1.0) <= 1e-12
            # apart, it separates the two segments, halfway across the gap (touching ones cannot be)
            gap = float(safety.segment_distance(*segs[i], *segs[j]))
            assert abs(gi - gap) <= 1e-9 * 1000
            if gap <= 1e-6:
                continue
            t = np.linspace(0, 1, 33)[:, None]
            on_i = segs[i][0] + t * (segs[i][1] - segs[i][0])
            on_j = segs[j][0] + t * (segs[j][1] - segs[j][0])
            tol = 1e-9 * 1000
            assert np.all(on_i @ ni <= oi - gi / 2 + tol)
            assert np.all(on_j @ ni >= oi + gi / 2 - tol)


def test_a_grown_peer_moves_the_line_towards_us_by_half_the_growth():
    own = safety.braking_segment(np.array([0.0, 0.0, 0.0, 0.0]), A_MPS2, DT_S)
    peer = np.array([[100.0, 0.0]])
    n, off, gap = safety.separating_lines(own, peer, peer, "uav_0", ["uav_1"], np.array([0.0]))
    np.testing.assert_allclose(n, [[1.0, 0.0]]) and np.testing.assert_allclose(off, [50.0]) and gap[0] == 100.0
    n, off, gap = safety.separating_lines(own, peer, peer, "uav_0", ["uav_1"], np.array([40.0]))
    np.testing.assert_allclose(off, [30.0]) and np.testing.assert_allclose(gap, [60.0])


# --------------------------------------------------------------------------- filter_input


def test_the_very_input_passes_when_nothing_binds():
    lim = limits(30.0)
    open_space = safety.geometry([], BOUNDS_M)
    u = np.array([3.0, -4.0])
    state = np.array([0.0, 0.0, 10.0, 5.0])
    # nothing near (the fast path)
    res = filter_input(u, state, "uav_0", [], open_space, lim, DT_S, 30.0)
    assert res.u_mps2 is u and res.flags == 0 and not res.changed
    # a peer far away (its line does not bind)
    far = [PeerContingency("uav_1", np.array([400.0, 0.0, -10.0, 0.0]))]
    res = filter_input(u, state, "uav_0", far, open_space, lim, DT_S, 30.0)
    assert res.u_mps2 is u and res.flags == 0
    # inside a concave zone's bounding box, clear of its edges (the array path)
    geom = safety.geometry([u_shape(0.0, 0.0, 400.0, 60.0, 0.0)], BOUNDS_M)
    res = filter_input(u, state, "uav_0", far, geom, lim, DT_S, 30.0)
    assert res.u_mps2 is u and res.flags == 0
    # a hold with the vehicle at rest and the controller asking for nothing changes nothing
    zero = np.zeros(2)
    res = filter_input(zero, np.zeros(4), "uav_0", [], open_space, lim, DT_S, 30.0, hold=True)
    assert res.u_mps2 is zero and res.flags == 0
    # but a hold in motion brakes, flagged
    res = filter_input(u, state, "uav_0", [], open_space, lim, DT_S, 30.0, hold=True)
    np.testing.assert_allclose(res.u_mps2, safety.braking_input(state, lim, DT_S))
    assert res.flags & SafetyFlags.SEPARATION


@settings(max_examples=300, **FAST)
@given(SEEDS)
def test_the_input_never_exceeds_the_bound_and_flags_say_when_it_changed(seed):
    """Any state (also inside zones, beyond the border, overlapping peers, holding)."""
    rng = np.random.default_rng(seed)
    vmax = rng.uniform(10.0, 50.0)
    lim = limits(vmax)
    zones = [random_zone(rng, kind, rng.uniform(-350, 350, 2))
             for kind in rng.choice(["rect", "convex", "star", "u"], int(rng.integers(0, 3)))]
    geom = safety.geometry(zones, BOUNDS_M)
    state = random_state(rng, vmax, spread=620.0)
    peers = [PeerContingency(str(pid), random_state(rng, vmax), float(rng.choice([0.0, rng.uniform(0, 200)])))
             for pid in rng.choice(IDS[1:], int(rng.integers(0, 4)), replace=False)]
    h, r = rng.uniform(0, 2 * math.pi), A_MPS2 * rng.choice([0.0, rng.uniform(0, 1), 1.0])
    u = np.array([r * math.cos(h), r * math.sin(h)])
    res = filter_input(u, state, "uav_0", peers, geom, lim, DT_S, float(rng.uniform(10, 80)),
                       hold=bool(rng.random() < 0.1))
    assert np.hypot(*res.u_mps2) <= A_MPS2 * (1 + 1e-12)
    check_flags(u, res)
    if res.flags and not np.array_equal(res.u_mps2, u):
        assert res.flags & (SafetyFlags.ZONE | SafetyFlags.SEPARATION | SafetyFlags.ESCAPE | SafetyFlags.RELAXED)


def admissible_start(rng, zones, vmax: float, lim: MotionLimits, aim_at: np.ndarray) -> np.ndarray | None:
    """A state outside the zones whose braking segment keeps the margin: the layer's invariant set."""
    margin = safety.margin_m(lim, DT_S)
    for _ in range(200):
        p = rng.uniform([BOUNDS_M[0] + 10, BOUNDS_M[2] + 10], [BOUNDS_M[1] - 10, BOUNDS_M[3] - 10])
        speed = rng.uniform(0.0, vmax)
        d = aim_at - p
        h = math.atan2(d[1], d[0]) + rng.uniform(-0.5, 0.5)
        s = np.array([p[0], p[1], speed * math.cos(h), speed * math.sin(h)])
        start, end = safety.braking_segment(s, A_MPS2, DT_S)
        if segment_clear(zones, start, end, margin + 1e-3):
            return s
    return None


def point_inside(rng, zone: np.ndarray) -> np.ndarray:
    lo, hi = zone.min(0), zone.max(0)
    while True:
        q = rng.uniform(lo, hi)
        if points_in_polygon(q[:1], q[1:], zone)[0]:
            return q


@settings(max_examples=24, **FAST)
@given(SEEDS, st.sampled_from(["rect", "convex", "star", "u"]))
def test_a_vehicle_pushed_into_a_zone_never_enters_it_nor_leaves_the_region(seed, kind):
    """Nominal input: full acceleration at a point inside the zone (or, a third of the runs, at
    the border), 45 steps, from a random state of the invariant set. Checked on the arcs: at
    least ``ZONE_MARGIN_M`` from every zone edge and inside the region."""
    rng = np.random.default_rng(seed)
    vmax = rng.uniform(15.0, 50.0)
    lim = limits(vmax)
    zones = [random_zone(rng, kind, rng.uniform(-200, 200, 2))]
    if rng.random() < 0.5:
        zones.append(random_zone(rng, str(rng.choice(["rect", "convex", "star", "u"])), rng.uniform(-400, 400, 2)))
    geom = safety.geometry(zones, BOUNDS_M)
    goal = point_inside(rng, zones[0])
    to_border = rng.random() < 1 / 3
    if to_border:
        goal = np.array([rng.choice([-1e4, 1e4]), rng.uniform(-1e4, 1e4)])
    s = admissible_start(rng, zones, vmax, lim, goal)
    if s is None:
        return
    least_zone = least_border = np.inf
    changed = 0
    for _ in range(45):
        d = goal - s[:2]
        u = d * (A_MPS2 / np.hypot(*d)) if np.hypot(*d) > 0 else np.zeros(2)
        res = filter_input(u, s, "uav_0", [], geom, lim, DT_S, 30.0)
        check_flags(u, res)
        assert not res.flags & (SafetyFlags.ESCAPE | SafetyFlags.RELAXED)
        if res.flags:
            changed += 1
            assert res.flags & SafetyFlags.ZONE
        pts = arc(s, res.u_mps2)
        assert not inside_any(zones, pts).any()
        least_zone = min(least_zone, float(clearance(zones, pts).min()))
        least_border = min(least_border, float(border_clearance(pts).min()))
        nxt = motion_step(s, res.u_mps2, DT_S, lim)
        np.testing.assert_allclose(nxt[:2], pts[-1], atol=1e-9)
        s = nxt
    assert least_zone >= safety.ZONE_MARGIN_M - 1e-6
    assert least_border >= safety.ZONE_MARGIN_M - 1e-6


# --------------------------------------------------------------------------- pairs and groups


def lockstep(states: dict, goals_of, steps: int, separation_m: float, lim: MotionLimits,
             geom: SafetyGeometry | None = None) -> tuple[float, int]:
    """Every vehicle runs the layer with every peer's exact state (a lossless lockstep);
    returns the least distance between two vehicles over the sampled arcs and how many
    agent-steps the layer changed."""
    geom = geom or safety.geometry([], BOUNDS_M)
    least, changed = np.inf, 0
    ids = sorted(states)
    for k in range(steps):
        inputs = {}
        for i in ids:
            peers = [PeerContingency(j, states[j]) for j in ids if j != i]
            u = goals_of(i, k, states)
            res = filter_input(u, states[i], i, peers, geom, lim, DT_S, separation_m)
            check_flags(u, res)
            assert not res.flags & SafetyFlags.RELAXED
            if res.flags:
                changed += 1
                assert res.flags & SafetyFlags.SEPARATION or res.flags & SafetyFlags.ZONE
            inputs[i] = res.u_mps2
        arcs = np.stack([arc(states[i], inputs[i]) for i in ids])           # (n, t, 2)
        d = np.hypot(*(arcs[:, None] - arcs[None, :]).transpose(3, 0, 1, 2))
        d[np.arange(len(ids)), np.arange(len(ids))] = np.inf
        least = min(least, float(d.min()))
        states = {i: motion_step(states[i], inputs[i], DT_S, lim) for i in ids}
    return least, changed


def towards(point, scale=A_MPS2):
    d = np.asarray(point, dtype=float)
    n = np.hypot(*d)
    return d * (scale / n) if n > 0 else np.zeros(2)


@settings(max_examples=40, **FAST)
@given(SEEDS, st.booleans())
def test_head_on_and_crossing_pairs_keep_the_separation(seed, crossing):
    rng = np.random.default_rng(seed)
    vmax = rng.uniform(15.0, 50.0)
    lim = limits(vmax, walls=WallMode.NONE)
    d = rng.uniform(20.0, 100.0)
    sa, sb = rng.uniform(0, vmax), rng.uniform(0, vmax)
    ids = list(rng.choice(IDS, 2, replace=False))
    if crossing:
        h = rng.uniform(0.5, math.pi - 0.5)
        # braking segments on two rays at angle h, ends at least d / (2 sin(h/2)) from the crossing: d apart
        ra = braking_length_m(sa) + d / (2 * math.sin(h / 2)) + rng.uniform(1, 200)
        rb = braking_length_m(sb) + d / (2 * math.sin(h / 2)) + rng.uniform(1, 200)
        dir_b = np.array([math.cos(h), math.sin(h)])
        states = {ids[0]: np.array([-ra, 0.0, sa, 0.0]), ids[1]: np.array([*(-rb * dir_b), *(sb * dir_b)])}
        goals = {ids[0]: np.array([400.0, 0.0]), ids[1]: 400.0 * dir_b}
    else:
        gap = braking_length_m(sa) + braking_length_m(sb) + d + rng.uniform(1, 300)
        off = rng.uniform(-d, d)
        states = {ids[0]: np.array([-gap / 2, 0.0, sa, 0.0]), ids[1]: np.array([gap / 2, off, -sb, 0.0])}
        goals = {ids[0]: np.array([500.0, off]), ids[1]: np.array([-500.0, 0.0])}
    segs = [safety.braking_segment(states[i], A_MPS2, DT_S) for i in ids]
    assert float(safety.segment_distance(*segs[0], *segs[1])) >= d       # a start of the invariant set
    least, changed = lockstep(states, lambda i, k, st_: towards(goals[i] - st_[i][:2]), 70, d, lim)
    assert least >= d - SLACK_M
    assert crossing or changed > 0      # head-on paths pass within d of each other: the layer acts


@settings(max_examples=15, **FAST)
@given(SEEDS)
def test_a_group_pushed_to_one_point_keeps_the_separation(seed):
    """3-8 vehicles, each with full acceleration at the same point (a rendezvous, the worst case)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 9))
    vmax = rng.uniform(15.0, 50.0)
    lim = limits(vmax, walls=WallMode.NONE)
    d = rng.uniform(20.0, 80.0)
    ang = np.sort(rng.uniform(0, 2 * math.pi, n))
    r = rng.uniform(200, 400, n)
    states = {f"uav_{i}": np.array([r[i] * math.cos(ang[i]), r[i] * math.sin(ang[i]), 0.0, 0.0]) for i in range(n)}
    pos = np.array([s[:2] for s in states.values()])
    gaps = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1)) + np.eye(n) * 1e9
    if gaps.min() < d:
        return
    centre = rng.uniform(-50, 50, 2)
    least, changed = lockstep(states, lambda i, k, st_: towards(centre - st_[i][:2]), 60, d, lim)
    assert least >= d - SLACK_M
    assert changed > 0
