"""The safety layer in closed loop: agent.core and world.core stepped in one process (no
processes, no Zenoh) over many random small scenarios.

Every check is on the continuous arc of each step, ``p + v t + u t^2 / 2`` sampled at
``SUBSTEPS`` (the world's motion model is exact per step: the arc ends at the next truth),
not only at the step's samples.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from agent.control import safety
from agent.core import cmd_of, core_step, new_core, peer_contingencies, share_of, with_recovered_map
from common.config import parse_scenario
from common.grid import points_in_polygon, zone_clearance_m
from common.messages import Header, SafetyFlags
from common.motion import MotionLimits, WallMode, step as motion_step
from world import core as world_core

REGION_SIZE_M = (1200.0, 900.0)
GRID = (40, 30)
SUBSTEPS = np.linspace(0.0, 1.0, 9)       # fractions of dt at which arcs are checked
SLACK_M = 1e-3
EXIT_TOL_M = 1e-6              # exit point to the nearest boundary point
SEEDS = st.integers(0, 2 ** 32 - 1)
FAST = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- scenarios


def scenario(zones: list, count: int, *, seed: int = 1, separation_m: float = 30.0, starts=None,
             allow_start_in_zone: bool = False, targets: int = 0, dt_s: float = 1.0,
             size_m=REGION_SIZE_M, grid=GRID, max_speed_mps=(30.0, 40.0, 50.0)):
    """A small scenario: region centred at the origin, zones as the file writes them."""
    agents = {"count": count, "max_speed_mps": list(max_speed_mps), "max_accel_mps2": 5.0}
    if starts is not None:
        agents.update(start="list", start_positions_m=[list(map(float, p)) for p in starts],
                      allow_start_in_zone=allow_start_in_zone)
    return parse_scenario({
        "run": {"seed": seed, "steps": 1000, "dt_s": dt_s},
        "regions": [{"name": "main", "center_m": [0.0, 0.0], "size_m": list(size_m), "grid": list(grid)}],
        "no_fly_zones": zones, "agents": agents, "safety": {"separation_m": separation_m},
        "targets": {"count": targets}})


def u_shape(cx, cy, size, wall, angle) -> list:
    """A U of outer side ``size``, walls ``wall`` thick, its opening towards ``angle + pi``."""
    h, w = size / 2, wall
    pts = np.array([(-h, -h), (h, -h), (h, h), (-h, h), (-h, h - w), (h - w, h - w), (h - w, -h + w), (-h, -h + w)])
    c, s = math.cos(angle), math.sin(angle)
    return (pts @ np.array([[c, s], [-s, c]]) + (cx, cy)).tolist()


def random_zone(rng: np.random.Generator, kind: str) -> dict:
    """A zone table of 120-280 m: a rect, a convex polygon, a star or a U (both concave)."""
    cx, cy = rng.uniform(-380, 380), rng.uniform(-260, 260)
    size = rng.uniform(120.0, 280.0)
    if kind == "rect":
        return {"kind": "rect", "center_m": [cx, cy], "size_m": [size, rng.uniform(0.4, 1.0) * size]}
    if kind == "convex":
        ang = np.linspace(0.0, 2 * math.pi, int(rng.integers(3, 8)), endpoint=False) + rng.uniform(0, math.pi)
        ang = ang + rng.uniform(-0.2, 0.2, len(ang))
        return {"kind": "polygon", "vertices_m": np.stack([cx + size / 2 * np.cos(ang),
                                                           cy + size / 2 * np.sin(ang)], 1).tolist()}
    if kind == "star":
        n = int(rng.integers(4, 7))
        ang = np.arange(2 * n) * math.pi / n + rng.uniform(0, math.pi)
        r = np.where(np.arange(2 * n) % 2 == 0, size / 2, size / 2 * rng.uniform(0.35, 0.7))
        return {"kind": "polygon", "vertices_m": np.stack([cx + r * np.cos(ang), cy + r * np.sin(ang)], 1).tolist()}
    return {"kind": "polygon", "vertices_m": u_shape(cx, cy, size, rng.uniform(0.2, 0.35) * size,
                                                     rng.uniform(0, 2 * math.pi))}


def cluster_starts(rng: np.random.Generator, sc, count: int, spacing_m: float):
    """``count`` starts on a small lattice of ``spacing_m`` (agents start crowded), each at least
    ``separation_m`` from every zone and the border; None when the lattice finds no room."""
    x0, x1, y0, y1 = sc.region().to_grid().bounds_m
    d = sc.safety.separation_m
    for _ in range(50):
        c = rng.uniform([x0 + 2 * d, y0 + 2 * d], [x1 - 2 * d, y1 - 2 * d])
        side = int(math.ceil(math.sqrt(count)))
        pts = np.array([c + spacing_m * np.array([i % side, i // side]) for i in range(count)])
        inside = (pts[:, 0] > x0 + d) & (pts[:, 0] < x1 - d) & (pts[:, 1] > y0 + d) & (pts[:, 1] < y1 - d)
        clear = np.all([zone_clearance_m(pts[:, 0], pts[:, 1], np.asarray(z.vertices_m)) >= d
                        for z in sc.no_fly_zones], axis=0) if sc.no_fly_zones else True
        if np.all(inside & clear):
            return pts
    return None


def random_scenario(seed: int):
    """4-8 agents, 1-3 zones of random kinds, random separation; a third of the runs start crowded."""
    rng = np.random.default_rng(seed)
    zones = [random_zone(rng, k) for k in rng.choice(["rect", "convex", "star", "u"], int(rng.integers(1, 4)))]
    count = int(rng.integers(4, 9))
    d = float(rng.uniform(30.0, 80.0))
    sc = scenario(zones, count, seed=seed, separation_m=d, targets=int(rng.integers(0, 2)))
    if rng.random() < 1 / 3:
        starts = cluster_starts(rng, sc, count, d * rng.uniform(1.0, 1.3))
        if starts is not None:
            sc = scenario(zones, count, seed=seed, separation_m=d, starts=starts, targets=sc.targets.count)
    return sc


# --------------------------------------------------------------------------- the loop


def fly(sc, steps: int, drop=lambda sender, receiver, step: False, make_core=new_core, cores=None):
    """Lockstep in one process, as tests/test_core_loop.py's ``team_run`` but with the agents'
    cores given (``make_core(agent_id, scenario)`` or ``cores``): every agent gets its peers'
    shares of ``k - 1`` unless ``drop(sender, receiver, k - 1)``.

    Yields ``k, states, cores_before, cores, outs``: the truth states of step ``k`` (4,), the
    cores before and after their step ``k`` and their outputs.
    """
    ids = sc.agent_ids()
    streams = world_core.world_streams(sc)
    world = world_core.new_world(sc, streams.init)
    cores = dict(cores) if cores is not None else {a: make_core(a, sc) for a in ids}
    shares = {}
    for k in range(steps):
        world, senses = world_core.sense(world, ids, streams.cameras, streams.proximity)
        before, outs = dict(cores), {}
        for a in ids:
            got = [s for b, s in sorted(shares.items()) if b != a and not drop(b, a, k - 1)]
            cores[a], outs[a] = core_step(cores[a], senses[a], got)
        states = {a: world.truth.agents[a].copy() for a in ids}
        shares = {a: share_of(o, Header(a, k, k * sc.dt_s), states[a]) for a, o in outs.items()}
        yield k, states, before, cores, outs
        world, _ = world_core.receive_cmds(world, [(a, cmd_of(o, Header(a, k, k * sc.dt_s))) for a, o in outs.items()])
        world, _ = world_core.advance(world, ids, streams.truth)
        for a in ids:
            # the world moved along the arc the checks sample: it ends at the next truth
            np.testing.assert_allclose(world.truth.agents[a][:2], arc(states[a], outs[a].u_mps2, sc.dt_s)[-1],
                                       rtol=0, atol=1e-9)


def arc(state: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """``p + v t + u t^2 / 2`` at ``t = SUBSTEPS dt``, shape (len(SUBSTEPS), 2)."""
    t = SUBSTEPS[:, None] * dt_s
    return state[None, :2] + state[None, 2:4] * t + 0.5 * np.asarray(u)[None, :] * t * t


def check_flags(out) -> None:
    """``safety_flags == 0`` means the controller's input object itself was commanded."""
    if out.safety_flags == 0:
        assert out.u_mps2 is out.u_nominal_mps2
    assert np.hypot(*out.u_mps2) <= 5.0 * (1 + 1e-12)


class Watch:
    """Everything the properties need from a run: per step, the arcs of all agents."""

    def __init__(self, sc):
        self.sc = sc
        self.zones = [np.asarray(z.vertices_m, dtype=float) for z in sc.no_fly_zones]
        self.bounds = sc.region().to_grid().bounds_m
        self.min_separation_m = np.inf
        self.min_zone_clearance_m = np.inf
        self.min_border_clearance_m = np.inf
        self.steps_inside = 0
        self.flagged = {f: 0 for f in SafetyFlags if f}

    def step(self, states: dict, outs: dict) -> np.ndarray:
        ids = sorted(states)
        arcs = np.stack([arc(states[a], outs[a].u_mps2, self.sc.dt_s) for a in ids])     # (n, t, 2)
        for a in ids:
            check_flags(outs[a])
            for f in self.flagged:
                self.flagged[f] += bool(outs[a].safety_flags & f)
        pts = arcs.reshape(-1, 2)
        for z in self.zones:
            self.steps_inside += int(points_in_polygon(pts[:, 0], pts[:, 1], z).reshape(arcs.shape[:2]).any(1).sum())
            self.min_zone_clearance_m = min(self.min_zone_clearance_m,
                                            float(zone_clearance_m(pts[:, 0], pts[:, 1], z).min()))
        x0, x1, y0, y1 = self.bounds
        self.min_border_clearance_m = min(self.min_border_clearance_m, float(np.min(
            [pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]])))
        if len(ids) > 1:
            d = np.hypot(*(arcs[:, None] - arcs[None, :]).transpose(3, 0, 1, 2))
            d[np.arange(len(ids)), np.arange(len(ids))] = np.inf
            self.min_separation_m = min(self.min_separation_m, float(d.min()))
        return arcs


# --------------------------------------------------------------------------- properties


@settings(max_examples=12, **FAST)
@given(SEEDS)
def test_random_teams_never_enter_a_zone_nor_leave_the_region_nor_come_closer_than_the_separation(seed):
    """Measured over 60 such scenarios (seeds 0-59, 45 steps): no agent-step inside a zone, least
    separation 1.007 d, least zone clearance on the arcs 1.51 m (the layer keeps
    ``ZONE_MARGIN_M`` = 1 m beyond the arc's bulge), no relaxed step. Random starts may lie
    closer to the border than the layer's margin (the world keeps none there): such an
    agent escapes inwards, so the border bound is the smaller of the two."""
    sc = random_scenario(seed)
    watch = Watch(sc)
    for k, states, _, _, outs in fly(sc, 45):
        if k == 0:
            x0, x1, y0, y1 = watch.bounds
            start_border_m = min(min(s[0] - x0, x1 - s[0], s[1] - y0, y1 - s[1]) for s in states.values())
        watch.step(states, outs)
    assert watch.steps_inside == 0
    assert watch.min_zone_clearance_m >= safety.ZONE_MARGIN_M - 1e-6
    assert watch.min_border_clearance_m >= min(safety.ZONE_MARGIN_M, start_border_m) - 1e-6
    assert watch.min_separation_m >= sc.safety.separation_m - SLACK_M


# --------------------------------------------------------------------------- a start inside a zone


def steps_to_leave(distance_m: float, accel_mps2: float, max_speed_mps: float, dt_s: float) -> int:
    """Steps a vehicle at rest needs, at full acceleration straight out, to be ``distance_m`` away:
    the least ``k`` with ``s_k >= distance_m``, in closed form.

    Per step ``s_{j+1} = s_j + v_j dt + a dt^2 / 2`` and ``v_{j+1} = min(v_max, v_j + a dt)``
    (eq. 3.10, then the speed bound), so ``s_k = a dt^2 k^2 / 2`` while ``(k - 1) a dt <= v_max``,
    i.e. up to ``m + 1`` with ``m = floor(v_max / (a dt))``, and ``(v_max dt + a dt^2 / 2)`` more
    per step after that.
    """
    m = math.floor(max_speed_mps / (accel_mps2 * dt_s))
    s_m1 = accel_mps2 * dt_s ** 2 * (m + 1) ** 2 / 2
    if distance_m <= s_m1:
        return math.ceil(math.sqrt(2 * distance_m / accel_mps2) / dt_s - 1e-12)
    return m + 1 + math.ceil((distance_m - s_m1) / (max_speed_mps * dt_s + accel_mps2 * dt_s ** 2 / 2) - 1e-12)


def test_steps_to_leave_matches_the_motion_model():
    for vmax, dist in [(30.0, 1.0), (30.0, 2.5), (30.0, 90.0), (30.0, 91.0), (30.0, 200.0), (12.0, 77.0)]:
        lim = MotionLimits(vmax, 5.0, WallMode.NONE, (-1e4, 1e4, -1e4, 1e4))
        s, k = np.zeros(4), 0
        while s[0] < dist:
            s, k = motion_step(s, np.array([5.0, 0.0]), 1.0, lim), k + 1
        assert steps_to_leave(dist, 5.0, vmax, 1.0) == k, (vmax, dist)


def nearest_boundary_point(p: np.ndarray, zone: np.ndarray) -> np.ndarray:
    a, b = zone, np.roll(zone, -1, axis=0)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / (ab * ab).sum(1), 0.0, 1.0)
    foot = a + t[:, None] * ab
    return foot[int(np.argmin(np.hypot(*(foot - p).T)))]


def exit_point(state: np.ndarray, u: np.ndarray, dt_s: float, zone: np.ndarray) -> np.ndarray:
    """Where the arc of one step leaves ``zone`` (bisection on the arc's time), shape (2,)."""
    lo, hi = 0.0, dt_s

    def at(t):
        return state[:2] + state[2:] * t + 0.5 * u * t * t
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        q = at(mid)
        if points_in_polygon(q[:1], q[1:], zone)[0]:
            lo = mid
        else:
            hi = mid
    return at(hi)


def start_in_zone_case(seed: int, count: int):
    """A zone near the centre (rect, convex, star or U) and ``uav_0`` started inside it; the
    other agents, if any, far from it."""
    rng = np.random.default_rng(seed)
    kind = ["rect", "convex", "star", "u"][seed % 4]
    table = random_zone(rng, kind)
    table = {**table, **({"center_m": [rng.uniform(-150, 150), rng.uniform(-100, 100)]} if kind == "rect" else {})}
    probe = scenario([table], 1, starts=[(-550.0, -400.0)])
    zone = np.asarray(probe.no_fly_zones[0].vertices_m, dtype=float)
    if kind != "rect":
        zone = zone - zone.mean(0) + rng.uniform([-150, -100], [150, 100])
        table = {"kind": "polygon", "vertices_m": zone.tolist()}
    lo, hi = zone.min(0), zone.max(0)
    while True:
        p = rng.uniform(lo, hi)
        if points_in_polygon(p[:1], p[1:], zone)[0] and zone_clearance_m(p[:1], p[1:], zone)[0] < -0.5:
            break
    others = [(-560.0 + 70.0 * i, -420.0) for i in range(count - 1)]
    sc = scenario([table], count, seed=seed, starts=[tuple(p), *others], allow_start_in_zone=True)
    return sc, zone, p


