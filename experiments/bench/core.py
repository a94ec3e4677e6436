"""Benchmark of one agent step (``python -m experiments.bench.core``, ``swarmtrack bench core``):
one JSON line per case.

Cases: the default region (2400 m x 1500 m) on grids 160x100, 480x300 and 1600x1000, each with
``n`` in {4, 20}: a team of ``n`` agents and ``n`` targets, every target placed in one agent's
field of view so that every agent step applies ``n`` footprints (its own and ``n - 1``
peers'), holds ``n`` tracks (own and peers' detections, ``n - 1`` peers' track estimates to
fuse) and plans around ``n - 1`` other agents.

The team runs a few warm-up steps in this process (synthetic straight-line motion, no
world); then ``core_step`` of ``uav_0`` at the next step is timed repeatedly on the same
inputs (the step is pure; the planner's scratch ``Workspace`` is made once and passed in, as
the agent node does). Figures are medians over the repetitions (``ms_p10`` and
``ms_p90`` show the spread of the step, ``ms_min`` its fastest repetition: the figure
least inflated by other processes on a busy machine; ``--clock cpu`` times this thread's CPU
time instead of the wall clock, which waiting for a core does not inflate); stage figures time
the stages' calls alone on the same inputs (``plan_ms`` includes the route's ``next_point``, ``route_ms`` is that call
alone; ``safety_ms`` is the safety layer on the plan's input, ``safety_binding_ms`` the layer
where it must change the input: 100 m short of the airfield at 30 m/s, pushed into it). Other
processes on the machine inflate the figures (docs/benchmarks.md).

BLAS threads: ``OPENBLAS_NUM_THREADS`` defaults to 1 here (set it to compare). Agents run one
per core; with several processes on two cores a multi-threaded BLAS waits for descheduled
threads and the planner's matrix product becomes erratic (docs/benchmarks.md), so agent
processes should run with ``OPENBLAS_NUM_THREADS=1``.
"""

from __future__ import annotations

import os

# One agent per core: single-threaded BLAS unless the caller says otherwise. Must be set
# before numpy loads OpenBLAS (``experiments/__init__`` and ``agent/__init__`` import nothing).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time

import numpy as np

from agent import knowledge
from agent.control import controller
from agent.control import route
from agent.control import safety
from agent.tracking import kalman as tracking
from agent.core import PeerRecord, core_step, new_core, new_workspace, peer_contingencies
from common.config import NoFlyZone, RegionConfig, Scenario
from common.messages import Detection, Footprint, Header, Sense, Share

GRIDS = ((160, 100), (480, 300), (1600, 1000))
TEAMS = (4, 20)
WARMUP_STEPS = 6
AIRFIELD = NoFlyZone("airfield", ((480.0, 1210.0), (720.0, 1210.0), (720.0, 1390.0), (480.0, 1390.0)))


def scenario_for(grid: tuple[int, int], n: int, seed: int = 1) -> Scenario:
    """The default scenario (thesis defaults) with this grid, ``n`` agents and ``n`` targets."""
    sc = Scenario(seed=seed, regions=(RegionConfig(grid=grid),), no_fly_zones=(AIRFIELD,))
    return dataclasses.replace(sc, agents=dataclasses.replace(sc.agents, count=n),
                               targets=dataclasses.replace(sc.targets, count=n))


