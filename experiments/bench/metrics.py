"""Benchmark of :func:`experiments.analysis.metrics.compute_metrics` on a synthetic recording.

``python -m experiments.bench.metrics [--agents 8] [--steps 1000] [--targets 3]`` builds a
record list shaped like a real run (per step one Truth, and per agent one Sense, Share and
Cmd) and prints how long the metrics take. :func:`synthetic_records` is also used by tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from common.config import Scenario
from common.messages import (Cmd, Detection, Footprint, Header, LinkStats, Sense, Share, TrackEstimate,
                             TrackTable, Truth)
from common.rng import stream


def synthetic_records(scenario: Scenario, steps: int | None = None, seed: int = 0,
                      summary_blocks: tuple[int, int] = (10, 16)) -> list[tuple]:
    """A plausible recording of ``scenario``: agents and targets wander inside the region,
    every agent detects the targets inside its footprint and reports noisy track estimates.

    Returns
    -------
    list of ``(t_recv_s, key, message, n_bytes)``, in publication order.
    """
    rng = stream(seed, "bench", "records")
    steps = scenario.steps if steps is None else steps
    grid = scenario.region().to_grid()
    x0, x1, y0, y1 = grid.bounds_m
    agents, targets = scenario.agent_ids(), scenario.target_ids()
    cam = scenario.agents.camera
    run = scenario.name
    lo, hi = np.array([x0, y0]), np.array([x1, y1])
    apos = rng.uniform(lo, hi, size=(len(agents), 2))
    avel = rng.normal(0.0, 10.0, size=(len(agents), 2))
    tpos = rng.uniform(lo, hi, size=(len(targets), 2))
    tvel = rng.normal(0.0, 3.0, size=(len(targets), 2))
    knowledge = np.zeros(summary_blocks)
    out: list[tuple] = []
    t_recv = 0.0
    for k in range(steps):
        t_s = k * scenario.dt_s
        apos = np.clip(apos + avel * scenario.dt_s, lo, hi)
        avel += rng.normal(0.0, 1.0, size=avel.shape)
        tpos = np.clip(tpos + tvel * scenario.dt_s, lo, hi)
        tvel += rng.normal(0.0, 0.1, size=tvel.shape)
        a_states = {a: np.r_[apos[i], avel[i]] for i, a in enumerate(agents)}
        t_states = {t: np.r_[tpos[i], tvel[i]] for i, t in enumerate(targets)}
        fps = tuple(Footprint(a, k, (float(apos[i, 0]), float(apos[i, 1])), cam.half_width_m,
                              cam.sigma_disc_m, cam.sigma_lens) for i, a in enumerate(agents))
        knowledge = 0.99 * knowledge + rng.uniform(0.0, 0.01, size=knowledge.shape)
        truth = Truth(Header("world", k, t_s), a_states, t_states, fps, tuple(agents), (), ())
        t_recv += 0.001
        out.append((t_recv, f"swarmtrack/{run}/world/truth", truth, 2000 + 200 * len(agents)))
        for i, a in enumerate(agents):
            fp = fps[i]
            dets = tuple(
                Detection(a, k, t, (float(tpos[j, 0] + rng.normal()), float(tpos[j, 1] + rng.normal())), 4.0)
                for j, t in enumerate(targets)
                if abs(tpos[j, 0] - fp.center_m[0]) <= cam.half_width_m[0]
                and abs(tpos[j, 1] - fp.center_m[1]) <= cam.half_width_m[1])
            tracks = TrackTable.of(
                TrackEstimate(t, k, np.r_[tpos[j] + rng.normal(0.0, 5.0, 2), tvel[j] + rng.normal(0.0, 1.0, 2)],
                              np.diag([25.0, 25.0, 1.0, 1.0]) * (1.0 + 0.1 * i), max(k - i, 0))
                for j, t in enumerate(targets))
            t_recv += 0.0001
            sense = Sense(Header("world", k, t_s), a, a_states[a], fp, dets, tuple(agents))
            out.append((t_recv, f"swarmtrack/{run}/world/sense/{a}", sense, 300))
            share = Share(Header(a, k, t_s), scenario.agents.region, a_states[a], apos[i].copy(), fp, dets,
                          tracks, k, f"{k:08x}{i:02x}", knowledge + 1e-4 * i, float(knowledge.mean()),
                          LinkStats(delivered=k * (len(agents) - 1), dropped=0, malformed=0, late=0))
            out.append((t_recv, f"swarmtrack/{run}/agent/{a}/share", share, 1500 + 400 * len(tracks)))
            cmd = Cmd(Header(a, k, t_s), np.zeros(2), apos[i].copy())
            out.append((t_recv, f"swarmtrack/{run}/agent/{a}/cmd", cmd, 120))
    return out


def main(argv: list[str] | None = None) -> None:
    from experiments.analysis.metrics import compute_metrics

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--agents", type=int, default=8)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--targets", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    base = Scenario()
    scenario = dataclasses.replace(
        base, steps=args.steps, agents=dataclasses.replace(base.agents, count=args.agents),
        targets=dataclasses.replace(base.targets, count=args.targets))
    t0 = time.perf_counter()
    records = synthetic_records(scenario)
    t_build = time.perf_counter() - t0
    best = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        rows, summary = compute_metrics(records, scenario)
        best = min(best, time.perf_counter() - t0)
    print(f"records: {len(records)} ({args.agents} agents x {args.steps} steps, {args.targets} targets), "
          f"built in {t_build:.2f} s")
    print(f"compute_metrics: best of {args.repeat}: {best:.3f} s "
          f"({len(rows)} rows, coverage_final {summary['coverage_final']:.3f})")


if __name__ == "__main__":
    main()