def leave_zone_run(sc, zone, steps: int = 40):
    """Fly; returns the steps at whose sample ``uav_0`` is inside, the exit point, the steps after
    it whose arc meets the zone, and the flags of the steps inside."""
    inside_steps, after, flags, exit_at = [], 0, [], None
    watch = Watch(sc)
    for k, states, _, _, outs in fly(sc, steps):
        watch.step(states, outs)
        s, o = states["uav_0"], outs["uav_0"]
        pts = arc(s, o.u_mps2, sc.dt_s)
        inside = points_in_polygon(pts[:, 0], pts[:, 1], zone)
        if inside[0]:
            inside_steps.append(k)
            flags.append(o.safety_flags)
            if not inside[-1]:
                exit_at = exit_point(s, o.u_mps2, sc.dt_s, zone)
        elif exit_at is not None:
            after += int(inside.any())
    return inside_steps, exit_at, after, flags, watch


@settings(max_examples=16, **FAST)
@given(st.integers(0, 10 ** 6))
def test_an_agent_started_in_a_zone_leaves_it_the_shortest_way_and_never_reenters(seed):
    """One agent at rest in a zone: the layer accelerates fully towards the nearest boundary
    point, so the exit point is that point (within ``EXIT_TOL_M``) and the steps at which it is
    inside are those of full acceleration over that distance; afterwards it never re-enters."""
    sc, zone, p = start_in_zone_case(seed, 1)
    inside_steps, exit_at, after, flags, watch = leave_zone_run(sc, zone)
    foot = nearest_boundary_point(p, zone)
    need = steps_to_leave(float(np.hypot(*(foot - p))), 5.0, sc.agents.speed_of(0), sc.dt_s)
    assert exit_at is not None
    assert inside_steps == list(range(len(inside_steps))) and len(inside_steps) <= need
    assert np.hypot(*(exit_at - foot)) <= EXIT_TOL_M
    assert after == 0
    assert all(f & SafetyFlags.ESCAPE for f in flags)


def test_in_a_team_an_agent_started_in_a_zone_also_leaves_it_the_shortest_way():
    sc, zone, p = start_in_zone_case(3, 2)
    inside_steps, exit_at, after, flags, watch = leave_zone_run(sc, zone)
    foot = nearest_boundary_point(p, zone)
    assert np.hypot(*(exit_at - foot)) <= EXIT_TOL_M and after == 0
    assert watch.min_separation_m >= sc.safety.separation_m - SLACK_M
    assert len(inside_steps) <= steps_to_leave(float(np.hypot(*(foot - p))), 5.0, sc.agents.speed_of(0), sc.dt_s)


# --------------------------------------------------------------------------- open space: the thesis's controller


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_where_nothing_binds_the_commanded_input_is_the_controllers_bit_for_bit(seed):
    """One agent, no zone, a region so large that no braking segment comes near the border:
    every step commands ``agent.control.controller.plan``'s input itself, the same bits as a core
    without the layer (``safety=None``), and the two runs fly the same trajectory."""
    sc = scenario([], 1, seed=seed, starts=[(0.0, 0.0)], targets=1, size_m=(6000.0, 4500.0))
    x0, x1, y0, y1 = sc.region().to_grid().bounds_m
    on = fly(sc, 50)
    off = fly(sc, 50, make_core=lambda a, s: dataclasses.replace(new_core(a, s), safety=None))
    for (k, s_on, _, _, o_on), (_, s_off, _, _, o_off) in zip(on, off):
        a, b = o_on["uav_0"], o_off["uav_0"]
        np.testing.assert_array_equal(s_on["uav_0"], s_off["uav_0"])
        assert a.safety_flags == 0 and a.u_mps2 is a.u_nominal_mps2
        assert a.u_mps2.tobytes() == b.u_mps2.tobytes() == b.u_nominal_mps2.tobytes()
        # the premise: the braking segment stays far from the border (so nothing could bind)
        start, end = safety.braking_segment(s_on["uav_0"], 5.0, sc.dt_s)
        for q in (start, end):
            assert min(q[0] - x0, x1 - q[0], q[1] - y0, y1 - q[1]) > 100.0


# --------------------------------------------------------------------------- loss


