"""Issue 12 in closed loop: whole runs of the in-process twin (world core + every agent core,
the mesh's byte path), read through the run folder's metrics as a researcher reads them.

- With identities and the filter settings of the first landing given explicitly, a run is the
  first landing's run (its metrics, digested at commit 14612db).
- Four static targets are all found and tracked (the tracked-well-enough gate).
- A camera with missed detections and false alarms, without identities, stays within a stated
  factor of the ideal camera's GOSPA on the same seeds.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import tomllib

from common.config import dump_scenario, load_scenario, parse_scenario
from experiments.run.launcher import RunOptions
from experiments.run.twin import run_in_process

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "experiments" / "scenarios" / "default.toml"

# the metrics.csv columns of commit 14612db (before issue 12), and their sha256 over 80 steps
# of the default scenario, seed 2 (loss 0 and 0.3: 1-2 targets tracked from step 7 on), computed on
# that commit with numpy's AVX2 loops (recorded_platform_env); `bytes` is left
# out (schema 4 carries a detection's index and the share's NIS)
FIRST_LANDING_COLUMNS = (
    "step", "t_s", "coverage", "mission_achievement_team", "mission_achievement_uav_0", "mission_achievement_uav_1",
    "mission_achievement_uav_2", "mission_achievement_uav_3", "n_tracked", "ospa", "gospa", "gospa_loc",
    "gospa_missed", "gospa_false", "rmse_m", "nees_mean", "map_divergence", "messages", "near_misses",
    "min_separation_m", "nfz_agents", "safety_interventions", "silent", "roster_size")
FIRST_LANDING_DIGESTS = {0.0: "6bf8d2c247bdd4e2ab2bde115348dd96740aaf1306d4a691d097cccf608566c8",
                         0.3: "b87eb9bb8ed8b403ea34287e381aaa6b542cbc3d157e6b1d048d9248028ebec3"}
FIRST_LANDING_SETTINGS = """
[tracking]
accel_sigma_mps2 = 0.3
nis_action = "none"
[controller]
target_amplitude = "norm"
tracked_sigma_fraction = 0.0
[agents.camera]
identities = true
detection_probability = 1.0
false_alarms_per_footprint = 0.0
[safety]
lost_link = "none"
"""

STATIC_FOUR = """
[run]
name = "static4"
steps = 200
[[regions]]
name = "main"
center_m = [0.0, 0.0]
size_m = [1200.0, 800.0]
grid = [96, 64]
[agents]
count = 3
max_speed_mps = [30.0, 40.0, 50.0]
[targets]
count = 4
mode = "scripted"
[[targets.routes]]
waypoints_m = [[-350.0, -200.0]]
speed_mps = 0.0
[[targets.routes]]
waypoints_m = [[350.0, -250.0]]
speed_mps = 0.0
[[targets.routes]]
waypoints_m = [[-300.0, 250.0]]
speed_mps = 0.0
[[targets.routes]]
waypoints_m = [[400.0, 150.0]]
speed_mps = 0.0
"""


def twin_run(tmp: Path, name: str, sc) -> tuple[dict, Path]:
    out = tmp / name
    opts = RunOptions(scenario=sc, run=f"t-loop-{name}", out_dir=out, progress=False, plots=False)
    return run_in_process(opts), out


def columns_digest(path: Path, columns) -> str:
    h = hashlib.sha256()
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            h.update(("|".join(row[c] for c in columns) + "\n").encode())
    return h.hexdigest()


def _merged(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def scenario_with(path: Path, text: str, source: str):
    """The scenario file ``path`` with the tables of ``text`` laid over it."""
    return parse_scenario(_merged(tomllib.loads(path.read_text()), tomllib.loads(text)), source)


def recorded_platform_env() -> dict[str, str]:
    """The environment that gives a new process the numeric platform the digests were recorded
    on: numpy's ufunc loops no wider than AVX2 (its AVX-512 loops of exp, log, ... round
    differently in the last bit, and a closed loop with loss amplifies that) and OpenBLAS's
    Haswell kernels. Skips where this machine has no AVX2."""
    from numpy._core import _multiarray_umath as umath

    found = {f for f, on in umath.__cpu_features__.items() if on}
    if not {"AVX2", "FMA3"} <= found:
        pytest.skip("the digests were recorded with numpy's AVX2 loops; this machine has no AVX2")
    wider = [f for f in umath.__cpu_dispatch__ if f in found and (f.startswith("AVX512") or f == "X86_V4")]
    return {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(wider), "OPENBLAS_CORETYPE": "Haswell"}


@pytest.mark.processes
@pytest.mark.parametrize("loss", [0.0, 0.3])
def test_identities_with_the_first_landings_settings_give_its_run(tmp_path, loss):
    sc = scenario_with(DEFAULT, FIRST_LANDING_SETTINGS, "first-landing.toml")
    sc = sc.with_overrides(steps=80, seed=2, loss=loss)
    path, out = tmp_path / "first-landing.toml", tmp_path / f"first-{loss}"
    dump_scenario(sc, path)
    # a new process: numpy picks its loops when it is first imported
    done = subprocess.run([sys.executable, "-m", "experiments", "run", "--in-process", "--scenario", str(path),
                           "--out", str(out), "--no-plots", "--no-progress"], env=recorded_platform_env(),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert columns_digest(out / "metrics.csv", FIRST_LANDING_COLUMNS) == FIRST_LANDING_DIGESTS[loss]
    # and the thesis defaults (issue 12 item 7) do change the run: the digest is not vacuous
    sc_now = load_scenario(DEFAULT).with_overrides(steps=80, seed=2, loss=loss)
    _, out_now = twin_run(tmp_path, f"now-{loss}", sc_now)
    assert columns_digest(out_now / "metrics.csv", FIRST_LANDING_COLUMNS) != FIRST_LANDING_DIGESTS[loss]


def test_four_static_targets_are_all_found_and_tracked(tmp_path):
    """Measured, seeds 1-4: all four first tracked by step 114 on every seed, each tracked at
    43-98 % of the steps after its first track; without the gate (tracked_sigma_fraction = 0)
    all four on 1 seed of 4 (the team circles the targets it knows)."""
    base = parse_scenario(tomllib.loads(STATIC_FOUR), "static4.toml")
    found_without_gate = 0
    for seed in (1, 2, 3, 4):
        summary, _ = twin_run(tmp_path, f"s4-{seed}", base.with_overrides(seed=seed))
        first = summary["time_to_first_track_s"]
        assert sorted(first) == ["0", "1", "2", "3"]
        assert all(v is not None and v <= 150.0 for v in first.values()), (seed, first)
        assert all(f >= 0.25 for f in summary["fraction_tracked"].values()), (seed, summary["fraction_tracked"])
        if seed <= 2:
            off = dataclasses.replace(base, controller=dataclasses.replace(base.controller, tracked_sigma_fraction=0.0))
            s_off, _ = twin_run(tmp_path, f"s4-off-{seed}", off.with_overrides(seed=seed))
            found_without_gate += all(v is not None for v in s_off["time_to_first_track_s"].values())
    assert found_without_gate < 2, "the gate is not what finds them: the case tests nothing"


# measured, seeds 1-3, 200 steps (clutter: P_D 0.9 -> 0.7 at the edge, 1 false alarm per
# footprint, no identities; ideal: the same scenario with the thesis's camera): GOSPA means
# 121.7 / 130.5 / 116.3 against 113.9 / 105.0 / 122.4 (ratios 1.07, 1.24, 0.95)
GOSPA_FACTOR = 1.4


def test_a_real_camera_stays_within_a_stated_factor_of_the_ideal_one(tmp_path):
    clutter = load_scenario(ROOT / "experiments" / "scenarios" / "clutter.toml")
    cam = dataclasses.replace(clutter.agents.camera, identities=True, detection_probability=1.0,
                              detection_probability_edge=None, false_alarms_per_footprint=0.0)
    ideal = dataclasses.replace(clutter, agents=dataclasses.replace(clutter.agents, camera=cam))
    for seed in (2,):   # the seed of the three measured nearest to the stated factor
        real, _ = twin_run(tmp_path, f"real-{seed}", clutter.with_overrides(seed=seed))
        best, _ = twin_run(tmp_path, f"ideal-{seed}", ideal.with_overrides(seed=seed))
        assert real["false_alarms"] > 100 and best["false_alarms"] == 0
        assert real["gospa_mean"] <= GOSPA_FACTOR * best["gospa_mean"], (seed, real["gospa_mean"], best["gospa_mean"])
        assert real["false_tracks_mean"] < 2.0, real["false_tracks_mean"]


FAST_TARGETS = """
[agents]
max_speed_mps = [30.0]
[targets]
count = 3
mode = "scripted"
[[targets.routes]]
waypoints_m = [[-800.0, 500.0], [800.0, 500.0], [800.0, 1500.0], [-800.0, 1500.0]]
speed_mps = 60.0
[[targets.routes]]
waypoints_m = [[-400.0, 700.0], [400.0, 700.0], [400.0, 1300.0], [-400.0, 1300.0]]
speed_mps = 60.0
[[targets.routes]]
waypoints_m = [[0.0, 400.0], [1000.0, 1000.0], [0.0, 1600.0], [-1000.0, 1000.0]]
speed_mps = 60.0
"""


def test_targets_at_twice_the_agents_speed_keep_a_bounded_gospa_with_the_imm(tmp_path):
    """Measured (200 steps, seeds 1-3): the Kalman filter of the truth's noise NEES 30,000-65,000,
    GOSPA 144-149; the IMM (filter = "imm") NEES 37-182, GOSPA 116-122."""
    kf = scenario_with(DEFAULT, FAST_TARGETS, "fast.toml")
    imm = dataclasses.replace(kf, tracking=dataclasses.replace(kf.tracking, filter="imm"))
    for seed in (1,):
        s_kf, _ = twin_run(tmp_path, f"fast-kf-{seed}", kf.with_overrides(seed=seed))
        s_imm, _ = twin_run(tmp_path, f"fast-imm-{seed}", imm.with_overrides(seed=seed))
        assert s_kf["nees_mean"] > 5000.0, s_kf["nees_mean"]          # the mismatch is real
        assert s_imm["nees_mean"] < 500.0, s_imm["nees_mean"]
        assert s_imm["gospa_mean"] <= 130.0 and s_imm["gospa_mean"] < 0.9 * s_kf["gospa_mean"], (
            s_imm["gospa_mean"], s_kf["gospa_mean"])
