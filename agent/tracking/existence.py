"""Track existence for a searching team: an IPDA-like score over the looks that covered a track (pure).

A track's score is the log-odds of its target existing, ``L = ln(r / (1 - r))``. Musicki's
IPDA update of the existence probability ``r`` multiplies the odds by ``1 - delta``, so the
score adds a log-likelihood ratio per look (the two views are one)::

    delta = Pd Pg - Pd sum_j l_j          l_j = N(y_j; 0, S_j) / lambda
    L'    = L + ln(1 - delta)             (a look without a detection: ln(1 - Pd Pg))

with ``Pd`` the probability that *this* look detects the target if it exists: the camera's
detection probability at the predicted position times the probability mass of the predicted
position inside the footprint (:func:`look_probability`). A track no footprint covered gets
``Pd = 0`` and keeps its score: not looking is no evidence. ``lambda`` is the clutter density
per m^2; a new track starts at the log-odds of a detection being a new target rather than
clutter, ``ln(beta / lambda)`` (:func:`birth_score`, ``beta`` the density of unseen targets).
A camera without false alarms (``lambda`` at its floor) makes every detection a target: its
tracks are confirmed at birth.

The score is capped at ``ln(r_max / (1 - r_max))`` so that a long-held track is deleted after
a bounded number of misses once its target has gone.
"""

from __future__ import annotations

import math

import numpy as np

_FLOOR = 1e-300   # floor of a probability's logarithm


def logit(probability: float) -> float:
    """``ln(r / (1 - r))`` for ``r`` in (0, 1)."""
    return math.log(probability) - math.log1p(-probability)


def existence(score: np.ndarray | float) -> np.ndarray | float:
    """The existence probability ``r = 1 / (1 + exp(-L))`` of a score (log-odds)."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(score, dtype=float)))


def birth_score(birth_density_per_m2: float, clutter_density_per_m2: float) -> float:
    """The score of a track started at a detection: ``ln(beta / lambda)`` (both > 0)."""
    return math.log(birth_density_per_m2) - math.log(clutter_density_per_m2)


def look_probability(positions_m: np.ndarray, position_covariances: np.ndarray, center_m, half_width_m
                     ) -> np.ndarray:
    """Probability mass of each predicted position inside the footprint's rectangle.

    The axes are taken as independent (the product of the two marginals' masses).

    Parameters
    ----------
    positions_m : ndarray, shape (t, 2)
    position_covariances : ndarray, shape (t, 2, 2)
    center_m, half_width_m : (x, y)

    Returns
    -------
    ndarray, shape (t,), in [0, 1]
    """
    from scipy.special import ndtr
    mu = np.asarray(positions_m, dtype=float).reshape(-1, 2)
    sd = np.sqrt(np.maximum(np.diagonal(np.asarray(position_covariances, dtype=float).reshape(-1, 2, 2),
                                        axis1=1, axis2=2), 1e-12))
    c, h = np.asarray(center_m, dtype=float), np.asarray(half_width_m, dtype=float)
    mass = ndtr((c + h - mu) / sd) - ndtr((c - h - mu) / sd)
    return np.clip(mass[:, 0] * mass[:, 1], 0.0, 1.0)


def likelihood_ratio(d2: np.ndarray, log_det_s: np.ndarray, clutter_density_per_m2: float) -> np.ndarray:
    """``N(y; 0, S) / lambda`` from the innovation's ``d2`` and ``ln det S`` (2-d), any shape."""
    return np.exp(-0.5 * np.asarray(d2) - math.log(2.0 * math.pi) - 0.5 * np.asarray(log_det_s)
                  - math.log(clutter_density_per_m2))


def score_update(score: np.ndarray, pd: np.ndarray, gate_probability: float, ratio_sum: np.ndarray,
                 max_score: float) -> np.ndarray:
    """Each track's score after one look: ``min(L + ln(1 - Pd Pg + Pd sum_j l_j), max_score)``.

    Parameters
    ----------
    score : ndarray, shape (t,)
    pd : ndarray, shape (t,)
        Detection probability of the look (0 for a track it did not cover).
    gate_probability : float
    ratio_sum : ndarray, shape (t,)
        ``sum_j l_j`` over the detections the track took (0: a miss).
    max_score : float
    """
    pd = np.asarray(pd, dtype=float)
    factor = 1.0 - pd * gate_probability + pd * np.asarray(ratio_sum, dtype=float)
    return np.minimum(np.asarray(score, dtype=float) + np.log(np.maximum(factor, _FLOOR)), max_score)
