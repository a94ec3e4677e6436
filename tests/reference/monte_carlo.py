"""Matched Monte Carlo of the identity-free tracker (issue 23 item 4): is the filter consistent?

The truth is the filter's own model: each target moves with the white acceleration the
filter assumes (``TrackingConfig.accel_sigma_mps2``, or a chosen one for a mismatched
filter), its velocity drawn from the filter's prior ``N(0, v0^2)``; a camera centred on it
each step (half width ``half_width_m``) detects it with probability ``pd`` with the noise
variance ``variance_m2`` the detections state and reports Poisson clutter of density
``clutter_density_per_m2`` uniform in its footprint. Every target has its own tracker and
camera (independent runs, seeded per run), and :func:`agent.tracking.tracker.step` sees
nothing else: the result is the filter's consistency, not the team's.

Per step the NEES (4 dof) of the confirmed track nearest its target (within ``ASSIGN_M``)
and the NIS (2 dof) of the detection that track took (with JPDA the likeliest).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from agent.tracking import tracker as TR
from common.config import CameraConfig, TrackingConfig
from common.messages import UNKNOWN_TARGET, Detection, Footprint
from common.motion import transition

ASSIGN_M = 25.0   # a confirmed track farther than this from its target is not the target's


@dataclass(frozen=True)
class Result:
    """Per run and step (runs, steps): the NEES of the target's track (NaN: none), the NIS of the
    detection it took (NaN: none), the confirmed tracks; the tracker's NIS monitor's firings
    above its band (``Counters.nis_high``, all runs)."""

    nees_rk: np.ndarray
    nis_rk: np.ndarray
    confirmed: np.ndarray
    nis_high: int = 0

    @property
    def nees(self) -> np.ndarray:
        return self.nees_rk[np.isfinite(self.nees_rk)]

    @property
    def nis(self) -> np.ndarray:
        return self.nis_rk[np.isfinite(self.nis_rk)]

    def band(self, which: str, probability: float = 0.95) -> tuple[float, float]:
        """The two-sided band of the mean of the samples: ``chi2.ppf(., dof n) / n``, ``n`` the
        number of runs (a run's samples are correlated in time; the runs are independent)."""
        from scipy.stats import chi2
        vals, dof = (self.nees_rk, 4) if which == "nees" else (self.nis_rk, 2)
        n = int(np.isfinite(vals).any(axis=1).sum())
        lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], dof * n)
        return float(lo / n), float(hi / n)


def camera(pd: float, clutter_density_per_m2: float, half_width_m: float) -> CameraConfig:
    return CameraConfig(identities=False, detection_probability=pd, detection_probability_edge=pd,
                        half_width_m=(half_width_m, half_width_m),
                        false_alarms_per_footprint=clutter_density_per_m2 * (2.0 * half_width_m) ** 2)


def run(cfg: TrackingConfig, runs: int = 60, steps: int = 60, pd: float = 0.9, clutter_density_per_m2: float = 5e-4,
        variance_m2: float = 4.0, half_width_m: float = 40.0, truth_accel_sigma_mps2: float | None = None,
        truth_turn_rate_rps: float = 0.0, dt_s: float = 1.0, seed: int = 0) -> Result:
    """``runs`` seeded runs of one target and its tracker (see the module docstring).

    ``truth_turn_rate_rps``: the target also turns at this rate (a coordinated turn, for the IMM).
    """
    sigma = cfg.accel_sigma_mps2 if truth_accel_sigma_mps2 is None else truth_accel_sigma_mps2
    cam = camera(pd, clutter_density_per_m2, half_width_m)
    cfg = dataclasses.replace(cfg, clutter_density_per_m2=clutter_density_per_m2)
    f, b = transition(dt_s)
    area = (2.0 * half_width_m) ** 2
    nees, nis = np.full((runs, steps), np.nan), np.full((runs, steps), np.nan)
    confirmed = np.zeros((runs, steps), dtype=int)
    nis_high = 0
    for r in range(runs):
        rng = np.random.default_rng([seed, r])
        x = np.concatenate([np.zeros(2), rng.normal(0.0, cfg.init_velocity_sigma_mps, 2)])
        state = TR.TrackerState()
        for k in range(steps):
            if k:
                if truth_turn_rate_rps:
                    c, s = np.cos(truth_turn_rate_rps * dt_s), np.sin(truth_turn_rate_rps * dt_s)
                    x[2:] = np.array([[c, -s], [s, c]]) @ x[2:]
                x = f @ x + b @ rng.normal(0.0, sigma, 2)
            center = x[:2] + rng.uniform(-0.5, 0.5, 2) * half_width_m
            fp = Footprint("cam", k, (float(center[0]), float(center[1])), (half_width_m, half_width_m), 2.0, 0.0)
            zs = []
            if rng.random() < pd:
                zs.append(x[:2] + rng.normal(0.0, np.sqrt(variance_m2), 2))
            for _ in range(rng.poisson(clutter_density_per_m2 * area)):
                zs.append(center + rng.uniform(-half_width_m, half_width_m, 2))
            order = rng.permutation(len(zs))
            dets = [Detection("cam", k, UNKNOWN_TARGET, (float(zs[j][0]), float(zs[j][1])), variance_m2, index=n)
                    for n, j in enumerate(order.tolist())]
            state, _ = TR.step(state, k, fp, dets, (), (), cfg, cam, dt_s)
            tracks = [t for t in state.tracks.values() if t.confirmed]
            confirmed[r, k] = len(tracks)
            if tracks:
                t = min(tracks, key=lambda t: float(np.sum((t.x[:2] - x[:2]) ** 2)))
                if np.sum((t.x[:2] - x[:2]) ** 2) <= ASSIGN_M ** 2:
                    e = t.x - x
                    nees[r, k] = float(e @ np.linalg.solve(t.P, e))
                    if t.last_detection_step == k and t.nis:
                        nis[r, k] = t.nis[-1]
        nis_high += state.counters.nis_high
    return Result(nees, nis, confirmed, nis_high)
