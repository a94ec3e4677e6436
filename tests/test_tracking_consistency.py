"""Filter consistency on matched Monte Carlo (issue 23 item 4): the identity-free tracker's
NEES and NIS inside their 95 % bands when its model is the truth's, with P_D < 1 and (JPDA)
clutter, and a mismatched filter flagged (``tests/reference/monte_carlo.py``)."""

from __future__ import annotations

import dataclasses

import pytest

from common.config import TrackingConfig
from experiments.analysis.metrics import filter_consistency
from reference import monte_carlo as MC

# a target that manoeuvres (1 m/s^2 white acceleration), its filter matched; a new target's
# density one per footprint (60 x 60 m), so that a detection starts a track against clutter
MATCHED = dataclasses.replace(TrackingConfig(), accel_sigma_mps2=1.0, birth_density_per_m2=1.0 / 3600.0)
RUN = dict(runs=30, steps=40, pd=0.9, half_width_m=30.0, seed=5)
CLUTTER_PER_M2 = 2e-4     # 0.7 false alarms per footprint, about 0.1 per gate
NO_CLUTTER_PER_M2 = 1e-9


def verdicts(result: MC.Result) -> tuple[str, str]:
    return (filter_consistency(float(result.nees.mean()), result.band("nees")),
            filter_consistency(float(result.nis.mean()), result.band("nis")))


@pytest.mark.parametrize("associator, clutter", [("gnn", NO_CLUTTER_PER_M2), ("jpda", CLUTTER_PER_M2)])
def test_a_matched_filter_is_consistent(associator, clutter):
    result = MC.run(dataclasses.replace(MATCHED, associator=associator), clutter_density_per_m2=clutter, **RUN)
    # the target is tracked most of the time: the samples are the target's track's
    assert len(result.nees) >= 0.8 * RUN["runs"] * RUN["steps"]
    assert verdicts(result) == ("consistent", "consistent")
    # (GNN in clutter takes a false alarm for the target now and then: not consistent on every seed)


@pytest.mark.parametrize("associator, clutter", [("gnn", NO_CLUTTER_PER_M2), ("jpda", CLUTTER_PER_M2)])
def test_a_filter_with_ten_times_too_little_process_noise_is_flagged(associator, clutter):
    low = dataclasses.replace(MATCHED, accel_sigma_mps2=0.1, associator=associator)
    truth = dict(RUN, clutter_density_per_m2=clutter, truth_accel_sigma_mps2=MATCHED.accel_sigma_mps2)
    # without the tracker's NIS monitor the NEES flags it; without clutter the NIS too (no truth
    # needed); in clutter the gate censors the largest innovations and the likeliest detection's NIS
    # stays inside its band
    nees, nis = verdicts(MC.run(dataclasses.replace(low, nis_action="none"), **truth))
    assert nees == "over-confident"
    if clutter == NO_CLUTTER_PER_M2:
        assert nis == "over-confident"
    # with it (the default) the NEES still flags it, and the monitor fires more than on the matched filter
    monitored = MC.run(low, **truth)
    assert verdicts(monitored)[0] == "over-confident"
    matched = MC.run(dataclasses.replace(MATCHED, associator=associator), **dict(truth, truth_accel_sigma_mps2=None))
    assert monitored.nis_high > matched.nis_high
