"""What a run writes into its run folder, declared once.

``RUN_FILES`` names every file and folder that ``swarmtrack run`` (launcher, twin, results,
plots) and ``swarmtrack replay`` / ``plot`` write into a run folder; the README's run-folder
table lists the same names (``tests/test_runfolder.py`` checks both against a real run).
:func:`clear_run_files` removes exactly those before a run starts, so a run never leaves an
earlier run's files beside its own; anything else in the folder (a user's notes, a sweep's
``cell.toml`` and ``launcher.log``) stays.
"""

from __future__ import annotations

import fnmatch
import shutil
from pathlib import Path

# a name ending in "/" is a folder the run owns whole; "*" matches within one name
RUN_FILES = (
    "scenario.toml",
    "recording.bin",
    "summary.json",
    "metrics.csv",
    "final_maps.npz",
    "cost_terms_*.npz",
    "links.json",
    "trajectories.png",
    "estimates.png",
    "mission.png",
    "ospa.png",
    "cost_map.png",
    "animation.gif",
    "summary_replay.json",   # swarmtrack replay (its default --out-name)
    "metrics_replay.csv",    # swarmtrack replay
    "logs/",
)


def is_run_file(name: str) -> bool:
    """Whether a top-level entry of a run folder (``name``; a folder's with a trailing ``/``)
    is one that a run writes."""
    return any(fnmatch.fnmatchcase(name, pattern) for pattern in RUN_FILES)


def run_files(folder: Path) -> list[Path]:
    """The entries of ``folder`` that a run wrote (sorted); [] when it does not exist."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if is_run_file(p.name + ("/" if p.is_dir() else "")))


def clear_run_files(folder: Path) -> list[Path]:
    """Remove every entry of ``folder`` that a run writes (``RUN_FILES``), nothing else; the
    entries removed."""
    removed = run_files(folder)
    for p in removed:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    return removed


def new_run_folder(folder: Path) -> None:
    """Make ``folder`` ready for a run to write: an earlier run's files removed
    (:func:`clear_run_files`, whether it finished or not), ``logs/`` made."""
    clear_run_files(folder)
    (folder / "logs").mkdir(parents=True, exist_ok=True)
