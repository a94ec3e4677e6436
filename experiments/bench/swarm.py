"""``swarmtrack bench swarm``: lockstep runtime speed against a bare Zenoh exchange.

For each N: one lockstep run at 160x100 with N agents and N targets (no plots), then N
bare processes exchanging messages of the run's measured share size all-to-all through
the same kind of router. Prints one JSON line per N.

Besides the speed, each line carries the run's CPU figures (``summary.json``'s ``cpu``,
measured by the launcher from ``/proc`` over the steady 10-90 % window of the run):
CPU milliseconds per step of one agent process, of the world, of the launcher (router and
recorder; ``launcher_threads_ms_per_step`` splits it by thread: Zenoh's ``tx``/``rx``/``acc``
pools routing the messages, ``python`` the recorder's callback thread, ``loop`` the run loop), their total, how many cores were busy, and ``cpu_bound_steps_per_s``: the rate
at which the machine's cores would be saturated by that total -- the ceiling for this
code on this machine, however well the processes were scheduled.

Each line also says whether the run was ``exact`` (``summary.json``'s ``exact``: nothing made
it depend on timing) with ``map_digests`` (how many different final knowledge maps the agents
hold: 1 when all agree) and ``agents_lost`` (agents that left the roster or answered no final
map query), ``launch_s`` (seconds from the launcher's start to the first step: the processes'
start-up, the run record's ``launch_s``) and the agent processes' resident
memory at the end of the steady window (``agent_rss_mib``: median over the agents,
``agent_rss_max_mib``, ``agent_anon_mib``: the private anonymous part, what one more agent
costs, from ``/proc/<pid>/status``; and ``agent_pss_mib``, the proportional set size from
``/proc/<pid>/smaps_rollup``: shared pages split among the processes using them; ``summary.json``'s ``cpu``).
``--steps`` takes one count for every N or one per N (``--n 50,100 --steps 40,20``).

With ``--secure`` each N is measured twice, plain then secure (``RunOptions.secure``: mutual
TLS and the router's access rules; the bare exchange over mutual TLS too, certificates in a
temporary directory), one line each with ``"secure"`` false/true: the cost of TLS per step is
the difference of their ``total_ms_per_step`` (and of ``1 / steps_per_s``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

from common.config import load_scenario
from common.session import MeshConfig, free_port, open_session, tls_files_in
from experiments.run.launcher import ZENOH_RUNTIME_LEAN, RunOptions, launch

DEFAULT = Path(__file__).parents[1] / "scenarios" / "default.toml"


def bare_rounds_per_s(n: int, rounds: int, n_bytes: int, tls_dir: Path | None = None) -> float:
    """All-to-all rounds per second of n processes through one Python router (over mutual TLS
    with the certificates ``p0``.. and ``router`` of ``tls_dir`` if given)."""
    port = free_port()
    endpoint = f"{'tcp' if tls_dir is None else 'tls'}/127.0.0.1:{port}"
    run = f"bare{port}"
    router = MeshConfig(mode="router", listen=(endpoint,),
                        tls=None if tls_dir is None else tls_files_in(tls_dir, "router"))
    with open_session(router):
        env = dict(os.environ, ZENOH_RUNTIME=os.environ.get("ZENOH_RUNTIME", ZENOH_RUNTIME_LEAN))
        tls_args = [] if tls_dir is None else ["--tls-dir", str(tls_dir)]
        procs = [subprocess.Popen([sys.executable, "-m", "experiments.bench.bare_peer", "--id", f"p{i}", "--n", str(n),
                                   "--rounds", str(rounds), "--bytes", str(n_bytes), "--run", run,
                                   "--connect", endpoint, *tls_args], stdout=subprocess.PIPE, text=True, env=env)
                 for i in range(n)]
        try:
            outs = [p.communicate(timeout=300)[0] for p in procs]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
    elapsed = []
    for out in outs:
        line = json.loads(out.strip().splitlines()[-1])
        if "error" in line:
            raise RuntimeError(line["error"])
        elapsed.append(line["elapsed_s"])
    return rounds / max(elapsed)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarmtrack bench swarm", description=__doc__, allow_abbrev=False)
    p.add_argument("--n", default="4,8,20", help="team sizes")
    p.add_argument("--steps", default="300", help="steps per run: one count, or one per team size")
    p.add_argument("--rounds", type=int, default=1000)
    p.add_argument("--secure", action="store_true",
                   help="for each N, a plain and a secure (mutual TLS, access rules) line")
    args = p.parse_args(argv)
    try:
        ns = [int(x) for x in args.n.split(",")]
        steps = [int(x) for x in args.steps.split(",")]
    except ValueError:
        p.error(f"--n and --steps take comma-separated integers (got --n {args.n!r} --steps {args.steps!r})")
    if len(steps) == 1:
        steps *= len(ns)
    if len(steps) != len(ns) or min(ns) < 1 or min(steps) < 10:
        p.error(f"--steps: one count >= 10, or one per team size of --n (got --n {args.n} --steps {args.steps})")
    base = load_scenario(DEFAULT)
    for n, n_steps in zip(ns, steps):
        for secure in ((False, True) if args.secure else (False,)):
            print(json.dumps(bench_line(base, n, n_steps, args.rounds, secure, args.secure)), flush=True)
    return 0


def bench_line(base, n: int, steps: int, rounds: int, secure: bool, say_secure: bool) -> dict:
    """One JSON line: a lockstep run of ``n`` agents and the bare exchange at its share size."""
    sc = base.with_overrides(agents=n, targets=n, steps=steps, seed=1)
    with tempfile.TemporaryDirectory() as tmp:
        run = f"bench-n{n}-{int(time.time())}"
        summary = launch(RunOptions(scenario=sc, run=run, out_dir=Path(tmp) / run, progress=False,
                                    plots=False, secure=secure))
    share_bytes = summary["share_bytes_per_agent_step"]
    with (tempfile.TemporaryDirectory(prefix="swarmtrack-certs-") if secure else nullcontext()) as certs:
        tls_dir = None
        if certs is not None:
            from experiments.fleet.certs import init_ca, issue

            tls_dir = Path(certs) / "fleet"
            init_ca(tls_dir)
            issue(tls_dir, [*(f"p{i}" for i in range(n)), "router"])
        bare = bare_rounds_per_s(n, rounds, int(round(share_bytes)), tls_dir)
    steps_per_s = summary["steps_per_s"]
    line = {"n": n, "grid": "160x100", "steps": steps}
    if say_secure:
        line["secure"] = secure
    digests = summary.get("map_digests") or {}
    line.update({"steps_per_s": steps_per_s, "exact": summary.get("exact"),
                 "map_digests": len(set(digests.values())),
                 "agents_lost": len({d["agent"] for d in summary.get("lost_agents") or []}
                                    | (set(sc.agent_ids()) - set(digests))),
                 "launch_s": round(summary["launch_s"], 2),
                 "bare_rounds_per_s": round(bare, 1),
                 "ratio": round(steps_per_s / bare, 3), "share_bytes_per_agent_step": round(share_bytes, 1)})
    cpu = summary.get("cpu") or {}
    if cpu:
        line.update({k: cpu[k] for k in ("agent_ms_per_step", "world_ms_per_step", "launcher_ms_per_step",
                                         "total_ms_per_step", "cores_busy")})
        line["cpu_bound_steps_per_s"] = round(1e3 * cpu["cores"] / cpu["total_ms_per_step"], 1)
        line.update({k: cpu[k] for k in ("agent_rss_mib", "agent_rss_max_mib", "agent_anon_mib", "agent_pss_mib",
                                         "launcher_threads_ms_per_step") if k in cpu})
    return line
