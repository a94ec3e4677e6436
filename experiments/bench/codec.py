"""Benchmark of :mod:`common.codec`: encode and decode time per message kind.

``python -m experiments.bench.codec [--batches 200] [--batch 50] [--peers 19]`` prints one JSON line
per case ``{"case", "kind", "bytes", "encode_us", "decode_us"}`` with the median time of one call
(median over ``batches`` batches of ``batch`` calls each; the garbage collector is off while
timing, as in :mod:`timeit`). Cases mirror one lockstep step of a swarm run: Shares with 3 and
20 tracks, a Sense with 3 detections, a Cmd, a Truth of 8 agents, and a default-grid MapSnapshot.

Then ``{"case": "encode_<...>", "kind", "bytes", "encode_us", "decode_us"}``: a Sense
with a 20- and 100-id roster, a Truth of 100 agents, Shares with 0/4/20 tracks and 19 held masks;
``decode_us`` is the receiver's whole decode of the same payload, which :func:`common.codec.encode`'s
own check on the packed bytes avoids repeating.

Then what an agent does with its peers' shares of one step, ``--peers`` Shares (one per peer)
with 0, 4 and 20 tracks each, and 99 Shares of 90 tracks (a swarm of 100 tracking 100 targets):
``{"case": "peers_<n_tracks>", "peers", "bytes", "decode_us", "decode_many_us"}``, the time per share of decoding them one by one (:func:`common.codec.decode`)
and as one batch (:func:`common.codec.decode_many`, as ``agent.node`` does).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import statistics
import time
from typing import Any, Callable

import numpy as np

from common import codec
from common.messages import (Cmd, Detection, Footprint, Header, LinkStats, MapSnapshot, Sense, Share,
                             TrackEstimate, TrackTable, Truth)

DIGEST = "5f3c9a0e" * 8  # sha256-length lowercase hex


def _footprint(sender: str, step: int, rng: np.random.Generator) -> Footprint:
    x, y = rng.uniform(0.0, 1600.0), rng.uniform(0.0, 1000.0)
    return Footprint(sender=sender, step=step, center_m=(float(x), float(y)), half_width_m=(60.0, 45.0),
                     sigma_disc_m=2.0, sigma_lens=0.02)


def _detections(sender: str, step: int, n: int, rng: np.random.Generator) -> tuple[Detection, ...]:
    return tuple(Detection(sender=sender, step=step, target_id=i, position_m=tuple(rng.uniform(0, 1000, 2)),
                           variance_m2=float(rng.uniform(4.0, 9.0))) for i in range(n))


def _tracks(step: int, n: int, rng: np.random.Generator) -> TrackTable:
    out = []
    for i in range(n):
        a = rng.normal(size=(4, 4))
        out.append(TrackEstimate(target_id=i, step=step, state=rng.normal(size=4) * 100.0,
                                 covariance=a @ a.T + np.eye(4), last_detection_step=step - 1 - i))
    return TrackTable.of(out)


def share(n_tracks: int, n_det: int = 3, step: int = 1234, seed: int = 0, sender: str = "uav_3") -> Share:
    """A Share like an agent's: ``n_tracks`` tracks, ``n_det`` detections, a 10 x 16 summary."""
    rng = np.random.default_rng(seed)
    return Share(header=Header(sender, step, step * 0.5), region="main", state=rng.normal(size=4),
                 waypoint_m=rng.uniform(0, 1000, 2), footprint=_footprint(sender, step, rng),
                 detections=_detections(sender, step, n_det, rng), tracks=_tracks(step, n_tracks, rng),
                 map_step=step - 1, map_digest=DIGEST, map_summary=rng.random((10, 16)) * 0.4,
                 mission_achievement=-0.37, stats=LinkStats(delivered=8000, dropped=12, malformed=0, late=3))


def cases(agents: int = 8) -> dict[str, Any]:
    """The benchmarked messages by case name."""
    rng = np.random.default_rng(1)
    ids = tuple(f"uav_{i}" for i in range(agents))
    step = 1234
    h = Header("world", step, step * 0.5)
    sense = Sense(header=h, agent="uav_3", state=rng.normal(size=4), footprint=_footprint("uav_3", step, rng),
                  detections=_detections("uav_3", step, 3, rng), roster=ids)
    cmd = Cmd(header=Header("uav_3", step, step * 0.5), u_mps2=rng.normal(size=2),
              waypoint_m=rng.uniform(0, 1000, 2))
    truth = Truth(header=h, agent_states={a: rng.normal(size=4) for a in ids},
                  target_states={t: rng.normal(size=4) for t in range(5)},
                  footprints=tuple(_footprint(a, step, rng) for a in ids), roster=ids, silent=(), lost=())
    snap = MapSnapshot(header=Header("uav_3", step, step * 0.5), region="main", map_step=step - 1,
                       digest=DIGEST, knowledge=rng.random((100, 160)), waypoint_m=rng.uniform(0, 1000, 2),
                       link_stats={a: LinkStats(10, 1, 0, 0) for a in ids})
    return {"share_3": share(3), "share_20": share(20), "sense_3": sense, "cmd": cmd, "truth_8": truth,
            "map_100x160": snap}


