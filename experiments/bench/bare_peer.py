"""One process of the bare all-to-all exchange used by ``swarmtrack bench swarm``.

Each of N processes publishes one message of a fixed size per round and waits for the
round's messages of the N-1 others before the next round: the ceiling that the lockstep
runtime is compared against (same router, same message size, no models).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh

from common import keys
from common.session import MeshConfig, open_session, tls_files_in


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bench.bare_peer", allow_abbrev=False)
    p.add_argument("--id", required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--rounds", type=int, required=True)
    p.add_argument("--bytes", type=int, required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--tls-dir", default=None, help="mutual TLS with this fleet directory's files for --id")
    args = p.parse_args(argv)
    prefix = keys.run_prefix(args.run)
    counts: dict[int, int] = {}
    alive: set[str] = set()
    cond = threading.Condition()

    def on_msg(sample: zenoh.Sample) -> None:
        r = int.from_bytes(sample.payload.to_bytes()[:4], "little")
        with cond:
            counts[r] = counts.get(r, 0) + 1
            cond.notify()

    def on_alive(sample: zenoh.Sample) -> None:
        with cond:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(str(sample.key_expr))
            cond.notify()

    pad = b"\0" * max(0, args.bytes - 4)
    tls = None if args.tls_dir is None else tls_files_in(args.tls_dir, args.id)
    with open_session(MeshConfig(mode="client", connect=(args.connect,), tls=tls)) as s:
        sub = s.declare_subscriber(f"{prefix}/bare/*/msg", on_msg)
        pub = s.declare_publisher(f"{prefix}/bare/{args.id}/msg", congestion_control=zenoh.CongestionControl.BLOCK)
        live_sub = s.liveliness().declare_subscriber(f"{prefix}/alive/*", on_alive, history=True)
        token = s.liveliness().declare_token(keys.alive(args.run, args.id))
        with cond:
            if not cond.wait_for(lambda: len(alive) >= args.n, timeout=60):
                print(json.dumps({"error": "peers did not come alive"}))
                return 1
        time.sleep(0.2)
        t0 = time.perf_counter()
        for r in range(args.rounds):
            pub.put(r.to_bytes(4, "little") + pad)
            with cond:
                # own message comes back too (same key space): n per round
                if not cond.wait_for(lambda: counts.get(r, 0) >= args.n, timeout=10):
                    print(json.dumps({"error": f"round {r} incomplete"}))
                    return 1
                counts.pop(r - 2, None)
        elapsed = time.perf_counter() - t0
        # linger so that the others can finish their last round
        time.sleep(0.5)
        token.undeclare()
        live_sub.undeclare()
        sub.undeclare()
    print(json.dumps({"id": args.id, "rounds": args.rounds, "elapsed_s": elapsed}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
