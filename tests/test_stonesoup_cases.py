"""The tracker against Stone Soup 1.9 on the same detections (issue 23): recorded cases
(``tests/data/stonesoup/*.json``, made by ``tests/data/stonesoup/make_cases.py`` with their
provenance), GNN and JPDA: track counts within 5 %, and GOSPA within 5 % at the steps
where both track every target (the whole run's GOSPA differs by track management: see
:func:`figures`)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from agent.tracking import tracker as TR
from common.config import CameraConfig, TrackingConfig
from common.messages import UNKNOWN_TARGET, Detection, Footprint
from experiments.analysis.ospa import gospa

CASES = sorted((Path(__file__).parent / "data" / "stonesoup").glob("*.json"))


def load(path: Path) -> dict:
    return json.loads(path.read_text())


def ours(case: dict, associator: str) -> list[np.ndarray]:
    """Our tracker's confirmed estimates (n, 4) per step, one camera seeing the whole region."""
    hw = float(case["half_width_m"])
    fa = float(case["case"]["false_alarms"])
    pd = float(case["case"]["pd"])
    cfg = dataclasses.replace(TrackingConfig(), associator=associator, accel_sigma_mps2=case["accel_sigma_mps2"],
                              init_velocity_sigma_mps=case["init_velocity_sigma_mps"],
                              gate_probability=case["gate_probability"], clutter_density_per_m2=fa / (2 * hw) ** 2)
    cam = CameraConfig(identities=False, detection_probability=pd, detection_probability_edge=pd,
                       half_width_m=(hw, hw), false_alarms_per_footprint=fa)
    state, out = TR.TrackerState(), []
    for k, scan in enumerate(case["detections"]):
        fp = Footprint("cam", k, (0.0, 0.0), (hw, hw), 2.0, 0.0)
        dets = [Detection("cam", k, UNKNOWN_TARGET, (d[0], d[1]), case["variance_m2"], index=n)
                for n, d in enumerate(scan)]
        state, _ = TR.step(state, k, fp, dets, (), (), cfg, cam, case["dt_s"])
        out.append(np.array([x for x, _ in TR.targets(state)]).reshape(-1, 4))
    return out


def gospa_per_step(case: dict, estimates: list) -> np.ndarray:
    """GOSPA (positions, the summary's c and p) per step."""
    return np.array([gospa(np.array(t)[:, :2], np.array(e).reshape(-1, 4)[:, :2]).distance
                     for t, e in zip(case["truth"], estimates)])


def figures(case: dict, theirs: list, mine: list) -> dict:
    """Mean confirmed tracks per step of each; mean GOSPA of each over the whole run, and over
    the steps at which both hold one confirmed track per target (where the association and
    the filter decide, not when a track is started or deleted)."""
    n = len(case["truth"][0])
    g_t, g_m = gospa_per_step(case, theirs), gospa_per_step(case, mine)
    both = np.array([len(a) == n == len(b) for a, b in zip(theirs, mine)])
    return {"tracks": (float(np.mean([len(e) for e in theirs])), float(np.mean([len(e) for e in mine]))),
            "gospa": (float(g_t.mean()), float(g_m.mean())),
            "gospa_all_tracked": (float(g_t[both].mean()), float(g_m[both].mean())), "steps_all_tracked": int(both.sum())}


def test_the_cases_carry_their_provenance():
    assert CASES
    for path in CASES:
        prov = load(path)["provenance"]
        assert prov["stonesoup"] == "1.9" and prov["date"] and "make_cases.py" in prov["command"]


@pytest.mark.parametrize("associator", ["gnn", "jpda"])
@pytest.mark.parametrize("path", CASES, ids=lambda p: p.stem)
def test_track_counts_and_gospa_within_five_percent_of_stonesoup(path, associator):
    case = load(path)
    f = figures(case, case["stonesoup"][associator], ours(case, associator))
    assert f["tracks"][1] == pytest.approx(f["tracks"][0], rel=0.05)
    # the whole run's GOSPA also counts when tracks are started and deleted (existence here,
    # Stone Soup's 3 detections to start and 3 steps without one to delete): measured, not bounded
    assert f["steps_all_tracked"] >= 0.6 * len(case["truth"])
    assert f["gospa_all_tracked"][1] == pytest.approx(f["gospa_all_tracked"][0], rel=0.05)
