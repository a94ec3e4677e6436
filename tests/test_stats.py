"""Chi-square quantiles and bands (common.stats) against scipy.stats."""

from __future__ import annotations

import subprocess
import sys

import pytest
from hypothesis import given, settings, strategies as st
from scipy.stats import chi2

from common.stats import CLOSED_FORM_MAX_DOF, chi2_band, chi2_ppf

SETTINGS = settings(derandomize=True, max_examples=150, deadline=None)


def test_chi2_band_is_two_sided():
    lo, hi = chi2_band(0.95, 20)
    assert chi2.cdf(lo, 20) == pytest.approx(0.025) and chi2.cdf(hi, 20) == pytest.approx(0.975)
    assert chi2_band(0.95, 20) == (chi2_ppf(0.5 * (1.0 - 0.95), 20), chi2_ppf(0.5 * (1.0 + 0.95), 20))


@SETTINGS
@given(st.floats(1e-4, 1 - 1e-4), st.integers(1, 3000))
def test_the_quantile_is_scipys_for_every_even_dof(p, half_dof):
    assert chi2_ppf(p, 2 * half_dof) == pytest.approx(chi2.ppf(p, 2 * half_dof), rel=1e-10)


@SETTINGS
@given(st.floats(1e-4, 1 - 1e-4), st.integers(0, 2000))
def test_odd_and_large_dof_quantiles_are_scipy_stats_to_the_bit(p, k):
    dof = 2 * k + 1 if k % 3 else CLOSED_FORM_MAX_DOF + 2 * k + 2
    assert chi2_ppf(p, dof) == float(chi2.ppf(p, dof))


@pytest.mark.parametrize("p", [0.0, 1.0, -0.5, float("nan")])
def test_probabilities_outside_the_open_unit_interval_are_refused(p):
    with pytest.raises(ValueError, match="probability"):
        chi2_ppf(p, 4)
    with pytest.raises(ValueError, match="band probability"):
        chi2_band(p, 4)


@pytest.mark.processes
def test_gates_and_bands_do_not_import_scipy_stats():
    """A step's gates and NIS bands (even dof) come from the closed form: an agent process does
    not load scipy.stats (about 25 MiB) in the middle of a step."""
    code = ("import sys; from agent.tracking import association as A; from common import stats; "
            "A.gate_threshold(0.99, 4); stats.chi2_band(0.99, 20); A.gate_threshold(0.95, 2); "
            "print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr
