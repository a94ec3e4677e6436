"""Separation that rests only on what an agent knows (``safety.lost_link = "hold"``,
agent/control/separation.py, docs/safety.md), and zone escape that stays in the region
(agent/control/escape.py).

The team flies in one process (tests/test_safe_flight.py's ``fly``: agent and world cores in
lockstep) under random link schedules: Bernoulli loss up to 0.9, Gilbert-Elliott bursts,
partitions that never heal, asymmetric links. Separation is checked exactly along each
step's path: the distance of two arcs ``p + v t + u t^2 / 2`` is least at a root of a cubic.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from agent.control import safety
from agent.control.separation import reach_radius_m
from common.config import CommConfig, PartitionConfig, load_scenario
from common.grid import points_in_polygon
from common.messages import SafetyFlags
from common.motion import MotionLimits, WallMode, step as motion_step
from experiments.run.launcher import RunOptions, launch
from experiments.run.twin import run_in_process
from test_safe_flight import FAST, SLACK_M, Watch, arc, fly, scenario, steps_to_leave

SEPARATION_M = 30.0
SEEDS = st.integers(0, 2 ** 32 - 1)


# --------------------------------------------------------------------------- exact separation along a step


def least_distance_on_step(states: np.ndarray, us: np.ndarray, dt_s: float) -> float:
    """The least distance between two of the vehicles over one step, exactly.

    ``r(t) = A + B t + C t^2`` per pair (``A = dp``, ``B = dv``, ``C = du / 2``); ``|r|^2`` is
    least at ``t = 0``, ``t = dt`` or a real root of ``r . r' = 0``, a cubic.
    """
    n = len(states)
    best = math.inf
    for i in range(n):
        for j in range(i + 1, n):
            a, b, c = states[i, :2] - states[j, :2], states[i, 2:] - states[j, 2:], 0.5 * (us[i] - us[j])
            ts = [0.0, dt_s]
            coeffs = [2 * c @ c, 3 * b @ c, b @ b + 2 * a @ c, a @ b]
            while coeffs and abs(coeffs[0]) < 1e-12:
                coeffs = coeffs[1:]
            if len(coeffs) > 1:
                ts += [float(r.real) for r in np.roots(coeffs) if abs(r.imag) < 1e-9 and 0.0 < r.real < dt_s]
            best = min(best, min(float(np.hypot(*(a + b * t + c * t * t))) for t in ts))
    return best


def test_least_distance_on_step_matches_dense_sampling():
    rng = np.random.default_rng(5)
    for _ in range(50):
        st_ = rng.normal(0, 30, (3, 4))
        us = rng.normal(0, 3, (3, 2))
        t = np.linspace(0.0, 1.0, 20001)
        pts = st_[:, None, :2] + st_[:, None, 2:] * t[None, :, None] + 0.5 * us[:, None, :] * t[None, :, None] ** 2
        dense = min(np.hypot(*(pts[i] - pts[j]).T).min() for i in range(3) for j in range(i + 1, 3))
        exact = least_distance_on_step(st_, us, 1.0)
        assert exact <= dense + 1e-9 and exact >= dense - 1e-3


# --------------------------------------------------------------------------- the reach of a silent peer


@settings(max_examples=200, **FAST)
@given(SEEDS)
def test_a_vehicle_never_leaves_its_reach_disc(seed):
    """Any inputs within the bound, any steps: every position of the arcs and the braking
    segment at the end lie within ``reach_radius_m`` of the first position."""
    rng = np.random.default_rng(seed)
    vmax = float(rng.choice([30.0, 40.0, 50.0]))
    lim = MotionLimits(vmax, 5.0, WallMode.NONE, (-1e5, 1e5, -1e5, 1e5))
    speed = rng.uniform(0, vmax)
    ang = rng.uniform(0, 2 * math.pi)
    x0 = np.array([0.0, 0.0, speed * math.cos(ang), speed * math.sin(ang)])
    steps = int(rng.integers(1, 12))
    x, far = x0, 0.0
    for _ in range(steps):
        u = rng.normal(size=2)
        u = u / np.hypot(*u) * 5.0 * (1.0 if rng.random() < 0.7 else rng.random())
        far = max(far, float(np.hypot(*(arc(x, u, 1.0) - x0[:2]).T).max()))
        x = motion_step(x, u, 1.0, lim)
    start, end = safety.braking_segment(x, 5.0, 1.0)
    far = max(far, float(np.hypot(*start[:2])), float(np.hypot(*end[:2])))
    assert far <= reach_radius_m(speed, steps, vmax, 5.0, 1.0) + 1e-9


# --------------------------------------------------------------------------- random teams and links


def link_schedule(rng: np.random.Generator, ids: list, steps: int):
    """``(kind, drop)``: ``drop(sender, receiver, step)`` of a random schedule of one kind."""
    kind = str(rng.choice(["bernoulli", "bursts", "partition", "asymmetric"]))
    links = [(s, r) for s in ids for r in ids if s != r]
    lost: dict = {}
    if kind == "bernoulli":
        p = rng.uniform(0.1, 0.9)
        lost = {(s, r, k): bool(rng.random() < p) for s, r in links for k in range(steps)}
    elif kind == "bursts":
        # Gilbert chain per directed link: every share lost in the bad state
        for s, r in links:
            p_gb, p_bg, bad = rng.uniform(0.05, 0.5), rng.uniform(0.02, 0.3), False
            for k in range(steps):
                bad = (rng.random() < p_gb) if not bad else not (rng.random() < p_bg)
                lost[(s, r, k)] = bad
    elif kind == "partition":
        groups = rng.integers(0, int(rng.integers(2, 4)), len(ids))
        start = int(rng.integers(0, 12))
        side = dict(zip(ids, groups))
        lost = {(s, r, k): k >= start and side[s] != side[r] for s, r in links for k in range(steps)}
    else:
        dead = {link for link in links if rng.random() < 0.35}
        p = rng.uniform(0.0, 0.5)
        lost = {(s, r, k): (s, r) in dead or bool(rng.random() < p) for s, r in links for k in range(steps)}
    return kind, lambda sender, receiver, step: lost.get((sender, receiver, step), False)


def crowded_team(seed: int):
    """2-16 agents in a region of about 3-5 separations per agent on a side, 0-2 zones, starts
    on a random lattice of 1.05-1.5 separations (crowded), none near a zone or the border."""
    rng = np.random.default_rng(seed)
    count = int(rng.integers(2, 17))
    d = SEPARATION_M
    side = max(240.0, math.sqrt(count) * rng.uniform(3.0, 5.0) * d)
    size = (round(side * rng.uniform(1.0, 1.5)), round(side))
    zones = []
    for _ in range(int(rng.integers(0, 3))):
        w, h = rng.uniform(0.15, 0.3) * size[0], rng.uniform(0.15, 0.3) * size[1]
        zones.append({"kind": "rect", "center_m": [rng.uniform(-0.3, 0.3) * size[0], rng.uniform(-0.3, 0.3) * size[1]],
                      "size_m": [w, h]})
    probe = scenario(zones, 1, size_m=size, grid=(16, 10), starts=[(0.0, 0.0)], allow_start_in_zone=True,
                     separation_m=d)
    spacing = d * rng.uniform(1.05, 1.5)
    x0, x1, y0, y1 = probe.region().to_grid().bounds_m
    xs, ys = np.meshgrid(np.arange(x0 + 2 * d, x1 - 2 * d, spacing), np.arange(y0 + 2 * d, y1 - 2 * d, spacing))
    pts = np.stack([xs.ravel(), ys.ravel()], 1)
    for z in probe.no_fly_zones:
        v = np.asarray(z.vertices_m)
        lo, hi = v.min(0) - 2 * d, v.max(0) + 2 * d
        pts = pts[~np.all((pts > lo) & (pts < hi), axis=1)]
    if len(pts) < count:
        zones, pts = [], np.stack([xs.ravel(), ys.ravel()], 1)
    # a compact cluster: the lattice points nearest a random one
    centre = pts[rng.integers(len(pts))]
    starts = pts[np.argsort(np.hypot(*(pts - centre).T), kind="stable")[:count]]
    return scenario(zones, count, seed=seed, size_m=size, grid=(16, 10), starts=starts, separation_m=d,
                    targets=int(rng.integers(0, 2)))


def exact_watch(sc, steps: int, drop):
    """Fly; the least exact separation, the Watch (zones, border) and the flags seen."""
    watch = Watch(sc)
    least = math.inf
    flags = 0
    for k, states, _, _, outs in fly(sc, steps, drop=drop):
        watch.step(states, outs)
        ids = sorted(states)
        least = min(least, least_distance_on_step(np.array([states[a] for a in ids]),
                                                  np.array([outs[a].u_mps2 for a in ids]), sc.dt_s))
        for o in outs.values():
            flags |= o.safety_flags
    return least, watch, flags


@settings(max_examples=10, **FAST)
@given(SEEDS)
def test_separation_holds_whatever_the_links_do(seed):
    """Random crowded teams (2-16 agents) under a random schedule: the exact least distance
    along every step never falls below ``separation_m``; no arc enters a zone or leaves the
    region."""
    sc = crowded_team(seed)
    kind, drop = link_schedule(np.random.default_rng([seed, 7]), sc.agent_ids(), 40)
    least, watch, _ = exact_watch(sc, 40, drop)
    assert least >= sc.safety.separation_m - SLACK_M, kind
    assert watch.steps_inside == 0
    assert watch.min_border_clearance_m >= safety.ZONE_MARGIN_M - 1e-6


def never_healing_partition(ids: list, from_step: int):
    half = set(ids[: len(ids) // 2])
    return lambda s, r, k: k >= from_step and ((s in half) != (r in half))


def test_a_crowded_partition_holds_with_hold_and_breaks_without():
    """12 agents packed on a 33 m lattice, split in two from step 3 for good. The old rule
    (``lost_link = "none"``: grown bisector, forgetting after 10 steps) lets the halves collide;
    ``hold`` keeps them apart, braking (``LOST_LINK``) where a silent half's reach meets them."""
    sc = scenario([], 12, seed=4, size_m=(600.0, 400.0), grid=(16, 10), separation_m=SEPARATION_M,
                  starts=[(-80.0 + 33.0 * (i % 4), -50.0 + 33.0 * (i // 4)) for i in range(12)])
    drop = never_healing_partition(sc.agent_ids(), 3)
    least, watch, flags = exact_watch(sc, 60, drop)
    assert least >= SEPARATION_M - SLACK_M and flags & SafetyFlags.LOST_LINK
    old = dataclasses.replace(sc, safety=dataclasses.replace(sc.safety, lost_link="none"))
    least_old, _, _ = exact_watch(old, 60, drop)
    assert least_old < SEPARATION_M - 1.0


def test_without_loss_no_agent_brakes_for_a_lost_link_and_the_search_goes_on():
    """The thesis-faithful mission: with every share delivered ``hold`` never binds (the
    commanded inputs are those of ``lost_link = "none"``, bit for bit)."""
    sc = crowded_team(11)
    old = dataclasses.replace(sc, safety=dataclasses.replace(sc.safety, lost_link="none"))
    moved = 0.0
    for (_, s_new, _, _, o_new), (_, _, _, _, o_old) in zip(fly(sc, 30), fly(old, 30)):
        for a in s_new:
            assert not o_new[a].safety_flags & SafetyFlags.LOST_LINK
            assert o_new[a].u_mps2.tobytes() == o_old[a].u_mps2.tobytes()
            moved += float(np.hypot(*s_new[a][2:]))
    assert moved > 0.0


def test_a_roster_peer_never_heard_from_holds_the_agent_while_it_stays_unheard():
    sc = scenario([], 2, seed=1, size_m=(600.0, 400.0), grid=(16, 10), starts=[(-100.0, 0.0), (100.0, 0.0)])
    deaf = lambda s, r, k: r == "uav_0"   # noqa: E731  uav_0 hears nothing
    speeds = []
    for k, states, _, _, outs in fly(sc, 25, drop=deaf):
        speeds.append(float(np.hypot(*states["uav_0"][2:])))
    assert max(speeds) == 0.0


# --------------------------------------------------------------------------- the lost-link behaviour in a run


def test_the_summary_counts_lost_link_interventions(tmp_path):
    """The twin on a small crowded partition: no near miss, and the braking for silent peers
    is in ``safety_interventions`` (kind ``lost_link``)."""
    sc = scenario([], 6, seed=2, size_m=(400.0, 300.0), grid=(16, 10), separation_m=SEPARATION_M,
                  starts=[(-40.0 + 35.0 * (i % 3), -20.0 + 35.0 * (i // 3)) for i in range(6)])
    ids = sc.agent_ids()
    sc = dataclasses.replace(sc, steps=40, comm=dataclasses.replace(
        CommConfig(), partitions=(PartitionConfig(groups=(tuple(ids[:3]), tuple(ids[3:])), from_step=5),)))
    summary = run_in_process(RunOptions(scenario=sc, run="lostlink", out_dir=tmp_path / "run", progress=False,
                                        plots=False))
    assert summary["near_misses"] == 0
    by_kind = summary["safety_interventions_by_kind"]
    assert by_kind["lost_link"] > 0 and summary["safety_interventions"] >= by_kind["lost_link"]


# --------------------------------------------------------------------------- zone escape inside the region


def escape_run(zones: list, start, steps: int = 40, size_m=(1200.0, 900.0)):
    """One agent at rest at ``start`` inside ``zones[0]``: the steps inside it, the exit point
    (bisection on the arc), re-entries into any zone after it, the least border clearance and the flags."""
    sc = scenario(zones, 1, starts=[start], allow_start_in_zone=True, size_m=size_m, grid=(24, 18))
    zs = [np.asarray(z.vertices_m, dtype=float) for z in sc.no_fly_zones]
    watch = Watch(sc)
    inside, exit_at, after, flags = [], None, 0, 0
    for k, states, _, _, outs in fly(sc, steps):
        watch.step(states, outs)
        s, u = states["uav_0"], outs["uav_0"].u_mps2
        flags |= outs["uav_0"].safety_flags
        pts = arc(s, u, sc.dt_s)
        now = points_in_polygon(pts[:, 0], pts[:, 1], zs[0])
        if now[0]:
            inside.append(k)
            if not now[-1]:
                lo, hi = 0.0, sc.dt_s
                for _ in range(60):
                    mid = 0.5 * (lo + hi)
                    q = s[:2] + s[2:] * mid + 0.5 * u * mid * mid
                    lo, hi = (mid, hi) if points_in_polygon(q[:1], q[1:], zs[0])[0] else (lo, mid)
                exit_at = s[:2] + s[2:] * hi + 0.5 * u * hi * hi
        elif exit_at is not None:
            after += int(any(points_in_polygon(pts[:, 0], pts[:, 1], z).any() for z in zs))
    return inside, exit_at, after, watch, flags


def rect(x0, x1, y0, y1) -> dict:
    return {"kind": "rect", "center_m": [(x0 + x1) / 2, (y0 + y1) / 2], "size_m": [x1 - x0, y1 - y0]}


@pytest.mark.parametrize("depth_m", [12.0, 30.0, 55.0])
def test_a_zone_on_the_border_is_left_inwards_the_shortest_way(depth_m):
    """A zone along the left border, the agent ``depth_m`` from it: the nearest edge is the
    border's, so the way out is the nearest edge inside the region (its top), reached by the
    shortest way, and the agent never comes back in nor leaves the region."""
    zone = rect(-600.0, -400.0, -100.0, 100.0)
    start = (-600.0 + depth_m, 40.0)
    inside, exit_at, after, watch, flags = escape_run([zone], start)
    assert exit_at is not None and np.hypot(*(exit_at - (start[0], 100.0))) <= 1e-6
    assert len(inside) <= steps_to_leave(60.0, 5.0, 30.0, 1.0) and after == 0
    assert watch.min_border_clearance_m >= 0.0 and flags & SafetyFlags.ESCAPE


def test_in_the_corner_between_two_zones_the_way_out_avoids_the_other():
    """Two zones that touch: the nearest edge of the first leads into the second, so the way
    out is the nearest free edge; the agent never enters the other zone."""
    a, b = rect(-200.0, 0.0, 0.0, 200.0), rect(0.0, 200.0, -200.0, 200.0)
    start = (-15.0, 25.0)
    inside, exit_at, after, watch, _ = escape_run([a, b], start)
    assert exit_at is not None and np.hypot(*(exit_at - (-15.0, 0.0))) <= 1e-6
    assert after == 0 and watch.min_border_clearance_m >= 0.0


def test_in_a_corner_of_the_border_and_a_zone_the_way_out_is_the_free_side():
    """A zone in the region's top-left corner with a second one below it: the nearest edges
    lead out of the region and into the other zone, the way out is the right edge."""
    a, b = rect(-600.0, -400.0, 250.0, 450.0), rect(-600.0, -300.0, 0.0, 250.0)
    start = (-430.0, 270.0)
    inside, exit_at, after, watch, _ = escape_run([a, b], start)
    assert exit_at is not None and np.hypot(*(exit_at - (-400.0, 270.0))) <= 1e-6
    assert after == 0 and watch.min_border_clearance_m >= 0.0


def test_an_agent_that_cannot_get_out_says_so(tmp_path):
    """A zone over the whole region but a corner cell too small to stop in: no way out inside
    the region; the agent brakes and the summary
    counts ``trapped`` interventions instead of it pressing on the border."""
    sc = scenario([{"kind": "polygon", "vertices_m": [[-32, -20], [32, -20], [32, 20], [-28, 20], [-28, 16],
                                                      [-32, 16]]}], 1, starts=[(0.0, 0.0)],
                  allow_start_in_zone=True, size_m=(64.0, 40.0), grid=(16, 10))
    sc = dataclasses.replace(sc, steps=10)
    summary = run_in_process(RunOptions(scenario=sc, run="trapped", out_dir=tmp_path / "run", progress=False,
                                        plots=False))
    assert summary["safety_interventions_by_kind"]["trapped"] == 10


# --------------------------------------------------------------------------- through real processes


@pytest.mark.processes
def test_a_crowded_partition_of_12_keeps_apart_through_processes(tmp_path):
    """Issue 22's partition (tests/data/crowded12_partition.toml: 12 agents, 600 m x 400 m, two
    groups of 6 from step 20, never healed), 45 steps over the mesh: no near miss at the steps,
    braking for the silent half counted, and the mesh run is the twin's, metrics byte for byte."""
    sc = load_scenario(Path(__file__).parent / "data" / "crowded12_partition.toml").with_overrides(steps=45)
    mesh = launch(RunOptions(scenario=sc, run="sep-mesh", out_dir=tmp_path / "mesh", progress=False, plots=False))
    twin = run_in_process(RunOptions(scenario=sc, run="sep-twin", out_dir=tmp_path / "twin", progress=False,
                                     plots=False))
    assert mesh["near_misses"] == 0 and mesh["safety_interventions_by_kind"]["lost_link"] > 0
    assert (tmp_path / "mesh" / "metrics.csv").read_bytes() == (tmp_path / "twin" / "metrics.csv").read_bytes()
    assert twin["near_misses"] == 0
