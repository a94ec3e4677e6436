"""95 % intervals of means and of paired differences, and the seeds a chosen interval needs.

Pure functions of numbers (numpy and scipy only). A sweep's runs that share a seed share
everything the seed fixes (targets, start, sensor noise); what differs between two cells is
what the cells set (the loss, a variant's fields). The difference of two cells is therefore
estimated seed by seed (:func:`paired_interval`): the seed-to-seed spread common to both
cells cancels, and the interval is the paired t-interval of the per-seed differences.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping

import numpy as np
from scipy.stats import t as student_t

LEVEL = 0.95


def _finite(values: Iterable[float | None]) -> np.ndarray:
    a = np.asarray([v for v in values if v is not None], dtype=float)
    return a[np.isfinite(a)]


def mean_ci95(values: Iterable[float | None]) -> tuple[float, float, int]:
    """Mean, 95 % CI half-width (Student t) and count of the finite values.

    ``half = t.ppf(0.975, n - 1) * s / sqrt(n)`` with the sample standard deviation ``s``
    (ddof = 1). With one value the interval is undefined: NaN. With none: (NaN, NaN, 0).
    """
    a = _finite(values)
    n = int(a.size)
    if n == 0:
        return math.nan, math.nan, 0
    mean = float(a.mean())
    if n == 1:
        return mean, math.nan, 1
    s = float(a.std(ddof=1))
    # CI half-width = t_{0.975, n-1} * s / sqrt(n)
    return mean, float(student_t.ppf(0.5 + LEVEL / 2, n - 1) * s / math.sqrt(n)), n


def interval95(values: Iterable[float | None], bounds: tuple[float, float] = (-math.inf, math.inf)
               ) -> tuple[float, float, float, int]:
    """Mean, the 95 % interval's ends and the count of the finite values: the Student t
    interval ``mean -+ half`` of :func:`mean_ci95` clipped to ``bounds``, the values the metric
    can take (a fraction's [0, 1], a count's [0, inf)). The true mean lies in ``bounds``, so
    clipping never excludes it: the coverage stays the t-interval's. One value: NaN ends."""
    mean, half, n = mean_ci95(values)
    if not math.isfinite(half):
        return mean, math.nan, math.nan, n
    lo, hi = bounds
    return mean, min(max(mean - half, lo), hi), max(min(mean + half, hi), lo), n


def difference_bounds(bounds: tuple[float, float]) -> tuple[float, float]:
    """The values a difference of two values in ``bounds = (lo, hi)`` can take:
    ``(lo - hi, hi - lo)``; a fraction's [0, 1] gives [-1, 1], a count's [0, inf) no bound."""
    lo, hi = bounds
    return lo - hi, hi - lo


def paired_interval(treated: Mapping[int, float | None], baseline: Mapping[int, float | None],
                    bounds: tuple[float, float] = (-math.inf, math.inf)) -> tuple[float, float, float, float, int]:
    """The mean difference ``treated - baseline`` over the seeds both hold a finite value for,
    its 95 % paired t-interval and the differences' standard deviation.

    Parameters
    ----------
    treated, baseline : mapping of seed to value
        One value per seed (None or NaN: no value; such a seed is left out of both).
    bounds : (lo, hi)
        The values the metric can take (e.g. (0, 1) for a fraction): the interval is clipped
        to :func:`difference_bounds` of them. The true mean difference lies there, so clipping
        cannot exclude it (the coverage stays the t-interval's), and as that range holds 0,
        clipping never changes whether the interval excludes 0: that is the paired t-test at 5 %.

    Returns
    -------
    (mean, lo, hi, sd, n) : the mean difference, the interval's ends, the sample standard
    deviation of the differences (ddof = 1) and the number of pairs; NaN ends and sd below
    two pairs, NaN mean with none.
    """
    diffs = []
    for seed in sorted(set(treated) & set(baseline)):
        a, b = treated[seed], baseline[seed]
        if a is not None and b is not None and math.isfinite(a) and math.isfinite(b):
            diffs.append(float(a) - float(b))
    mean, lo, hi, n = interval95(diffs, difference_bounds(bounds))
    sd = float(np.std(diffs, ddof=1)) if n >= 2 else math.nan
    return mean, lo, hi, sd, n


def excludes_zero(lo: float, hi: float) -> bool:
    """Whether the interval ``[lo, hi]`` lies wholly on one side of 0 (False when undefined)."""
    return bool(math.isfinite(lo) and math.isfinite(hi) and (lo > 0.0 or hi < 0.0))


def seeds_needed(sd: float, half_width: float, max_seeds: int = 100_000) -> int | None:
    """The fewest seeds ``n >= 2`` whose 95 % t-interval half-width
    ``t.ppf(0.975, n - 1) * sd / sqrt(n)`` is at most ``half_width``, for a spread ``sd``
    (of a cell's values, or of paired differences) estimated from a pilot; None when ``sd``
    is unknown (NaN) or more than ``max_seeds`` would be needed.

    The pilot's ``sd`` is itself an estimate: the count is a plug-in, and a run with that many
    seeds gets about the asked half-width, wider about half the time.
    """
    if not (math.isfinite(sd) and sd >= 0.0) or not half_width > 0.0:
        return None
    if sd == 0.0:
        return 2

    def half(n: int) -> float:
        return float(student_t.ppf(0.5 + LEVEL / 2, n - 1)) * sd / math.sqrt(n)

    # the half-width falls with n: the normal approximation starts the search, then walk
    n = max(2, math.ceil((1.959963984540054 * sd / half_width) ** 2))
    if n > max_seeds:
        return None
    while n > 2 and half(n - 1) <= half_width:
        n -= 1
    while half(n) > half_width:
        n += 1
        if n > max_seeds:
            return None
    return n
