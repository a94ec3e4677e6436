"""Chi-square quantiles and bands: the tracker's gates and NIS windows, the metrics' NEES and
NIS bands (one definition for the agent and the lab).

``chi2_ppf(p, k)`` is ``scipy.stats.chi2.ppf(p, k)``: for an even ``k`` up to
``CLOSED_FORM_MAX_DOF`` (every gate and band of an agent's step: 2, 4 and ``2 nis_window``) by
bisection on the closed-form CDF, so that a step does not import ``scipy.stats`` (its memory in
every agent process, and a stall at first use); for odd or larger ``k`` as scipy.stats computes
it, ``2 gammaincinv(k / 2, p)`` (``scipy.special``, imported at first use).
"""

from __future__ import annotations

import math
from functools import lru_cache

# past this many degrees of freedom the quantile comes from scipy (the closed form's sum
# has dof / 2 terms per evaluation; the agent's gates and bands use 2, 4 and 2 nis_window)
CLOSED_FORM_MAX_DOF = 400


def _chi2_cdf_even(x: float, dof: int) -> float:
    """The chi-square CDF for an even ``dof`` in closed form:
    ``F(x) = 1 - exp(-x / 2) sum_{i < dof / 2} (x / 2)^i / i!`` (Erlang), the sum's terms in
    logarithms (``(x / 2)^i / i!`` overflows for large ``x``)."""
    half = 0.5 * x
    if half == 0.0:
        return 0.0
    log_half = math.log(half)
    logs = [i * log_half - math.lgamma(i + 1) for i in range(dof // 2)]
    top = max(logs)
    log_sum = top + math.log(math.fsum(math.exp(v - top) for v in logs))
    return -math.expm1(log_sum - half)


def chi2_ppf(probability: float, dof: int) -> float:
    """The chi-square quantile ``chi2.ppf(probability, dof)`` (module docstring for how).

    Parameters
    ----------
    probability : float
        In (0, 1).
    dof : int
        Degrees of freedom, >= 1.
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"chi-square probability must be in (0, 1) (got {probability!r})")
    if dof % 2 or dof > CLOSED_FORM_MAX_DOF:
        from scipy.special import gammaincinv
        # chi2.ppf(p, k) = 2 gammaincinv(k / 2, p), as scipy.stats computes it
        return float(2.0 * gammaincinv(0.5 * dof, probability))
    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while _chi2_cdf_even(hi, dof) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if _chi2_cdf_even(mid, dof) < probability:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@lru_cache(maxsize=64)
def chi2_band(probability: float, dof: int) -> tuple[float, float]:
    """Two-sided ``probability`` band ``(chi2.ppf((1 - p) / 2, dof), chi2.ppf((1 + p) / 2, dof))``."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"band probability must be in (0, 1) (got {probability!r})")
    return chi2_ppf(0.5 * (1.0 - probability), dof), chi2_ppf(0.5 * (1.0 + probability), dof)