def _bounce(p: np.ndarray, v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    for ax in (0, 1):
        low, high = p[:, ax] < lo[ax], p[:, ax] > hi[ax]
        p[low, ax] = 2 * lo[ax] - p[low, ax]
        p[high, ax] = 2 * hi[ax] - p[high, ax]
        v[low | high, ax] *= -1


def build_case(grid: tuple[int, int], n: int, seed: int = 1):
    """Warm the team up; return ``(core, sense, shares)`` of ``uav_0`` at the timed step."""
    sc = scenario_for(grid, n, seed)
    rng = np.random.default_rng(seed)
    ids = sc.agent_ids()
    x0, x1, y0, y1 = sc.region().to_grid().bounds_m
    lo, hi = np.array([x0 + 150, y0 + 150]), np.array([x1 - 150, y1 - 150])
    pos = rng.uniform(lo, hi, size=(n, 2))
    vel = rng.normal(scale=10.0, size=(n, 2))
    tpos = pos + rng.uniform(-30, 30, size=(n, 2))
    cam = sc.agents.camera
    cores = {a: new_core(a, sc) for a in ids}
    workspace = new_workspace(cores[ids[0]])  # one grid for the whole team
    shares: dict[str, Share] = {}
    for k in range(WARMUP_STEPS + 1):
        senses = {}
        for i, a in enumerate(ids):
            fp = Footprint(a, k, (float(pos[i, 0]), float(pos[i, 1])), cam.half_width_m, cam.sigma_disc_m,
                           cam.sigma_lens)
            dets = []
            for t in range(n):
                d = tpos[t] - pos[i]
                if abs(d[0]) <= cam.half_width_m[0] and abs(d[1]) <= cam.half_width_m[1]:
                    var = cam.sigma_disc_m ** 2 + cam.sigma_lens ** 2 * float(d @ d)
                    z = tpos[t] + rng.normal(scale=math.sqrt(var), size=2)
                    dets.append(Detection(a, k, t, (float(z[0]), float(z[1])), var))
            state = np.array([*pos[i], *vel[i]])
            senses[a] = Sense(Header("world", k, float(k)), a, state, fp, tuple(dets), tuple(ids))
        if k == WARMUP_STEPS:
            me = ids[0]
            return cores[me], senses[me], [s for b, s in sorted(shares.items()) if b != me]
        new_shares = {}
        for a in ids:
            got = [s for b, s in sorted(shares.items()) if b != a]
            cores[a], out = core_step(cores[a], senses[a], got, workspace)
            new_shares[a] = Share(Header(a, k, float(k)), out.region, senses[a].state, out.waypoint_m, out.footprint,
                                  out.detections, out.tracks, out.map_step, out.map_digest, out.map_summary,
                                  out.mission_achievement)
        shares = new_shares
        # synthetic motion: agents and targets drift together, bouncing inside the margin
        pos += vel * sc.dt_s
        tpos += vel * sc.dt_s + rng.normal(scale=0.5, size=(n, 2))
        _bounce(pos, vel, lo, hi)
        tpos = np.clip(tpos, lo - 100, hi + 100)
    raise AssertionError("unreachable")


CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def _times_ms(fn, reps: int, clock=time.perf_counter) -> list[float]:
    fn()  # warm caches (fits, allocations)
    times = []
    for _ in range(reps):
        t = clock()
        fn()
        times.append(1e3 * (clock() - t))
    return times


def _median_ms(fn, reps: int, clock=time.perf_counter) -> float:
    return statistics.median(_times_ms(fn, reps, clock))


def _stages(core, sense, shares, workspace, reps: int, clock=time.perf_counter) -> dict[str, float]:
    """Median milliseconds of each stage of the step, called alone on the same inputs."""
    p = core.params
    bounds_m = core.knowledge.grid.bounds_m
    fps = [s.footprint for s in shares] + ([core.own_footprint] if core.own_footprint else [])
    kmap = knowledge.advance(core.knowledge, fps, p.knowledge, sense.header.step - 1)

    def track():
        bank = tracking.update(core.tracks, [d for s in shares for d in s.detections], p.tracking, p.dt_s)
        bank = tracking.predict_to(bank, sense.header.step, p.tracking, p.dt_s, bounds_m=bounds_m)
        bank = tracking.update(bank, sense.detections, p.tracking, p.dt_s)
        return tracking.fuse(bank, [s.tracks for s in shares], p.tracking, p.dt_s)

    bank = track()
    targets = [controller.Target(t.x, t.P) for _, t in sorted(bank.tracks.items())]
    records = {s.header.sender: _record(s) for s in shares}
    # the planner's peers as core_step gives them: every share is of step k - 1, so each peer's
    # state is predicted one step with zero input
    ids = sorted(records)
    states = controller.predict_states(np.array([records[i].state for i in ids]).reshape(-1, 4), 1, p.dt_s,
                                       p.limits.walls, p.limits.bounds_m)
    peers = [controller.Peer(states[n], records[i].waypoint_m, records[i].half_width_m) for n, i in enumerate(ids)]
    maps = controller.Maps(kmap.values, core.base, core.route)

    def plan():
        return controller.plan(controller.Own(sense.state, p.limits, core.last_u_mps2), peers, targets, maps,
                               p.planner, workspace=workspace)

    planned = plan()
    u_nominal = planned.u_mps2

    def steer():
        # the follower's point: the route's next corner, or the waypoint in line of sight
        return route.next_point(core.route, sense.state[:2], planned.waypoint_m)

    def safe():
        # as core_step's step 5: the peers' contingencies, then the layer on the plan's input
        contingencies = peer_contingencies(core, records, sense.header.step)
        return safety.filter_input(u_nominal, sense.state, p.agent_id, contingencies, core.safety, p.limits,
                                   p.dt_s, p.separation_m)

    # the same layer where it binds: 100 m short of the airfield's west edge at 30 m/s, pushed east
    pushed = np.array([AIRFIELD.vertices_m[0][0] - 100.0, 1300.0, 30.0, 0.0])

    def safe_binding():
        contingencies = peer_contingencies(core, records, sense.header.step)
        return safety.filter_input(np.array([p.limits.max_accel_mps2, 0.0]), pushed, p.agent_id, contingencies,
                                   core.safety, p.limits, p.dt_s, p.separation_m)

    def outputs():
        # as core_step: mean K (the plan gives mean C_targets), digest, summary, estimates
        mean_k = float(np.sum(kmap.values, dtype=np.float64)) / kmap.values.size
        return mean_k, knowledge.digest(kmap), knowledge.summary(kmap), tracking.estimates(bank)

    def median(fn):
        return _median_ms(fn, reps, clock)

    return {"knowledge_ms": median(lambda: knowledge.advance(core.knowledge, fps, p.knowledge, sense.header.step - 1)),
            "tracking_ms": median(track), "plan_ms": median(plan),
            "route_ms": median(steer) if core.route is not None else 0.0,
            "safety_ms": median(safe), "safety_flags": safe().flags,
            "safety_binding_ms": median(safe_binding), "safety_binding_flags": safe_binding().flags,
            "outputs_ms": median(outputs), "tracks": len(bank.tracks), "footprints": len(fps),
            "peers": len(peers)}


def _record(share: Share) -> PeerRecord:
    return PeerRecord(step=share.header.step, state=np.asarray(share.state), waypoint_m=np.asarray(share.waypoint_m),
                      half_width_m=tuple(share.footprint.half_width_m), u_mps2=np.asarray(share.u_mps2))


def run_case(grid: tuple[int, int], n: int, reps_scale: float = 1.0, clock: str = "wall") -> dict:
    core, sense, shares = build_case(grid, n)
    cells = grid[0] * grid[1]
    reps = max(9, int(reps_scale * min(300, 3e6 / cells)))
    workspace = new_workspace(core)
    tick = CLOCKS[clock]
    times = _times_ms(lambda: core_step(core, sense, shares, workspace), reps, tick)
    row = {"grid": f"{grid[0]}x{grid[1]}", "n": n, "cells": cells, "ms_per_agent_step": statistics.median(times),
           "ms_p10": float(np.percentile(times, 10)), "ms_p90": float(np.percentile(times, 90)),
           "ms_min": min(times), "reps": reps}
    row.update(_stages(core, sense, shares, workspace, reps, tick))
    row["blas_threads"] = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    row["clock"] = clock
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}


def _grid_arg(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        nx, _, ny = part.partition("x")
        try:
            out.append((int(nx), int(ny)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"grid {part!r} is not NXxNY, e.g. 160x100") from None
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench.core", description=__doc__.split("\n\n")[0],
                                 allow_abbrev=False)
    ap.add_argument("--grids", type=_grid_arg, default=list(GRIDS), help="e.g. 160x100,480x300")
    ap.add_argument("--n", type=lambda s: [int(x) for x in s.split(",")], default=list(TEAMS),
                    help="team sizes, e.g. 4,20")
    ap.add_argument("--reps-scale", type=float, default=1.0, help="scale the number of repetitions")
    ap.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                    help="wall: perf_counter; cpu: this thread's CPU time (a loaded machine inflates it less)")
    args = ap.parse_args(argv)
    for grid in args.grids:
        for n in args.n:
            print(json.dumps(run_case(grid, n, args.reps_scale, args.clock)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
