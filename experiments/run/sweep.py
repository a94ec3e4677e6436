"""Parameter sweeps over team size, message loss and seeds: the pure parts and the runner.

A sweep is a :class:`SweepSpec`; :func:`cells` expands it into one :class:`RunCell` per
``(agents, loss, seed)`` with a stable run name (``n4_loss0.2_s3``); :func:`run_sweep`
runs the cells through an injected ``run_one(cell) -> run folder`` (the launcher starts
``swarmtrack run ...`` as a subprocess), skipping any cell whose run folder already holds a
``summary.json`` of the very scenario the cell would run now (resume; a finished run of
another scenario is refused, or redone with ``redo_changed``: :class:`SweepChanged`);
:func:`aggregate` gives mean and 95 % confidence interval per ``(agents, loss)``, within each
metric's range (``METRIC_RANGES``); :func:`paired_differences` each cell's difference from its
:class:`Baseline` over the same seeds with its 95 % paired interval; :func:`write_sweep_csv`
and :func:`plot_sweep` write the results.

Sweep TOML file (paths relative to the file's folder)::

    [sweep]
    scenario = "scenarios/default.toml"   # optional; default: the built-in scenario
    agents = [2, 4, 8]
    loss = [0.0, 0.1, 0.3]
    seeds = 5                            # a count (seeds 1..5) or a list [1, 2, 7]
    steps = 300                          # optional override
    jobs = 2                             # optional, runs at once
    metrics = ["coverage_final"]         # optional, summary fields to aggregate
    in_process = true                    # optional: each cell as `swarmtrack run --in-process`
    baseline = { variant = "plain" }     # optional: what differences are taken from (default:
                                         # the lowest loss, same variant; or { loss = 0.2 })

    [[sweep.variants]]                   # optional: more axes, each a named set of scenario
    name = "ge_b5_repair"                # fields merged over the cell's scenario ("{loss}": the
    comm = { loss = 0.0, burst = { mean_loss = "{loss}", burst_steps = 5 }, repair = true }  # cell's loss)

Cells are every (agents, loss, variant, seed); without variants there is one, ``base``, that
changes nothing. A variant's fields are checked like a scenario file's, before any run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import threading
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from common.config import Scenario, ScenarioError, load_scenario, parse_scenario, scenario_to_dict
from experiments.catalog import DEFAULT_SCENARIO
from experiments.analysis.intervals import excludes_zero, interval95, paired_interval, seeds_needed
from experiments.analysis.metrics import write_rows_csv
from experiments.run.runfolder import clear_run_files

DEFAULT_METRICS = ("coverage_final", "mission_achievement_mean", "tracking_rmse_m", "ospa_mean",
                   "gospa_mean", "nees_mean", "map_divergence_mean", "messages_per_agent_step",
                   "bytes_per_agent_step", "near_misses", "nfz_steps", "missed_deadlines")

# the values a metric can take: its 95 % interval is clipped to them (metrics not named here are
# not clipped); clipping to where the true mean must lie cannot exclude it, so the interval's
# coverage is at least the t-interval's
METRIC_RANGES: dict[str, tuple[float, float]] = {
    "coverage_final": (0.0, 1.0),  # a fraction of the region's cells
    **{name: (0.0, math.inf) for name in (
        "tracking_rmse_m", "ospa_mean", "gospa_mean", "nees_mean", "nis_mean", "map_divergence_mean",
        "map_divergence_final", "messages_per_agent_step", "bytes_per_agent_step", "share_bytes_per_agent_step",
        "near_misses", "nfz_steps", "missed_deadlines", "time_to_first_detection_mean_s", "min_separation_m",
        "false_tracks_mean", "missed_targets_mean", "identity_switches", "gospa_agent_mean",
        "time_to_first_track_mean_s", "wall_s", "steps_per_s", "launch_s")},
}


class SweepError(ScenarioError):
    """A sweep definition that cannot run: names the source, the field and the value."""


BASE_VARIANT = "base"


@dataclass(frozen=True)
class Variant:
    """A named set of scenario fields merged over a sweep's base scenario.

    Attributes
    ----------
    name : str
        A plain name (letters, digits, ``_``, ``-``, ``.``): in run names and plot legends.
    fields : dict
        Tables and values as a scenario file writes them (``{"comm": {"repair": True}}``).
    """

    name: str = BASE_VARIANT
    fields: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Baseline:
    """What each cell of a sweep is compared with, seed by seed.

    The baseline of the cell ``(agents, loss, variant)`` is the cell ``(agents, loss or
    self.loss, variant or self.variant)``: with neither set, the same team size and variant at
    the sweep's lowest loss (loss 0 in a sweep that has it); with ``variant``, that variant at
    the same loss (repair against none); with both, that one cell of each team size.

    Attributes
    ----------
    loss : float or None
        The baseline's loss, one of the sweep's; None: the lowest unless ``variant`` is set,
        then the cell's own.
    variant : str or None
        The baseline's variant, one of the sweep's; None: the cell's own.
    """

    loss: float | None = None
    variant: str | None = None

    def of(self, loss: float, variant: str, lowest_loss: float) -> tuple[float, str]:
        """The ``(loss, variant)`` a cell at ``loss`` of ``variant`` is compared with."""
        base_loss = self.loss if self.loss is not None else (loss if self.variant is not None else lowest_loss)
        return float(base_loss), self.variant if self.variant is not None else variant

    def describe(self, lowest_loss: float | None = None) -> str:
        """``from loss 0 (same team size and variant)``, ``from variant bernoulli (same team
        size and loss)``, ...; ``lowest_loss``: the sweep's, said when the baseline is it."""
        loss = self.loss if self.loss is not None else (lowest_loss if self.variant is None else None)
        loss = None if loss is None else _loss_text(loss)
        if self.variant is None:
            return f"from {f'loss {loss}' if loss is not None else 'the lowest loss'} (same team size and variant)"
        if loss is None:
            return f"from variant {self.variant} (same team size and loss)"
        return f"from variant {self.variant} at loss {loss} (same team size)"


