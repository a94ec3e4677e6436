"""``swarmtrack sweep``: the grid of full decentralised runs, each a ``swarmtrack run`` process."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from experiments.sweep import RunCell, SweepSpec, load_sweep, run_sweep, summarise_sweep, sweep_from_values


def run_cell(cell: RunCell) -> Path:
    """One cell as its own ``swarmtrack run`` process (its own router, world and agents)."""
    cmd = [sys.executable, "-m", "experiments", "run", "--no-progress", "--no-plots",
           "--agents", str(cell.agents), "--loss", repr(cell.loss), "--seed", str(cell.seed),
           "--out", str(cell.run_dir), "--run", cell.name]
    if cell.scenario is not None:
        cmd += ["--scenario", str(cell.scenario)]
    if cell.steps is not None:
        cmd += ["--steps", str(cell.steps)]
    cell.run_dir.mkdir(parents=True, exist_ok=True)
    with open(cell.run_dir / "launcher.log", "wb") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    if proc.returncode != 0:
        tail = (cell.run_dir / "launcher.log").read_text(errors="replace").splitlines()[-5:]
        raise RuntimeError(f"run {cell.name} exited with {proc.returncode}: " + " | ".join(tail))
    return cell.run_dir


def spec_from_args(args: argparse.Namespace) -> SweepSpec:
    if args.spec:
        return load_sweep(args.spec)
    if not args.agents or not args.loss or not args.seeds:
        raise SystemExit("swarmtrack sweep: give --agents, --loss and --seeds, or --spec FILE")
    return sweep_from_values(args.agents, args.loss, args.seeds, scenario=args.scenario, steps=args.steps,
                             jobs=args.jobs)


def sweep_main(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)
    out = Path(args.out)
    rows = run_sweep(spec, out, run_cell, jobs=args.jobs if not args.spec else None)
    paths = summarise_sweep(rows, out, spec.metrics)
    failed = [r["run"] for r in rows if r.get("status") == "failed"]
    for p in paths:
        print(p)
    if failed:
        print(f"swarmtrack sweep: {len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
