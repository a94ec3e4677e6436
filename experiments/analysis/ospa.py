"""OSPA and GOSPA distances between two finite sets of 2-D points.

* OSPA: D. Schuhmacher, B.-T. Vo, B.-N. Vo, "A consistent metric for performance
  evaluation of multi-object filters", IEEE Trans. Signal Processing 56(8), 2008.
* GOSPA: A. S. Rahmathullah, A. F. Garcia-Fernandez, L. Svensson, "Generalized optimal
  sub-pattern assignment metric", FUSION 2017, with ``alpha = 2``, which splits the
  distance into a localisation part (assigned pairs), a missed part (truth points left
  unassigned) and a false part (estimate points left unassigned).

Both use the cut-off distance ``d_c(x, y) = min(|x - y|, c)`` and an order ``p >= 1``;
the optimal assignment comes from :func:`scipy.optimize.linear_sum_assignment`.
Defaults ``c = 100 m``, ``p = 2``; every result states the ``c_m`` and ``p`` it used.

Empty-set conventions: both sets empty gives 0 for both distances; exactly one empty
gives OSPA ``= c`` and GOSPA ``= (c^p / 2 * n)^(1/p)`` for ``n`` points in the other set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

DEFAULT_C_M = 100.0
DEFAULT_P = 2.0


@dataclass(frozen=True)
class OspaResult:
    """OSPA of order ``p`` with cut-off ``c_m``.

    ``distance**p == localisation + cardinality`` where both parts are already divided
    by ``max(m, n)`` (unit m^p).
    """

    distance: float
    localisation: float
    cardinality: float
    c_m: float
    p: float


@dataclass(frozen=True)
class GospaResult:
    """GOSPA (alpha = 2) of order ``p`` with cut-off ``c_m``.

    The parts are the additive terms of ``GOSPA^p`` (unit m^p, as in Rahmathullah et al.):
    ``distance = (localisation + missed + false) ** (1 / p)``;
    ``missed = c^p / 2 * n_missed`` and ``false = c^p / 2 * n_false``.
    """

    distance: float
    localisation: float
    missed: float
    false: float
    n_assigned: int
    n_missed: int
    n_false: int
    c_m: float
    p: float


def _points(name: str, pts) -> np.ndarray:
    a = np.asarray(pts, dtype=float)
    if a.size == 0:
        return np.zeros((0, 2))
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n, 2), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite coordinates")
    return a


def _check(c_m: float, p: float) -> tuple[float, float]:
    c_m, p = float(c_m), float(p)
    if not (math.isfinite(c_m) and c_m > 0.0):
        raise ValueError(f"cut-off c must be a positive finite distance, got {c_m!r}")
    if not (math.isfinite(p) and p >= 1.0):
        raise ValueError(f"order p must be finite and >= 1, got {p!r}")
    return c_m, p


def _cut_cost(x: np.ndarray, y: np.ndarray, c_m: float, p: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise distances, shape (m, n), and their cut-off p-th powers ``min(d, c)^p``."""
    d = np.hypot(x[:, None, 0] - y[None, :, 0], x[:, None, 1] - y[None, :, 1])
    return d, np.minimum(d, c_m) ** p


def ospa_result(x, y, c_m: float = DEFAULT_C_M, p: float = DEFAULT_P) -> OspaResult:
    """OSPA between point sets ``x`` (m, 2) and ``y`` (n, 2); symmetric in its arguments."""
    c_m, p = _check(c_m, p)
    x, y = _points("x", x), _points("y", y)
    m, n = len(x), len(y)
    if m == 0 and n == 0:
        return OspaResult(0.0, 0.0, 0.0, c_m, p)
    if m == 0 or n == 0:
        return OspaResult(c_m, 0.0, c_m ** p, c_m, p)
    _, cost = _cut_cost(x, y, c_m, p)
    rows, cols = linear_sum_assignment(cost)
    big = max(m, n)
    # d_p^(c) = ( (1/n) (min_pi sum_i d_c(x_i, y_pi(i))^p + c^p (n - m)) )^(1/p), m <= n
    loc = float(cost[rows, cols].sum()) / big
    card = c_m ** p * abs(n - m) / big
    return OspaResult((loc + card) ** (1.0 / p), loc, card, c_m, p)


def ospa(x, y, c_m: float = DEFAULT_C_M, p: float = DEFAULT_P) -> float:
    """OSPA distance (metres) between point sets ``x`` (m, 2) and ``y`` (n, 2)."""
    return ospa_result(x, y, c_m, p).distance


def gospa(truth, estimates, c_m: float = DEFAULT_C_M, p: float = DEFAULT_P) -> GospaResult:
    """GOSPA (alpha = 2) between true points (m, 2) and estimated points (n, 2).

    With alpha = 2 a pair at distance ``>= c`` costs as much assigned as left as one
    missed plus one false point (``c^p``), so such pairs are reported as missed and false;
    the distance is the same either way.
    """
    return gospa_assignment(truth, estimates, c_m, p)[0]


def gospa_assignment(truth, estimates, c_m: float = DEFAULT_C_M, p: float = DEFAULT_P
                     ) -> tuple[GospaResult, np.ndarray]:
    """:func:`gospa` and its optimal assignment: the pairs ``(truth row, estimate row)`` closer
    than ``c`` (shape (n_assigned, 2), int, by truth row). Every other truth point is missed,
    every other estimate false."""
    c_m, p = _check(c_m, p)
    x, y = _points("truth", truth), _points("estimates", estimates)
    m, n = len(x), len(y)
    half = c_m ** p / 2.0
    n_assigned, loc = 0, 0.0
    pairs = np.zeros((0, 2), dtype=np.int64)
    if m and n:
        d, cost = _cut_cost(x, y, c_m, p)
        rows, cols = linear_sum_assignment(cost)
        close = d[rows, cols] < c_m
        n_assigned = int(close.sum())
        loc = float(cost[rows, cols][close].sum())
        pairs = np.column_stack([rows[close], cols[close]]).astype(np.int64)
    n_missed, n_false = m - n_assigned, n - n_assigned
    # GOSPA^p = sum_assigned d^p + c^p/alpha (|X| + |Y| - 2 |assigned|), alpha = 2
    missed, false = half * n_missed, half * n_false
    return GospaResult(distance=(loc + missed + false) ** (1.0 / p), localisation=loc,
                       missed=missed, false=false, n_assigned=n_assigned, n_missed=n_missed,
                       n_false=n_false, c_m=c_m, p=p), pairs