@dataclass(frozen=True)
class SweepSpec:
    """What to sweep.

    Attributes
    ----------
    agents : team sizes, each >= 1
    loss : message loss probabilities, each in [0, 1]
    seeds : the seeds every (agents, loss) cell is run with
    scenario : base scenario file, or None for the built-in default
    steps : steps override, or None for the scenario's
    jobs : runs at once
    metrics : summary fields to aggregate
    variants : the named variants every (agents, loss) is run with
    in_process : each cell as ``swarmtrack run --in-process``
    baseline : what each cell's paired differences are taken from
    """

    agents: tuple[int, ...]
    loss: tuple[float, ...]
    seeds: tuple[int, ...]
    scenario: Path | None = None
    steps: int | None = None
    jobs: int = 1
    metrics: tuple[str, ...] = DEFAULT_METRICS
    variants: tuple[Variant, ...] = (Variant(),)
    in_process: bool = False
    baseline: Baseline = Baseline()


@dataclass(frozen=True)
class RunCell:
    """One run of a sweep; ``run_dir`` is where ``run_one`` must put the run's folder."""

    name: str
    agents: int
    loss: float
    seed: int
    scenario: Path | None
    steps: int | None
    run_dir: Path
    variant: Variant = Variant()
    in_process: bool = False

    def overrides(self) -> dict[str, Any]:
        """Keyword arguments of :meth:`common.config.Scenario.with_overrides`."""
        return {"agents": self.agents, "loss": self.loss, "seed": self.seed, "steps": self.steps}

    def resolve(self) -> Scenario:
        """The cell's scenario: the base file (or the default) with the cell's overrides (team
        size, loss, seed, steps), then the variant's fields merged over it (``"{loss}"`` in
        them standing for the cell's loss)."""
        return with_variant(base_scenario(self.scenario).with_overrides(**self.overrides()), self.variant,
                            loss=self.loss)


def base_scenario(path: Path | None) -> Scenario:
    """A sweep's base scenario: its file, else the built-in default (as ``swarmtrack run`` reads it)."""
    return load_scenario(path if path is not None else DEFAULT_SCENARIO)


def _merged(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


LOSS_PLACEHOLDER = "{loss}"


def _substituted(fields: Any, loss: float) -> Any:
    if isinstance(fields, dict):
        return {k: _substituted(v, loss) for k, v in fields.items()}
    if isinstance(fields, list):
        return [_substituted(v, loss) for v in fields]
    return float(loss) if fields == LOSS_PLACEHOLDER else fields


def with_variant(base: Scenario, variant: Variant, source: str | None = None, loss: float | None = None) -> Scenario:
    """``base`` with the variant's fields merged over it, ``"{loss}"`` replaced by ``loss``
    (e.g. ``comm = { loss = 0.0, burst = { mean_loss = "{loss}", burst_steps = 5 } }``: the
    sweep's loss axis as a Gilbert-Elliott mean loss), checked as a scenario file is (a bad
    field raises ScenarioError naming ``source`` -- default ``variant <name>`` -- and the field)."""
    if not variant.fields:
        return base
    fields = _substituted(variant.fields, base.comm.loss if loss is None else loss)
    return parse_scenario(_merged(scenario_to_dict(base), fields), source or f"variant {variant.name!r}")


# --------------------------------------------------------------------------- building


def _ints(source: str, name: str, v: Any, lo: int) -> tuple[int, ...]:
    if isinstance(v, int) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, (list, tuple)) or not v or any(
            isinstance(e, bool) or not isinstance(e, int) for e in v):
        raise SweepError(source, name, "must be an integer or a non-empty list of integers", v)
    bad = [e for e in v if e < lo]
    if bad:
        raise SweepError(source, name, f"values must be >= {lo}", bad[0])
    if len(set(v)) != len(v):
        raise SweepError(source, name, "values must be unique", list(v))
    return tuple(sorted(int(e) for e in v))


