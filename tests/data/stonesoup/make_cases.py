"""Recorded Stone Soup cases for tests/test_stonesoup_cases.py (issue 23: the tracker against
Stone Soup on the same detections). Run by hand, not in CI, in a venv with Stone Soup::

    python3 -m venv /tmp/ss && /tmp/ss/bin/pip install stonesoup==1.9
    /tmp/ss/bin/python tests/data/stonesoup/make_cases.py

It simulates seeded detections (targets with white acceleration, P_D < 1, uniform clutter over
one camera's footprint that sees the whole region), runs Stone Soup's GNN
(``GNNWith2DAssignment`` on Mahalanobis distance) and JPDA (``JPDA`` on ``PDAHypothesiser``,
``MultiTargetMixtureTracker``) on them with the project's filter model (discrete white
acceleration ``Q = sigma^2 B B^T``, ``R = var I2``, prior ``diag(R, R, v0^2, v0^2)`` at the
detection), and writes ``<case>.json``: the detections, Stone Soup's confirmed estimates per
step and the provenance (Stone Soup version, date, command). Nothing here imports the
project: the comparison is the test's.
"""

from __future__ import annotations

import datetime
import json
import sys
from pathlib import Path

import numpy as np
import stonesoup
from stonesoup.dataassociator.neighbour import GNNWith2DAssignment
from stonesoup.dataassociator.probability import JPDA
from stonesoup.deleter.time import UpdateTimeStepsDeleter
from stonesoup.hypothesiser.distance import DistanceHypothesiser
from stonesoup.hypothesiser.probability import PDAHypothesiser
from stonesoup.initiator.simple import MultiMeasurementInitiator
from stonesoup.measures import Mahalanobis
from stonesoup.models.base import LinearModel, GaussianModel
from stonesoup.models.measurement.linear import LinearGaussian
from stonesoup.models.transition.base import TransitionModel
from stonesoup.predictor.kalman import KalmanPredictor
from stonesoup.tracker.simple import MultiTargetMixtureTracker, MultiTargetTracker
from stonesoup.types.array import CovarianceMatrix, StateVector
from stonesoup.types.detection import Detection
from stonesoup.types.state import GaussianState
from stonesoup.updater.kalman import KalmanUpdater
from stonesoup.base import Property

HERE = Path(__file__).parent
START = datetime.datetime(2026, 1, 1)

CASES = {
    # name: targets, steps, P_D, false alarms per scan, seed
    "pd09_clutter5": dict(targets=5, steps=60, pd=0.9, false_alarms=5.0, seed=1),
    "pd08_clutter10": dict(targets=6, steps=60, pd=0.8, false_alarms=10.0, seed=2),
}
DT_S = 1.0
ACCEL_SIGMA_MPS2 = 0.5
VARIANCE_M2 = 4.0
INIT_VELOCITY_SIGMA_MPS = 10.0
HALF_WIDTH_M = 500.0
GATE_PROBABILITY = 0.99
MIN_POINTS = 3          # Stone Soup's initiator: confirmed after this many associated detections
DELETE_STEPS = 3        # ... deleted after this many steps without one


class WhiteAcceleration(LinearModel, GaussianModel, TransitionModel):
    """The project's motion model in Stone Soup's state order ``[x, vx, y, vy]``:
    ``F`` constant velocity, ``Q = sigma^2 B B^T``, ``B = [dt^2 / 2, dt]`` per axis."""

    sigma: float = Property(doc="white acceleration std, m/s^2")

    @property
    def ndim_state(self):
        return 4

    def matrix(self, time_interval=None, **kwargs):
        dt = time_interval.total_seconds()
        f = np.array([[1.0, dt], [0.0, 1.0]])
        return np.kron(np.eye(2), f)

    def covar(self, time_interval=None, **kwargs):
        dt = time_interval.total_seconds()
        b = np.array([[0.5 * dt * dt], [dt]])
        return CovarianceMatrix(np.kron(np.eye(2), self.sigma ** 2 * (b @ b.T)))