def lossy(seed: int, loss: float = 0.5):
    """``drop(sender, receiver, step)``: each share lost per directed link with probability
    ``loss``, drawn once per (link, step) from a seeded Generator."""
    rng = np.random.default_rng([seed, 50])
    drawn: dict = {}

    def drop(sender, receiver, step):
        key = (sender, receiver, step)
        if key not in drawn:
            drawn[key] = bool(rng.random() < loss)
        return drawn[key]
    return drop


def line_excess(core, state: np.ndarray, u: np.ndarray, k: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Against each line the layer used at step ``k`` (rebuilt from the core's peer records):
    how far past ``offset - d/2`` the step's polyline (sampled arc, then the next braking
    segment) went, and how far full braking's went; each shape (P,)."""
    pcs = peer_contingencies(core, core.peers, k)
    own = safety.braking_segment(state, 5.0, dt_s)
    starts, ends = safety.braking_segment(np.array([pc.state for pc in pcs]), 5.0, dt_s)
    n, off, _ = safety.separating_lines(own, starts, ends, core.agent_id, [pc.agent_id for pc in pcs],
                                        np.array([pc.grown_m for pc in pcs]))
    need = off - core.params.separation_m / 2

    def polyline(v):
        nxt = motion_step(state, v, dt_s, core.params.limits)
        return np.vstack([arc(state, v, dt_s), *safety.braking_segment(nxt, 5.0, dt_s)])
    brake = safety.braking_input(state, core.params.limits, dt_s)
    return (polyline(u) @ n.T).max(0) - need, (polyline(brake) @ n.T).max(0) - need


@settings(max_examples=8, **FAST)
@given(SEEDS)
def test_with_half_the_shares_lost_agents_keep_to_their_lines_and_apart(seed):
    """50 % loss per directed link, with ``safety.lost_link = "none"`` (the grown bisector; the
    default's guarantee is tests/test_separation.py's). What the layer proves then: each agent keeps ``d/2`` on its
    side of every line it used (its peers as last heard, grown by ``v_max`` per step unheard),
    or, where braking cannot, comes no closer to that line than braking would; it never
    enters a zone. That two agents also stay ``d`` apart is no longer proved (the two may use
    different lines); measured over 40 random scenarios (4-8 agents, 45 steps, the scenarios
    of the lossless test): least separation 1.015 d (0.86 m above d), no zone entry, least zone
    clearance 1.63 m, 1559 relaxed agent-steps and 2154 relaxed lines, every line kept to
    within 0.0 m. So this asserts the line rule (1e-6 m) and no zone entry; separation it does
    not (seed 631 of this test's examples comes to 0.97 d, as on main before lost_link)."""
    sc = random_scenario(seed)
    sc = dataclasses.replace(sc, safety=dataclasses.replace(sc.safety, lost_link="none"))
    watch = Watch(sc)
    worst = -np.inf
    for k, states, _, cores, outs in fly(sc, 45, drop=lossy(seed)):
        watch.step(states, outs)
        for a, core in cores.items():
            unheard = any(b != a and b not in core.peers for b in sc.agent_ids())
            if not core.peers or (unheard and k - core.first_step < safety.UNHEARD_HOLD_STEPS):
                continue
            excess, brake = line_excess(core, states[a], outs[a].u_mps2, k, sc.dt_s)
            worst = max(worst, float((excess - np.maximum(brake, 0.0)).max()))
    assert worst <= 1e-6
    assert watch.steps_inside == 0 and watch.min_zone_clearance_m >= safety.ZONE_MARGIN_M - 1e-6


# --------------------------------------------------------------------------- U-shaped zones


REACH_STEPS = 120      # an ideal route follower (agent.control.route + eq. 4.1 + the layer) needs 31-32 steps
GOAL_RADIUS_M = 60.0   # the patch left unexplored behind the U; its cells hold the waypoint


@settings(max_examples=4, phases=(Phase.explicit, Phase.generate), **FAST)
@given(st.floats(0.0, 2 * math.pi))
def test_an_agent_reaches_a_waypoint_behind_a_u_shaped_zone(theta):
    """One agent in front of a U's opening, the only unexplored cells behind its base: the
    knowledge map is given pre-filled (``with_recovered_map``, as a late joiner adopts a
    peer's map) with 50 everywhere but a disc of ``GOAL_RADIUS_M`` there, so the cost map's
    waypoint is behind the U (checked at step 0) and the straight way leads into the pocket.
    The agent must get into that disc within ``REACH_STEPS`` steps, never entering the zone."""
    c, s = math.cos(theta), math.sin(theta)
    start, goal = np.array([-380.0 * c, -380.0 * s]), np.array([380.0 * c, 380.0 * s])
    sc = scenario([{"kind": "polygon", "vertices_m": u_shape(0.0, 0.0, 300.0, 60.0, theta)}], 1, starts=[start])
    core = new_core("uav_0", sc)
    x, y = np.meshgrid(core.knowledge.grid.x_centers_m, core.knowledge.grid.y_centers_m)
    core = with_recovered_map(core, np.where(np.hypot(x - goal[0], y - goal[1]) <= GOAL_RADIUS_M, 0.0, 50.0), -1)
    watch = Watch(sc)
    reached = None
    for k, states, _, _, outs in fly(sc, REACH_STEPS, cores={"uav_0": core}):
        watch.step(states, outs)
        if k == 0:
            assert np.hypot(*(outs["uav_0"].waypoint_m - goal)) <= GOAL_RADIUS_M
        if np.hypot(*(states["uav_0"][:2] - goal)) <= GOAL_RADIUS_M:
            reached = k
            break
    assert watch.steps_inside == 0
    assert reached is not None, "the agent did not get round the U"


TEAM_REACH_STEPS = 150   # measured: 4 and 6 agents at 8 angles, the last one behind the U at steps 29-100
BEHIND_M = 200.0         # "behind the U": this far past its centre, its back wall ends at 150 m


@settings(max_examples=3, phases=(Phase.explicit, Phase.generate), **FAST)
@given(st.floats(0.0, 2 * math.pi), st.integers(4, 6))
def test_every_agent_of_a_team_gets_behind_a_u_shaped_zone(theta, count):
    """A team of 4-6 agents spread across the front of a U's opening, every agent holding a map
    explored everywhere but behind the U (and no fading, so it stays so): each cost-map
    waypoint lies behind the U, the straight way leads into the pocket for the middle agents
    and through the walls for the others. Every agent must get behind the U within
    ``TEAM_REACH_STEPS`` steps, none entering the zone, none closer than the separation."""
    c, s = math.cos(theta), math.sin(theta)
    ahead, side = np.array([c, s]), np.array([-s, c])
    starts = [-400.0 * ahead + side * 70.0 * (i - (count - 1) / 2) for i in range(count)]
    sc = scenario([{"kind": "polygon", "vertices_m": u_shape(0.0, 0.0, 300.0, 60.0, theta)}], count, starts=starts)
    sc = dataclasses.replace(sc, knowledge=dataclasses.replace(sc.knowledge, alpha_fading=1.0))
    cores = {}
    for a in sc.agent_ids():
        core = new_core(a, sc)
        x, y = np.meshgrid(core.knowledge.grid.x_centers_m, core.knowledge.grid.y_centers_m)
        cores[a] = with_recovered_map(core, np.where(x * c + y * s >= BEHIND_M, 0.0, 50.0), -1)
    watch = Watch(sc)
    reached: dict[str, int] = {}
    for k, states, _, _, outs in fly(sc, TEAM_REACH_STEPS, cores=cores):
        watch.step(states, outs)
        if k == 0:
            assert all(o.waypoint_m @ ahead >= BEHIND_M for o in outs.values())
        reached.update({a: k for a, x in states.items() if a not in reached and x[:2] @ ahead >= BEHIND_M})
        if len(reached) == count:
            break
    assert watch.steps_inside == 0
    assert watch.min_separation_m >= sc.safety.separation_m - SLACK_M
    assert sorted(reached) == sc.agent_ids(), f"not behind the U within {TEAM_REACH_STEPS} steps: " \
                                              f"{sorted(set(sc.agent_ids()) - set(reached))}"