def _losses(source: str, v: Any) -> tuple[float, ...]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, (list, tuple)) or not v or any(
            isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
        raise SweepError(source, "loss", "must be a number or a non-empty list of numbers", v)
    bad = [e for e in v if not (math.isfinite(e) and 0.0 <= e <= 1.0)]
    if bad:
        raise SweepError(source, "loss", "values must be probabilities in [0, 1]", bad[0])
    if len({float(e) for e in v}) != len(v):
        raise SweepError(source, "loss", "values must be unique", list(v))
    return tuple(sorted(float(e) for e in v))


def _seeds(source: str, v: Any) -> tuple[int, ...]:
    if isinstance(v, int) and not isinstance(v, bool):
        if v < 1:
            raise SweepError(source, "seeds", "a seed count must be >= 1", v)
        return tuple(range(1, v + 1))
    if not isinstance(v, (list, tuple)):
        raise SweepError(source, "seeds", "must be a count or a non-empty list of integers", v)
    return _ints(source, "seeds", list(v), lo=0)


def _parse_list(source: str, name: str, text: str, kind: type) -> list:
    try:
        return [kind(part) for part in text.split(",") if part.strip()]
    except ValueError:
        kind_name = "integers" if kind is int else "numbers"
        raise SweepError(source, name, f"must be a comma-separated list of {kind_name}", text) from None


def sweep_from_values(agents: Any, loss: Any, seeds: Any, scenario: str | Path | None = None,
                      steps: int | None = None, jobs: int = 1,
                      metrics: Sequence[str] | None = None, source: str = "command line") -> SweepSpec:
    """A validated :class:`SweepSpec` from CLI-style values.

    ``agents`` and ``loss`` are lists or comma-separated strings (``"2,4,8"``); ``seeds`` is
    a count (``5`` -> seeds 1..5), a list, or a string (``"5"`` or ``"1,2,7"``).
    """
    if isinstance(agents, str):
        agents = _parse_list(source, "agents", agents, int)
    if isinstance(loss, str):
        loss = _parse_list(source, "loss", loss, float)
    if isinstance(seeds, str):
        parts = _parse_list(source, "seeds", seeds, int)
        seeds = parts[0] if len(parts) == 1 and "," not in seeds else parts
    path = None
    if scenario is not None:
        path = Path(scenario)
        if not path.is_file():
            raise SweepError(source, "scenario", "names no readable file", str(scenario))
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise SweepError(source, "steps", "must be an integer >= 1", steps)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise SweepError(source, "jobs", "must be an integer >= 1", jobs)
    if metrics is None:
        metric_names = DEFAULT_METRICS
    else:
        if isinstance(metrics, str) or not all(isinstance(m, str) and m for m in metrics) or not metrics:
            raise SweepError(source, "metrics", "must be a non-empty list of summary field names", metrics)
        metric_names = tuple(metrics)
    return SweepSpec(agents=_ints(source, "agents", agents, lo=1), loss=_losses(source, loss),
                     seeds=_seeds(source, seeds), scenario=path, steps=steps, jobs=jobs,
                     metrics=metric_names)


_SWEEP_KEYS = ("scenario", "agents", "loss", "seeds", "steps", "jobs", "metrics", "variants", "in_process",
               "baseline")
_VARIANT_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


def _variants(source: str, v: Any, base: Scenario, losses: Sequence[float]) -> tuple[Variant, ...]:
    if not isinstance(v, list) or not v or not all(isinstance(e, dict) for e in v):
        raise SweepError(source, "sweep.variants", "must be a non-empty array of tables ([[sweep.variants]])", v)
    out = []
    for i, table in enumerate(v):
        name = table.get("name")
        if not isinstance(name, str) or not _VARIANT_NAME.fullmatch(name):
            raise SweepError(source, f"sweep.variants[{i}].name",
                             "is required: letters, digits, '_', '-' or '.', at most 64", name)
        fields = {key: value for key, value in table.items() if key != "name"}
        variant = Variant(name, fields)
        for loss in losses:
            try:
                with_variant(base.with_overrides(loss=loss), variant, f"{source}: sweep.variants[{i}] ({name!r})",
                             loss=loss)
            except ScenarioError as exc:
                at = f" (at loss {_loss_text(loss)})" if LOSS_PLACEHOLDER in repr(fields) else ""
                raise SweepError(source, f"sweep.variants[{i}].{exc.field_path}", exc.problem + at,
                                 exc.value) from None
        out.append(variant)
    names = [x.name for x in out]
    if len(set(names)) != len(names):
        raise SweepError(source, "sweep.variants", "names must be unique", names)
    return tuple(out)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read a sweep TOML file (see the module docstring); errors name file, field and value."""
    p = Path(path)
    src = str(p)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SweepError(src, "<file>", f"cannot be read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(src, "<file>", f"is not valid TOML: {exc}") from exc
    extra = sorted(set(data) - {"sweep"})
    if extra:
        raise SweepError(src, extra[0], "unknown table (expected [sweep])", data[extra[0]])
    table = data.get("sweep")
    if not isinstance(table, dict):
        raise SweepError(src, "sweep", "missing [sweep] table", table)
    extra = sorted(set(table) - set(_SWEEP_KEYS))
    if extra:
        raise SweepError(src, f"sweep.{extra[0]}", "unknown field", table[extra[0]])
    for required in ("agents", "loss", "seeds"):
        if required not in table:
            raise SweepError(src, f"sweep.{required}", "is required")
        if isinstance(table[required], str):
            raise SweepError(src, f"sweep.{required}", "must be a number or a list of numbers, not a string",
                             table[required])
    scenario = table.get("scenario")
    if scenario is not None:
        if not isinstance(scenario, str) or not scenario:
            raise SweepError(src, "sweep.scenario", "must be a path string", scenario)
        scen_path = Path(scenario)
        if not scen_path.is_absolute():
            scen_path = p.parent / scen_path
        if not scen_path.is_file():
            raise SweepError(src, "sweep.scenario", "names no readable file", scenario)
        scenario = scen_path
    try:
        spec = sweep_from_values(table["agents"], table["loss"], table["seeds"], scenario,
                                 table.get("steps"), table.get("jobs", 1), table.get("metrics"),
                                 source=src)
    except SweepError as exc:
        if exc.field_path.startswith("sweep."):
            raise
        raise SweepError(src, f"sweep.{exc.field_path}", exc.problem, exc.value) from None
    in_process = table.get("in_process", False)
    if not isinstance(in_process, bool):
        raise SweepError(src, "sweep.in_process", "must be true or false", in_process)
    extra = {"in_process": in_process}
    if "variants" in table:
        base = base_scenario(scenario)
        extra["variants"] = _variants(src, table["variants"], base, spec.loss)
    if "baseline" in table:
        names = [v.name for v in extra.get("variants", spec.variants)]
        extra["baseline"] = _baseline(src, table["baseline"], spec.loss, names)
    return dataclasses.replace(spec, **extra)


def _baseline(source: str, v: Any, losses: Sequence[float], variants: Sequence[str]) -> Baseline:
    if not isinstance(v, dict) or not v or set(v) - {"loss", "variant"}:
        raise SweepError(source, "sweep.baseline", "must be a table of loss and/or variant, e.g. { loss = 0.0 }", v)
    loss, variant = v.get("loss"), v.get("variant")
    if loss is not None and (isinstance(loss, bool) or not isinstance(loss, (int, float))
                             or float(loss) not in losses):
        raise SweepError(source, "sweep.baseline.loss", f"must be one of the sweep's losses {list(losses)}", loss)
    if variant is not None and variant not in variants:
        raise SweepError(source, "sweep.baseline.variant", f"must name one of the sweep's variants {list(variants)}",
                         variant)
    return Baseline(None if loss is None else float(loss), variant)


def _loss_text(loss: float) -> str:
    """Shortest exact text of a loss: 0.0 -> "0", 0.2 -> "0.2", 1.0 -> "1"."""
    text = repr(float(loss))
    return text[:-2] if text.endswith(".0") else text


def run_name(agents: int, loss: float, seed: int, variant: str = BASE_VARIANT) -> str:
    """Stable run folder name of a sweep cell, e.g. ``n4_loss0.2_s3`` (``n4_loss0.2_ge_b5_s3``
    for a variant other than ``base``)."""
    middle = "" if variant == BASE_VARIANT else f"_{variant}"
    return f"n{agents}_loss{_loss_text(loss)}{middle}_s{seed}"


def cells(spec: SweepSpec, out_dir: str | Path | None = None) -> list[RunCell]:
    """The runs of a sweep, ordered by (agents, loss, variant, seed); ``run_dir = out_dir / name``."""
    base = Path(out_dir) if out_dir is not None else Path(".")
    return [RunCell(name=run_name(n, loss, s, v.name), agents=n, loss=loss, seed=s, scenario=spec.scenario,
                    steps=spec.steps, run_dir=base / run_name(n, loss, s, v.name), variant=v,
                    in_process=spec.in_process)
            for n in sorted(spec.agents) for loss in sorted(spec.loss) for v in spec.variants
            for s in sorted(spec.seeds)]


# --------------------------------------------------------------------------- running


def flatten_summary(summary: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Scalar fields of a run summary; nested dicts become dotted names, lists are dropped."""
    out: dict[str, Any] = {}
    for key in sorted(summary):
        v = summary[key]
        name = f"{prefix}{key}"
        if isinstance(v, dict):
            out.update(flatten_summary(v, prefix=f"{name}."))
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[name] = v
    return out


def _row(cell: RunCell, status: str, summary: dict[str, Any] | None, error: str = "") -> dict[str, Any]:
    row: dict[str, Any] = {"run": cell.name, "agents": cell.agents, "loss": cell.loss, "variant": cell.variant.name,
                           "seed": cell.seed, "status": status, "error": error}
    if summary is not None:
        for key, v in flatten_summary(summary).items():
            if key not in ("agents", "loss", "seed", "variant"):
                row[key] = v
    return row


def _read_summary(run_dir: Path) -> dict[str, Any]:
    data = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise ValueError(f"{run_dir / 'summary.json'}: not a JSON object")
    return data


def _differences(stored: Any, now: Any, path: str = "") -> list[str]:
    """``"field: stored -> now"`` for every dotted field whose value differs (tables recursed)."""
    if isinstance(stored, dict) and isinstance(now, dict):
        out = []
        for key in sorted(set(stored) | set(now), key=str):
            name = f"{path}.{key}" if path else str(key)
            if key not in stored:
                out.append(f"{name}: (none) -> {now[key]!r}")
            elif key not in now:
                out.append(f"{name}: {stored[key]!r} -> (none)")
            else:
                out.extend(_differences(stored[key], now[key], name))
        return out
    return [] if stored == now else [f"{path}: {stored!r} -> {now!r}"]


def scenario_changes(run_dir: Path, scenario: Scenario) -> list[str]:
    """How the scenario stored in a finished run folder (``scenario.toml``) differs from
    ``scenario``, one ``"field: stored -> now"`` per field ([] when they are equal); a folder
    whose scenario is missing or unreadable differs in that (said as the only entry)."""
    path = run_dir / "scenario.toml"
    if not path.is_file():
        return ["scenario.toml: missing (what was run is unknown)"]
    try:
        stored = load_scenario(path)
    except ScenarioError as exc:
        return [f"scenario.toml: cannot be read ({exc})"]
    if stored == scenario:
        return []
    return _differences(scenario_to_dict(stored), scenario_to_dict(scenario)) or ["scenario: differs"]


class SweepChanged(RuntimeError):
    """Finished runs in the sweep folder were run with another scenario than the cells would
    run now (``changed``: each run folder with its ``"field: stored -> now"`` lines)."""

    def __init__(self, changed: list[tuple[Path, list[str]]]):
        lines = [f"  {run_dir}: {'; '.join(fields)}" for run_dir, fields in changed]
        super().__init__(f"{len(changed)} finished run(s) of this sweep's folder were run with another scenario "
                         "than this sweep's (field: stored -> now):\n" + "\n".join(lines))
        self.changed = changed


def run_sweep(spec: SweepSpec, out_dir: str | Path, run_one: Callable[[RunCell], Path],
              jobs: int | None = None, progress: bool = True, redo_changed: bool = False) -> list[dict[str, Any]]:
    """Run every cell not yet finished and return one row per cell, in :func:`cells` order.

    A cell is finished when ``out_dir/<name>/summary.json`` exists and the run's stored
    ``scenario.toml`` is the cell's scenario (:meth:`RunCell.resolve`: every field, steps
    included); it is then read, not run again (resume). When a finished run's scenario
    differs, nothing runs: :class:`SweepChanged` names each such folder and its differing
    fields; with ``redo_changed`` those runs' files are removed
    (:func:`experiments.run.runfolder.clear_run_files`) and they run again, each said on stderr.
    ``run_one(cell)`` must create the run in ``cell.run_dir`` and return the run folder
    holding ``summary.json``. Up to ``jobs`` (default ``spec.jobs``) cells run at once on a
    thread pool: each ``run_one`` waits on its own subprocess, so the threads only wait. A
    failing cell gets ``status = "failed"`` with the error text and does not stop the others.
    With ``progress`` each finished run is one line on stderr: ``k/n``, the run, its status
    and its wall seconds.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = spec.jobs if jobs is None else jobs
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    todo = cells(spec, out)
    results: dict[str, dict[str, Any]] = {}
    pending: list[RunCell] = []
    changed: list[tuple[RunCell, list[str]]] = []
    for cell in todo:
        if (cell.run_dir / "summary.json").is_file():
            try:
                summary = _read_summary(cell.run_dir)
            except (OSError, ValueError):
                pending.append(cell)  # an unreadable summary is an unfinished run: run it again
                continue
            fields = scenario_changes(cell.run_dir, cell.resolve())
            if not fields:
                results[cell.name] = _row(cell, "skipped", summary)
                continue
            changed.append((cell, fields))
        pending.append(cell)
    if changed and not redo_changed:
        raise SweepChanged([(cell.run_dir, fields) for cell, fields in changed])
    for cell, fields in changed:
        print(f"sweep: redoing {cell.run_dir} (its scenario differs: {'; '.join(fields)})", file=sys.stderr)
        clear_run_files(cell.run_dir)

    lock = threading.Lock()
    done = [len(todo) - len(pending)]
    if progress and done[0]:
        print(f"sweep: {done[0]}/{len(todo)} runs finished before, read from {out}", file=sys.stderr, flush=True)

    def one(cell: RunCell) -> None:
        t0 = time.monotonic()
        try:
            run_dir = Path(run_one(cell))
            row = _row(cell, "ok", _read_summary(run_dir))
        except Exception as exc:  # a failed run is reported in its row, the sweep goes on
            row = _row(cell, "failed", None, f"{type(exc).__name__}: {exc}")
        with lock:
            results[cell.name] = row
            done[0] += 1
            if progress:
                print(f"sweep: {done[0]}/{len(todo)} {cell.name} {row['status']} {time.monotonic() - t0:.1f} s",
                      file=sys.stderr, flush=True)

    interrupt = getattr(run_one, "interrupt", None)
    if jobs == 1:
        for cell in pending:
            one(cell)
    else:
        pool = ThreadPoolExecutor(max_workers=jobs)
        try:
            list(pool.map(one, pending))
        except BaseException:
            # Ctrl-C or SIGTERM reaches the main thread only: start no more cells and
            # let the runner stop the running ones before the workers are joined
            pool.shutdown(wait=False, cancel_futures=True)
            if interrupt is not None:
                interrupt()
            raise
        finally:
            pool.shutdown(wait=True)
    return [results[c.name] for c in todo]


# --------------------------------------------------------------------------- aggregation


# a run's mean over the targets that had the event leaves the others out (censored): their
# count goes with the metric, summed over a cell's runs as ``<m>_censored``
CENSORED_BY = {"time_to_first_detection_mean_s": "time_to_first_detection_censored",
               "time_to_first_track_mean_s": "time_to_first_track_censored"}


def _count(v: Any) -> int:
    return int(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else 0


def aggregate(rows: Sequence[dict[str, Any]], metrics: Sequence[str] = DEFAULT_METRICS) -> list[dict[str, Any]]:
    """Mean and 95 % CI of each metric per (agents, loss, variant), over the finished runs' rows.

    Each output row: ``agents``, ``loss``, ``variant``, ``runs`` (finished runs in the cell), and
    per metric ``<m>_mean``, ``<m>_ci95_lo`` and ``<m>_ci95_hi`` (the ends of
    :func:`interval95`, within ``METRIC_RANGES[m]``; NaN for a single run), ``<m>_n`` (finite
    values); for a censored mean (:data:`CENSORED_BY`, e.g. the time to first detection, a mean
    over the detected targets) also ``<m>_censored``, the targets left out of it summed over the
    cell's runs. Rows with ``status == "failed"`` are left out. Sorted by (agents, variant,
    loss), variants in order of first appearance.
    """
    groups, order = _groups(rows)
    out = []
    for (n, loss, variant) in sorted(groups, key=lambda g: (g[0], order.index(g[2]), g[1])):
        members = sorted(groups[(n, loss, variant)], key=lambda r: (r.get("seed", 0), r.get("run", "")))
        row: dict[str, Any] = {"agents": n, "loss": loss, "variant": variant, "runs": len(members)}
        for m in metrics:
            vals = [r.get(m) for r in members]
            vals = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
            mean, lo, hi, count = interval95(vals, METRIC_RANGES.get(m, (-math.inf, math.inf)))
            row[f"{m}_mean"], row[f"{m}_ci95_lo"], row[f"{m}_ci95_hi"], row[f"{m}_n"] = mean, lo, hi, count
            if m in CENSORED_BY:
                row[f"{m}_censored"] = sum(_count(r.get(CENSORED_BY[m])) for r in members)
        out.append(row)
    return out


def _groups(rows: Sequence[dict[str, Any]]) -> tuple[dict[tuple[int, float, str], list[dict[str, Any]]], list[str]]:
    """The finished runs' rows by (agents, loss, variant), and the variants in order of first appearance."""
    groups: dict[tuple[int, float, str], list[dict[str, Any]]] = {}
    order: dict[str, int] = {}
    for r in rows:
        if r.get("status") == "failed":
            continue
        variant = str(r.get("variant", BASE_VARIANT))
        order.setdefault(variant, len(order))
        groups.setdefault((int(r["agents"]), float(r["loss"]), variant), []).append(r)
    return groups, list(order)