def simulate(targets: int, steps: int, pd: float, false_alarms: float, seed: int) -> list[list[list[float]]]:
    """Per step the detections ``[x, y, is_target]`` (shuffled) and the true states."""
    rng = np.random.default_rng(seed)
    x = np.hstack([rng.uniform(-0.8, 0.8, (targets, 2)) * HALF_WIDTH_M, rng.normal(0.0, 5.0, (targets, 2))])
    b = np.array([[0.5 * DT_S ** 2, 0.0], [0.0, 0.5 * DT_S ** 2], [DT_S, 0.0], [0.0, DT_S]])
    f = np.eye(4)
    f[0, 2] = f[1, 3] = DT_S
    scans, truths = [], []
    for k in range(steps):
        if k:
            x = x @ f.T + rng.normal(0.0, ACCEL_SIGMA_MPS2, (targets, 2)) @ b.T
        dets = [[*(x[i, :2] + rng.normal(0.0, np.sqrt(VARIANCE_M2), 2)).tolist(), 1]
                for i in range(targets) if rng.random() < pd]
        dets += [[*rng.uniform(-HALF_WIDTH_M, HALF_WIDTH_M, 2).tolist(), 0] for _ in range(rng.poisson(false_alarms))]
        order = rng.permutation(len(dets))
        scans.append([dets[j] for j in order.tolist()])
        truths.append(x.tolist())
    return scans, truths


def run_stonesoup(scans, associator: str, pd: float, false_alarms: float) -> list[list[list[float]]]:
    """Stone Soup's confirmed tracks' estimates ``[x, y, vx, vy]`` per step."""
    transition = WhiteAcceleration(sigma=ACCEL_SIGMA_MPS2)
    measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=np.eye(2) * VARIANCE_M2)
    predictor = KalmanPredictor(transition)
    updater = KalmanUpdater(measurement)
    density = false_alarms / (2.0 * HALF_WIDTH_M) ** 2
    gate_distance = float(np.sqrt(-2.0 * np.log1p(-GATE_PROBABILITY)))
    deleter = UpdateTimeStepsDeleter(DELETE_STEPS)
    prior = GaussianState(StateVector([0, 0, 0, 0]),
                          CovarianceMatrix(np.diag([VARIANCE_M2, INIT_VELOCITY_SIGMA_MPS ** 2] * 2)))
    gnn = GNNWith2DAssignment(DistanceHypothesiser(predictor, updater, Mahalanobis(), missed_distance=gate_distance))
    initiator = MultiMeasurementInitiator(prior, deleter, gnn, updater, measurement_model=measurement,
                                          min_points=MIN_POINTS)
    detections = []
    for k, dets in enumerate(scans):
        t = START + datetime.timedelta(seconds=k * DT_S)
        detections.append((t, {Detection(StateVector([d[0], d[1]]), timestamp=t, measurement_model=measurement)
                               for d in dets}))
    if associator == "gnn":
        tracker = MultiTargetTracker(initiator=initiator, deleter=deleter, detector=detections,
                                     data_associator=gnn, updater=updater)
    else:
        jpda = JPDA(PDAHypothesiser(predictor, updater, clutter_spatial_density=density, prob_detect=pd,
                                    prob_gate=GATE_PROBABILITY))
        tracker = MultiTargetMixtureTracker(initiator=initiator, deleter=deleter, detector=detections,
                                            data_associator=jpda, updater=updater)
    out = []
    for _, tracks in tracker:
        est = []
        for track in sorted(tracks, key=lambda tr: tr.id):
            sv = np.asarray(track.state_vector, dtype=float).ravel()
            est.append([sv[0], sv[2], sv[1], sv[3]])
        out.append(est)
    return out


def main() -> None:
    for name, case in CASES.items():
        scans, truths = simulate(**case)
        result = {
            "provenance": {"stonesoup": stonesoup.__version__, "date": datetime.date.today().isoformat(),
                           "command": "python tests/data/stonesoup/make_cases.py", "python": sys.version.split()[0]},
            "case": case, "dt_s": DT_S, "accel_sigma_mps2": ACCEL_SIGMA_MPS2, "variance_m2": VARIANCE_M2,
            "init_velocity_sigma_mps": INIT_VELOCITY_SIGMA_MPS, "half_width_m": HALF_WIDTH_M,
            "gate_probability": GATE_PROBABILITY, "min_points": MIN_POINTS, "delete_steps": DELETE_STEPS,
            "detections": scans, "truth": truths,
            "stonesoup": {a: run_stonesoup(scans, a, case["pd"], case["false_alarms"]) for a in ("gnn", "jpda")},
        }
        (HERE / f"{name}.json").write_text(json.dumps(result, separators=(",", ":")) + "\n")
        print(name, {a: float(np.mean([len(e) for e in v])) for a, v in result["stonesoup"].items()})


if __name__ == "__main__":
    main()
