"""``swarmtrack sweep``: the grid of full decentralised runs, each a ``swarmtrack run`` process."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import threading
from pathlib import Path

from experiments.launcher import Terminated, signals_held, sigterm_raises
from experiments.sweep import RunCell, SweepSpec, load_sweep, run_sweep, summarise_sweep, sweep_from_values

# a launcher told to stop ends its children within its own grace time (5 s + 5 s)
LAUNCHER_STOP_WAIT_S = 30.0


class CellRunner:
    """Runs each cell as its own ``swarmtrack run`` process (its own router, world and agents).

    :meth:`interrupt` (called by :func:`~experiments.sweep.run_sweep` when the sweep is
    interrupted) asks every running launcher to stop with SIGTERM, so that each ends its
    own children, and starts no more runs.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: set[subprocess.Popen] = set()
        self._stopped = False

    def __call__(self, cell: RunCell) -> Path:
        cmd = [sys.executable, "-m", "experiments", "run", "--no-progress", "--no-plots",
               "--agents", str(cell.agents), "--loss", repr(cell.loss), "--seed", str(cell.seed),
               "--out", str(cell.run_dir), "--run", cell.name]
        if cell.scenario is not None:
            cmd += ["--scenario", str(cell.scenario)]
        if cell.steps is not None:
            cmd += ["--steps", str(cell.steps)]
        with self._lock:
            if self._stopped:
                raise RuntimeError(f"run {cell.name} not started: the sweep was interrupted")
            cell.run_dir.mkdir(parents=True, exist_ok=True)
            with open(cell.run_dir / "launcher.log", "wb") as log:
                proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            self._running.add(proc)
        try:
            code = proc.wait()
        except BaseException:
            # interrupted while waiting (Ctrl-C, SIGTERM): the launcher must not be orphaned
            with signals_held():
                self._stop(proc)
            raise
        finally:
            with self._lock:
                self._running.discard(proc)
        if code != 0:
            tail = (cell.run_dir / "launcher.log").read_text(errors="replace").splitlines()[-5:]
            raise RuntimeError(f"run {cell.name} exited with {code}: " + " | ".join(tail))
        return cell.run_dir

    def interrupt(self) -> None:
        with self._lock:
            self._stopped = True
            running = list(self._running)
        with signals_held():
            for proc in running:
                self._stop(proc)

    @staticmethod
    def _stop(proc: subprocess.Popen) -> None:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=LAUNCHER_STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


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
    try:
        with sigterm_raises():
            rows = run_sweep(spec, out, CellRunner(), jobs=args.jobs if not args.spec else None)
    except (KeyboardInterrupt, Terminated) as exc:
        why = "Ctrl-C" if isinstance(exc, KeyboardInterrupt) else "SIGTERM"
        print(f"swarmtrack sweep: interrupted ({why}); running runs ended, finished ones kept in {out} "
              "(run the same command again to resume)", file=sys.stderr)
        return 1
    paths = summarise_sweep(rows, out, spec.metrics)
    failed = [r["run"] for r in rows if r.get("status") == "failed"]
    for p in paths:
        print(p)
    if failed:
        print(f"swarmtrack sweep: {len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