def _by_seed(members: Sequence[dict[str, Any]], metric: str) -> dict[int, float | None]:
    out: dict[int, float | None] = {}
    for r in members:
        v = r.get(metric)
        out[int(r.get("seed", 0))] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None
    return out


def paired_differences(rows: Sequence[dict[str, Any]], metrics: Sequence[str] = DEFAULT_METRICS,
                       baseline: Baseline = Baseline()) -> list[dict[str, Any]]:
    """Per cell, each metric's mean difference from the cell's baseline (:class:`Baseline`)
    over the seeds both ran, with its 95 % paired t-interval
    (:func:`experiments.analysis.intervals.paired_interval`, clipped to the differences the
    metric's range allows: [-1, 1] for a fraction).

    Each output row: ``agents``, ``loss``, ``variant``, ``baseline_loss``, ``baseline_variant``,
    and per metric ``<m>_diff`` (mean of the per-seed differences cell - baseline),
    ``<m>_diff_lo``, ``<m>_diff_hi`` (the interval; NaN below two pairs), ``<m>_diff_sd`` (their
    standard deviation), ``<m>_diff_n`` (pairs) and ``<m>_excludes_0`` (the interval lies on one
    side of 0: the paired t-test rejects no difference at 5 %). A cell that is its own baseline,
    or whose baseline did not run, has no row. Failed runs are left out. Each interval is a
    95 % interval on its own: among many cells without any effect about 1 in 20 excludes 0.
    Sorted as :func:`aggregate`.
    """
    groups, order = _groups(rows)
    lowest = {n: min(loss for (m, loss, _) in groups if m == n) for (n, _, _) in groups}
    out = []
    for (n, loss, variant) in sorted(groups, key=lambda g: (g[0], order.index(g[2]), g[1])):
        base_loss, base_variant = baseline.of(loss, variant, lowest[n])
        if (base_loss, base_variant) == (loss, variant) or (n, base_loss, base_variant) not in groups:
            continue
        treated, base = groups[(n, loss, variant)], groups[(n, base_loss, base_variant)]
        row: dict[str, Any] = {"agents": n, "loss": loss, "variant": variant, "baseline_loss": base_loss,
                               "baseline_variant": base_variant}
        for m in metrics:
            mean, lo, hi, sd, count = paired_interval(_by_seed(treated, m), _by_seed(base, m),
                                                      METRIC_RANGES.get(m, (-math.inf, math.inf)))
            row.update({f"{m}_diff": mean, f"{m}_diff_lo": lo, f"{m}_diff_hi": hi, f"{m}_diff_sd": sd,
                        f"{m}_diff_n": count, f"{m}_excludes_0": excludes_zero(lo, hi)})
        out.append(row)
    return out


def _lowest(paired_rows: Sequence[dict[str, Any]]) -> float | None:
    return min((float(r["baseline_loss"]) for r in paired_rows), default=None)


def _number(v: float) -> str:
    return "nan" if not math.isfinite(v) else f"{v:+.3g}"


def paired_table(paired_rows: Sequence[dict[str, Any]], metrics: Sequence[str], baseline: Baseline = Baseline()
                 ) -> str:
    """The paired differences as a text table: a line per cell, per metric ``diff [lo, hi]``,
    ``*`` where the interval excludes 0."""
    head = ["agents", "loss", "variant"] + list(metrics)
    body = [[str(r["agents"]), _loss_text(r["loss"]), str(r["variant"])]
            + [f"{_number(r[f'{m}_diff'])} [{_number(r[f'{m}_diff_lo'])}, {_number(r[f'{m}_diff_hi'])}]"
               + (" *" if r[f"{m}_excludes_0"] else "  ") for m in metrics] for r in paired_rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    lines = ["  ".join(x.ljust(w) for x, w in zip(line, widths)).rstrip() for line in [head, *body]]
    note = (f"paired differences {baseline.describe(_lowest(paired_rows))} over the same seeds, mean [95 % paired t-interval]; "
            "* = the interval excludes 0")
    return "\n".join([note, *lines])


def seeds_for_targets(rows: Sequence[dict[str, Any]], targets: Mapping[str, float],
                      baseline: Baseline = Baseline()) -> list[dict[str, Any]]:
    """The seeds each metric needs for a 95 % half-width ``targets[m]``, estimated from a
    pilot sweep's runs (``rows``): for the paired difference from the baseline (from the
    spread of the per-seed differences) and for a cell's mean (from the spread of its values),
    each at the cell that needs most (:func:`experiments.analysis.intervals.seeds_needed`: a
    plug-in estimate from the pilot's spread).

    Each output row: ``metric``, ``half_width``, ``pilot_seeds`` (the fewest finite pairs of
    any cell), ``seeds_difference`` and ``cell_difference`` (the cell needing most, as
    ``n4_loss0.6_base``), ``seeds_mean`` and ``cell_mean``; a count is None where no cell
    has two values.
    """
    groups, _ = _groups(rows)
    paired = paired_differences(rows, list(targets), baseline)
    out = []
    for m, half in targets.items():
        diff = [(seeds_needed(r[f"{m}_diff_sd"], half), r) for r in paired]
        diff = [(k, r) for k, r in diff if k is not None]
        means = []
        for (n, loss, variant), members in groups.items():
            values = np.array([v for v in _by_seed(members, m).values() if v is not None and math.isfinite(v)])
            if values.size >= 2:
                k = seeds_needed(float(values.std(ddof=1)), half)
                if k is not None:
                    means.append((k, {"agents": n, "loss": loss, "variant": variant}))
        worst_diff = max(diff, key=lambda x: x[0], default=(None, None))
        worst_mean = max(means, key=lambda x: x[0], default=(None, None))
        out.append({"metric": m, "half_width": float(half),
                    "pilot_seeds": min((r[f"{m}_diff_n"] for r in paired), default=0),
                    "seeds_difference": worst_diff[0], "cell_difference": _cell_name(worst_diff[1]),
                    "seeds_mean": worst_mean[0], "cell_mean": _cell_name(worst_mean[1])})
    return out


def _cell_name(row: dict[str, Any] | None) -> str:
    return "" if row is None else f"n{row['agents']}_loss{_loss_text(row['loss'])}_{row['variant']}"


def seeds_table(seed_rows: Sequence[dict[str, Any]]) -> str:
    """:func:`seeds_for_targets` as text: a line per metric."""
    lines = ["seeds for a 95 % interval of half-width h (plug-in estimate from this sweep's spread; "
             "the cell needing most):"]
    for r in seed_rows:
        def said(k, cell):
            return "unknown (fewer than two values)" if k is None else f"{k} ({cell})"
        lines.append(f"  {r['metric']} +-{r['half_width']:g}: difference from baseline "
                     f"{said(r['seeds_difference'], r['cell_difference'])}, cell mean "
                     f"{said(r['seeds_mean'], r['cell_mean'])}; pilot {r['pilot_seeds']} seeds")
    return "\n".join(lines)


def write_sweep_csv(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """CSV of per-run or aggregate rows (header = union of keys in first-seen order)."""
    return write_rows_csv(rows, path)


def _columns(pts: Sequence[tuple]) -> tuple[np.ndarray, ...]:
    """Each column of ``(loss, mean, lo, hi)`` points as a float array (None as NaN)."""
    return tuple(np.array([math.nan if q[i] is None else q[i] for q in pts], dtype=float) for i in range(4))


CENSORED_NOTE = "open marker: some targets never found, left out of the mean"


def _mark_censored(ax, rows: Sequence[dict[str, Any]], m: str, colour) -> bool:
    """Open markers (white face, in ``colour``) at the points of ``rows`` (one line's cells)
    whose censored mean left targets out; whether there were any."""
    pts = [(float(r["loss"]), r.get(f"{m}_mean")) for r in rows if _count(r.get(f"{m}_censored")) > 0]
    pts = [(x, y) for x, y in pts if isinstance(y, (int, float)) and math.isfinite(y)]
    if pts:
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o", markersize=7, markerfacecolor="white",
                markeredgecolor=colour, linestyle="none", zorder=3)
    return bool(pts)


DIFFERENCE_NOTE = "difference from the baseline, 95 % paired t; filled: excludes 0"


def _draw_differences(ax, paired_rows: Sequence[dict[str, Any]], m: str, colour, style: str = "-",
                      label: str | None = None) -> None:
    """One line of paired differences vs loss: error bars of the 95 % interval, a filled marker
    where it excludes 0, an open one where it does not."""
    pts = sorted((float(r["loss"]), r.get(f"{m}_diff"), r.get(f"{m}_diff_lo"), r.get(f"{m}_diff_hi"),
                  bool(r.get(f"{m}_excludes_0"))) for r in paired_rows)
    if not pts:
        return
    x, y, lo, hi = _columns([p[:4] for p in pts])
    e = np.array([y - lo, hi - y])
    ax.errorbar(x, y, yerr=np.where(np.isfinite(e), np.maximum(e, 0.0), 0.0), linestyle=style, color=colour,
                capsize=3, label=label, marker="none")
    sig = np.array([p[4] for p in pts], dtype=bool)
    ax.plot(x[sig], y[sig], "o", color=colour, markersize=5, linestyle="none")
    ax.plot(x[~sig], y[~sig], "o", color=colour, markerfacecolor="white", markersize=5, linestyle="none")


def _difference_axes(ax, m: str, baseline: Baseline, paired_rows: Sequence[dict[str, Any]]) -> None:
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xlabel("message loss probability")
    ax.set_ylabel(f"{m} difference")
    ax.set_title(f"{DIFFERENCE_NOTE}\n{baseline.describe(_lowest(paired_rows))}", fontsize=8)
    ax.grid(True, alpha=0.3)


def _line_rows(rows: Sequence[dict[str, Any]], n: int, variant: str) -> list[dict[str, Any]]:
    return [r for r in rows if int(r["agents"]) == n and str(r.get("variant", BASE_VARIANT)) == variant]


def plot_sweep(aggregate_rows: Sequence[dict[str, Any]], out_dir: str | Path,
               metrics: Sequence[str] | None = None, paired_rows: Sequence[dict[str, Any]] | None = None,
               baseline: Baseline = Baseline()) -> list[Path]:
    """One PNG per metric (``sweep_<metric>.png``): metric vs loss, one line per team size and
    variant, 95 % CI error bars (800 x 500 px); with ``paired_rows``
    (:func:`paired_differences`) the differences from the baseline with their 95 % paired
    intervals beside it (1400 x 500 px)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if metrics is None:
        metrics = [k[:-5] for k in (aggregate_rows[0] if aggregate_rows else {}) if k.endswith("_mean")]
    sizes = sorted({int(r["agents"]) for r in aggregate_rows})
    variants = list(dict.fromkeys(str(r.get("variant", BASE_VARIANT)) for r in aggregate_rows))
    lines = [(n, v) for n in sizes for v in variants]
    paths = []
    for m in metrics:
        fig = Figure(figsize=(8, 5) if paired_rows is None else (14, 5), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1 if paired_rows is None else 2, 1)
        diff_ax = None if paired_rows is None else fig.add_subplot(1, 2, 2)
        censored = False
        for n, variant in lines:
            cell_rows = _line_rows(aggregate_rows, n, variant)
            pts = sorted((float(r["loss"]), r.get(f"{m}_mean"), r.get(f"{m}_ci95_lo"), r.get(f"{m}_ci95_hi"))
                         for r in cell_rows)
            if not pts:
                continue
            x, y, lo, hi = _columns(pts)
            e = np.array([y - lo, hi - y])
            label = f"{n} agents" if variants == [BASE_VARIANT] else (
                variant if len(sizes) == 1 else f"{n} agents, {variant}")
            bars = ax.errorbar(x, y, yerr=np.where(np.isfinite(e), np.maximum(e, 0.0), 0.0), marker="o", capsize=3,
                               label=label)
            colour = bars.lines[0].get_color()
            censored = _mark_censored(ax, cell_rows, m, colour) or censored
            if diff_ax is not None:
                _draw_differences(diff_ax, _line_rows(paired_rows, n, variant), m, colour, label=label)
        ax.set_xlabel("message loss probability")
        ax.set_ylabel(m)
        ax.set_title(f"{m} vs loss (mean, 95 % CI)" + (f"\n{CENSORED_NOTE}" if censored else ""))
        ax.grid(True, alpha=0.3)
        if sizes:
            ax.legend(loc="best", fontsize=8)
        if diff_ax is not None:
            _difference_axes(diff_ax, m, baseline, paired_rows)
            diff_ax.set_xlim(ax.get_xlim())
        fig.tight_layout()
        path = out / f"sweep_{m.replace('.', '_')}.png"
        fig.savefig(path, dpi=100, format="png")
        paths.append(path)
    return paths


def plot_study(aggregate_rows: Sequence[dict[str, Any]], path: str | Path, metrics: Sequence[str],
               title: str, paired_rows: Sequence[dict[str, Any]] | None = None,
               baseline: Baseline = Baseline()) -> Path:
    """One figure of a study (:func:`study_figure`) saved as ``path``."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    study_figure(aggregate_rows, metrics, title, paired_rows, baseline).savefig(out, dpi=100, format="png")
    return out


def _study_style(variant: str, variants: Sequence[str], j: int, size_index: int = 0) -> tuple[str, str]:
    """Repaired variants dashed, the same colour as their unrepaired twin; each team size its
    own colours."""
    style = "--" if "repair" in variant else "-"
    twin = variant.replace("_repair", "")
    index = variants.index(twin) if twin in variants else j
    return style, f"C{(index + size_index * len(variants)) % 10}"


def study_figure(aggregate_rows: Sequence[dict[str, Any]], metrics: Sequence[str], title: str,
                 paired_rows: Sequence[dict[str, Any]] | None = None, baseline: Baseline = Baseline()):
    """A study's figure: a panel per metric (at most four), each metric vs loss with one line
    per variant (and team size), 95 % CI bands; a censored mean's points that left targets out
    are open markers, said in the panel's title. Without ``paired_rows`` the panels are 2 x 2
    (1200 x 900 px); with them each metric is a row, its means left and its paired differences
    from the baseline (:func:`paired_differences`) with their 95 % intervals right
    (1300 x 350 px a metric, plus 100)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    shown = list(metrics)[:4]
    fig = Figure(figsize=(12, 9) if paired_rows is None else (13, 3.5 * len(shown) + 1), dpi=100)
    FigureCanvasAgg(fig)
    variants = list(dict.fromkeys(str(r.get("variant", BASE_VARIANT)) for r in aggregate_rows))
    sizes = sorted({int(r["agents"]) for r in aggregate_rows})
    for i, m in enumerate(shown):
        if paired_rows is None:
            ax, diff_ax = fig.add_subplot(2, 2, i + 1), None
        else:
            ax, diff_ax = fig.add_subplot(len(shown), 2, 2 * i + 1), fig.add_subplot(len(shown), 2, 2 * i + 2)
        censored = False
        for n in sizes:
            for j, variant in enumerate(variants):
                cell_rows = _line_rows(aggregate_rows, n, variant)
                pts = sorted((float(r["loss"]), r.get(f"{m}_mean"), r.get(f"{m}_ci95_lo"), r.get(f"{m}_ci95_hi"))
                             for r in cell_rows)
                x, y, lo, hi = _columns(pts)
                style, colour = _study_style(variant, variants, j, sizes.index(n))
                label = variant if len(sizes) == 1 else f"{n} agents, {variant}"
                ax.plot(x, y, style, marker="o", markersize=3, color=colour, label=label)
                ok = np.isfinite(lo) & np.isfinite(hi)
                ax.fill_between(x[ok], lo[ok], hi[ok], color=colour, alpha=0.12, linewidth=0)
                censored = _mark_censored(ax, cell_rows, m, colour) or censored
                if diff_ax is not None:
                    _draw_differences(diff_ax, _line_rows(paired_rows, n, variant), m, colour, style)
        ax.set_xlabel("mean loss probability")
        ax.set_ylabel(m)
        if censored:
            ax.set_title(CENSORED_NOTE, fontsize=8)
        ax.grid(True, alpha=0.3)
        if i == 0:
            ax.legend(loc="best", fontsize=7)
        if diff_ax is not None:
            _difference_axes(diff_ax, m, baseline, paired_rows)
            diff_ax.set_xlabel("mean loss probability")
            diff_ax.set_xlim(ax.get_xlim())
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def summarise_sweep(rows: Sequence[dict[str, Any]], out_dir: str | Path,
                    metrics: Sequence[str] = DEFAULT_METRICS, baseline: Baseline = Baseline()) -> list[Path]:
    """Write ``sweep.csv`` (one row per run), ``aggregate.csv``, ``paired.csv``
    (:func:`paired_differences` from ``baseline``) and the sweep plots into ``out_dir``."""
    out = Path(out_dir)
    agg = aggregate(rows, metrics)
    paired = paired_differences(rows, metrics, baseline)
    return [write_sweep_csv(rows, out / "sweep.csv"), write_sweep_csv(agg, out / "aggregate.csv"),
            write_sweep_csv(paired, out / "paired.csv"), *plot_sweep(agg, out, metrics, paired or None, baseline)]