def _ids(n: int) -> tuple[str, ...]:
    return tuple(sorted(f"uav_{i}" for i in range(n)))


def roster_sense(n: int, step: int = 1234) -> Sense:
    """A Sense of a run of ``n`` agents (its roster of ``n`` ids, 3 detections)."""
    rng = np.random.default_rng(1)
    return Sense(header=Header("world", step, step * 0.5), agent="uav_3", state=rng.normal(size=4),
                 footprint=_footprint("uav_3", step, rng), detections=_detections("uav_3", step, 3, rng),
                 roster=_ids(n))


def truth(n: int, step: int = 1234) -> Truth:
    """A Truth of ``n`` agents (a footprint and two detections each) and 20 targets."""
    rng = np.random.default_rng(1)
    ids = _ids(n)
    return Truth(header=Header("world", step, step * 0.5), agent_states={a: rng.normal(size=4) for a in ids},
                 target_states={t: rng.normal(size=4) for t in range(20)},
                 footprints=tuple(_footprint(a, step, rng) for a in ids), roster=ids, silent=(), lost=(),
                 detection_truth={a: (1, -1) for a in ids})


def held_share(n_tracks: int) -> Share:
    """An agent's Share in a run of 20 agents with repair: held masks of its 19 peers."""
    s = share(n_tracks)
    return dataclasses.replace(s, held=tuple((a, (1 << 62) - 1) for a in _ids(20) if a != "uav_3"), nis=(0.5, 1.0))


def median_us(fn: Callable[[], Any], batches: int, batch: int) -> float:
    """Median wall time of one ``fn()`` call in microseconds."""
    fn()
    times = []
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(batches):
            t0 = time.perf_counter()
            for _ in range(batch):
                fn()
            times.append((time.perf_counter() - t0) / batch)
    finally:
        if was_enabled:
            gc.enable()
    return statistics.median(times) * 1e6


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--batches", type=int, default=200, help="timed batches per case")
    ap.add_argument("--batch", type=int, default=50, help="calls per batch")
    ap.add_argument("--peers", type=int, default=19, help="peers' shares decoded per step")
    args = ap.parse_args(argv)
    if args.batches < 1 or args.batch < 1 or args.peers < 1:
        ap.error("--batches, --batch and --peers must be >= 1")
    for name, msg in cases().items():
        kind = codec.kind_of(msg)
        payload = codec.encode(msg)
        reps = max(1, args.batch // 10) if kind == "map" else args.batch
        enc = median_us(lambda: codec.encode(msg), args.batches, reps)
        dec = median_us(lambda: codec.decode(payload, kind), args.batches, reps)
        print(json.dumps({"case": name, "kind": kind, "bytes": len(payload), "encode_us": round(enc, 2),
                          "decode_us": round(dec, 2)}), flush=True)
    # what the world and an agent encode each step: a Sense with the N-id roster, a Truth of N
    # agents, Shares with 0/4/20 tracks and 19 held masks, and the receiver's decode of each
    for name, msg in (("sense_roster_20", roster_sense(20)), ("sense_roster_100", roster_sense(100)),
                      ("truth_100", truth(100)), *((f"share_{n}_held_19", held_share(n)) for n in (0, 4, 20))):
        kind = codec.kind_of(msg)
        enc = median_us(lambda: codec.encode(msg), args.batches, args.batch)
        payload = codec.encode(msg)
        dec = median_us(lambda: codec.decode(payload, kind), args.batches, args.batch)
        print(json.dumps({"case": f"encode_{name}", "kind": kind, "bytes": len(payload),
                          "encode_us": round(enc, 2), "decode_us": round(dec, 2)}),
              flush=True)
    # and a step of a swarm of 100 tracking 100 targets: 99 peers' shares of ~90 tracks each
    for n_tracks, peers in ((0, args.peers), (4, args.peers), (20, args.peers), (90, 99)):
        reps = max(1, args.batch // peers)
        payloads = [codec.encode(share(n_tracks, n_det=i % 3, seed=i, sender=f"uav_{i}")) for i in range(peers)]
        one = median_us(lambda: [codec.decode(p, "share") for p in payloads], args.batches, reps)
        many = median_us(lambda: codec.decode_many(payloads, "share"), args.batches, reps)
        print(json.dumps({"case": f"peers_{n_tracks}", "peers": peers,
                          "bytes": round(sum(map(len, payloads)) / peers),
                          "decode_us": round(one / peers, 2), "decode_many_us": round(many / peers, 2)}),
              flush=True)


if __name__ == "__main__":
    main()
