"""A run folder's derived files: summary, per-step metrics, plots; replay and replot.

Everything here is computed from files in the run folder (the recording, the resolved
scenario, the final maps), so ``swarmtrack replay`` gets the live run's numbers exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common.config import Scenario, load_scenario
from experiments.analysis.metrics import Analysis, analyse_records, write_metrics_csv, write_summary
from experiments.run.recorder import Record, load_records


def analyse_run(run_dir: Path, records: list[Record], scenario: Scenario, timing: dict, undecodable: int
                ) -> Analysis:
    """The run's analysis, computed once: the metrics of the records with the launcher's
    timing figures, and the run folder's per-link counters merged into its summary."""
    an = analyse_records(records, scenario, timing=timing)
    an.summary["recording_undecodable"] = undecodable
    links = run_dir / "links.json"
    if links.exists():
        an.summary["links"] = json.loads(links.read_text())
    return an


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    if not path.exists():
        return None
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


# the agent's names for its cost terms -> the panel names of thesis Fig. 4.3
_PANEL_NAMES = {"region": "exploration", "deviation": "state_deviation", "local": "total",
                "global": "mission_achievement"}


def draw(run_dir: Path, analysis: Analysis, scenario: Scenario, animate_frames: int = 0) -> list[Path]:
    from experiments.analysis.plots import plot_run

    final_maps = _load_npz(run_dir / "final_maps.npz")
    cost_files = sorted(run_dir.glob("cost_terms_*.npz"))
    cost_terms = _load_npz(cost_files[0]) if cost_files else None
    cost_title = ""
    if cost_terms is not None:
        step = cost_terms.pop("_step", None)
        agent = cost_files[0].stem.removeprefix("cost_terms_")
        cost_title = f", {agent}" + ("" if step is None else f" at step {int(step)}")
        cost_terms = {_PANEL_NAMES.get(k, k): v for k, v in cost_terms.items()}
    return plot_run(run_dir, analysis, scenario, final_maps, cost_terms, cost_title=cost_title,
                    animate_frames=animate_frames)


def write_results(run_dir: Path, records: list[Record], scenario: Scenario, timing: dict, undecodable: int,
                  plots: bool = True, animate_frames: int = 0) -> dict:
    """Write ``metrics.csv``, ``summary.json`` and the plots, all from one analysis."""
    an = analyse_run(run_dir, records, scenario, timing, undecodable)
    write_metrics_csv(an.rows(), run_dir / "metrics.csv")
    write_summary(an.summary, run_dir / "summary.json")
    if plots:
        draw(run_dir, an, scenario, animate_frames)
    return json.loads((run_dir / "summary.json").read_text())


def replay(run_dir: Path, out_name: str = "summary_replay.json") -> dict:
    """Re-derive the summary from the recording alone; writes ``out_name`` beside it."""
    scenario = load_scenario(run_dir / "scenario.toml")
    records, timing, undecodable = load_records(run_dir / "recording.bin")
    an = analyse_run(run_dir, records, scenario, timing, undecodable)
    write_summary(an.summary, run_dir / out_name)
    write_metrics_csv(an.rows(), run_dir / "metrics_replay.csv")
    return json.loads((run_dir / out_name).read_text())


def replot(run_dir: Path, animate_frames: int = 0) -> list[Path]:
    scenario = load_scenario(run_dir / "scenario.toml")
    records, timing, undecodable = load_records(run_dir / "recording.bin")
    return draw(run_dir, analyse_run(run_dir, records, scenario, timing, undecodable), scenario, animate_frames)
