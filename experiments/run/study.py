"""``swarmtrack sweep``: the grid of full decentralised runs, each a ``swarmtrack run`` process;
``swarmtrack study NAME``: a built-in sweep (``experiments/studies/NAME.toml``) and its figure."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import subprocess
import sys
import threading
from pathlib import Path

from common.config import dump_scenario
from experiments.run.launcher import Terminated, interrupted_exit_code, signals_held, sigterm_raises
from experiments.run.sweep import (RunCell, SweepChanged, SweepSpec, aggregate, load_sweep, paired_differences,
                                   paired_table, plot_study, run_sweep, seeds_for_targets, seeds_table,
                                   summarise_sweep, sweep_from_values, write_sweep_csv)

STUDIES = Path(__file__).resolve().parents[1] / "studies"

REDO_HINT = ("nothing was run; give another --out, or --redo-changed to run those again (their run files are "
             "replaced)")

# a launcher told to stop ends its children within its own grace time (5 s + 5 s)
LAUNCHER_STOP_WAIT_S = 30.0


class CellRunner:
    """Runs each cell as its own ``swarmtrack run`` process (its own router, world and agents).

    :meth:`interrupt` (called by :func:`~experiments.run.sweep.run_sweep` when the sweep is
    interrupted) asks every running launcher to stop with SIGTERM, so that each ends its
    own children, and starts no more runs.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: set[subprocess.Popen] = set()
        self._stopped = False

    def __call__(self, cell: RunCell) -> Path:
        cmd = [sys.executable, "-m", "experiments", "run", "--no-progress", "--no-plots",
               "--out", str(cell.run_dir), "--run", cell.name]
        if cell.variant.fields:
            # the cell's whole scenario (checked when the sweep was read) as a file of its own:
            # command-line overrides would undo what the variant sets (e.g. comm.loss)
            scenario = cell.run_dir / "cell.toml"
            cmd += ["--scenario", str(scenario)]
        else:
            scenario = None
            cmd += ["--agents", str(cell.agents), "--loss", repr(cell.loss), "--seed", str(cell.seed)]
            if cell.scenario is not None:
                cmd += ["--scenario", str(cell.scenario)]
            if cell.steps is not None:
                cmd += ["--steps", str(cell.steps)]
        if cell.in_process:
            cmd += ["--in-process"]
        with self._lock:
            if self._stopped:
                raise RuntimeError(f"run {cell.name} not started: the sweep was interrupted")
            cell.run_dir.mkdir(parents=True, exist_ok=True)
            if scenario is not None:
                dump_scenario(cell.resolve(), scenario)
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
            rows = run_sweep(spec, out, CellRunner(), jobs=args.jobs if not args.spec else None,
                             progress=not args.no_progress, redo_changed=args.redo_changed)
    except SweepChanged as exc:
        print(f"swarmtrack sweep: {exc}\n{REDO_HINT}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Terminated) as exc:
        why = "Ctrl-C" if isinstance(exc, KeyboardInterrupt) else "SIGTERM"
        print(f"swarmtrack sweep: interrupted ({why}); running runs ended, finished ones kept in {out} "
              "(run the same command again to resume)", file=sys.stderr)
        return interrupted_exit_code(signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM)
    paths = summarise_sweep(rows, out, spec.metrics, spec.baseline)
    for p in paths:
        print(p)
    report(rows, spec, out, args.target_ci)
    failed = [r["run"] for r in rows if r.get("status") == "failed"]
    if failed:
        print(f"swarmtrack sweep: {len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def report(rows: list[dict], spec: SweepSpec, out: Path, target_ci: dict[str, float] | None,
           prefix: str = "") -> None:
    """Print the paired differences from the baseline (the table of
    :func:`~experiments.run.sweep.paired_table`) and, with ``target_ci`` (metric -> 95 %
    half-width), the seeds each metric needs, estimated from these runs, also written to
    ``<prefix>seeds_needed.csv``."""
    paired = paired_differences(rows, spec.metrics, spec.baseline)
    if paired:
        print(paired_table(paired, spec.metrics, spec.baseline))
    if target_ci:
        unknown = [m for m in target_ci if m not in spec.metrics]
        if unknown:
            print(f"--target-ci: {', '.join(unknown)} not among the sweep's metrics ({', '.join(spec.metrics)})",
                  file=sys.stderr)
        seeds = seeds_for_targets(rows, {m: h for m, h in target_ci.items() if m in spec.metrics}, spec.baseline)
        if seeds:
            print(seeds_table(seeds))
            print(write_sweep_csv(seeds, out / f"{prefix}seeds_needed.csv"))


def _counted(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def study_title(name: str, spec: SweepSpec, agg: list[dict]) -> str:
    """The study figure's title: the seeds each point really averages (the finished runs of its
    cell: fewer than asked where runs failed), the team sizes and the steps."""
    asked = len(spec.seeds)
    runs = sorted({int(r["runs"]) for r in agg})
    if not runs:
        seeds = "no finished run"
    elif runs == [asked]:
        seeds = f"{_counted(asked, 'seed')} per point"
    else:
        got = str(runs[0]) if len(runs) == 1 else f"{runs[0]}-{runs[-1]}"
        seeds = f"{got} of {_counted(asked, 'seed')} per point (failed runs left out)"
    agents = ", ".join(str(n) for n in spec.agents)
    parts = [seeds, f"{agents} agent{'' if spec.agents == (1,) else 's'}"]
    if spec.steps is not None:
        parts.append(_counted(spec.steps, "step"))
    return f"{name}: {', '.join(parts)} (mean, 95 % CI)"


def builtin_studies() -> list[str]:
    """The names of the built-in studies (``experiments/studies/*.toml``)."""
    return sorted(p.stem for p in STUDIES.glob("*.toml"))


def study_main(args: argparse.Namespace) -> int:
    """Run a built-in study (resumable, as a sweep) and write ``study_<name>.csv`` (mean and
    95 % CI per loss and variant), ``study_<name>_paired.csv`` (the paired differences from the
    baseline) and ``study_<name>.png`` (a row per metric: means, differences); print the
    differences (and with ``--target-ci`` the seeds needed)."""
    names = builtin_studies()
    if args.name not in names:
        print(f"swarmtrack study: no built-in study {args.name!r} (built-in: {', '.join(names)})", file=sys.stderr)
        return 2
    spec = load_sweep(STUDIES / f"{args.name}.toml")
    changes: dict = {}
    if args.seeds is not None:
        changes["seeds"] = tuple(range(1, args.seeds + 1))
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.loss is not None:
        changes["loss"] = tuple(sorted(args.loss))
    if args.jobs is not None:
        changes["jobs"] = args.jobs
    spec = dataclasses.replace(spec, **changes)
    out = Path(args.out or f"runs/study_{args.name}")
    try:
        with sigterm_raises():
            rows = run_sweep(spec, out, CellRunner(), progress=not args.no_progress, redo_changed=args.redo_changed)
    except SweepChanged as exc:
        print(f"swarmtrack study: {exc}\n{REDO_HINT}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Terminated) as exc:
        print(f"swarmtrack study: interrupted; finished runs kept in {out} (run it again to resume)", file=sys.stderr)
        return interrupted_exit_code(signal.SIGINT if isinstance(exc, KeyboardInterrupt) else signal.SIGTERM)
    agg = aggregate(rows, spec.metrics)
    paired = paired_differences(rows, spec.metrics, spec.baseline)
    paths = [write_sweep_csv(rows, out / "sweep.csv"), write_sweep_csv(agg, out / f"study_{args.name}.csv"),
             write_sweep_csv(paired, out / f"study_{args.name}_paired.csv"),
             plot_study(agg, out / f"study_{args.name}.png", spec.metrics, study_title(args.name, spec, agg),
                        paired or None, spec.baseline)]
    for p in paths:
        print(p)
    report(rows, spec, out, args.target_ci, prefix=f"study_{args.name}_")
    failed = [r["run"] for r in rows if r.get("status") == "failed"]
    if failed:
        print(f"swarmtrack study: {len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
