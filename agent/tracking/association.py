"""Data association for detections without identities: gating, GNN and JPDA (pure functions).

Stone Soup's split, kept small: the data are arrays (predicted measurements, innovation
covariances, detections) and every function here has one role; the tracker
(``agent.tracking.tracker``) owns the tracks and applies what these functions decide.

Gating (chi-square on the innovation)::

    y_ij = z_j - H x_i,   S_ij = H P_i H^T + R_j,   d2_ij = y_ij^T S_ij^-1 y_ij
    gated_ij  <=>  d2_ij <= chi2.ppf(p_gate, dof)

For ``dof = 2`` the quantile has the closed form ``-2 ln(1 - p)`` (no scipy import).

Global nearest neighbour (:func:`gnn`): among the assignments that use gated pairs only (each
track at most one detection, each detection at most one track), the one with the most pairs,
and among those the least summed ``d2`` (``scipy.optimize.linear_sum_assignment`` on ``d2``
with ungated pairs at a cost above any sum of gated ones).

Joint probabilistic data association (:func:`jpda`, Bar-Shalom's parametric JPDA): every
feasible joint event ``theta`` of a cluster of tracks and detections (connected through their
gates) has::

    P(theta) ~ prod_{(i, j) in theta} Pd_i N(y_ij; 0, S_ij) / lambda
               * prod_{i missed in theta} (1 - Pd_i Pg)

(``lambda`` the clutter density per m^2, ``Pg`` the gate probability); the marginal
``beta_ij`` sums the events that pair ``i`` with ``j``, ``beta_i0 = 1 - sum_j beta_ij``.
The marginals are exact for a cluster of any number of tracks and at most
``JPDA_MAX_DETECTIONS`` detections (:func:`_marginals`: a forward-backward sum over the tracks
whose state is the set of detections already used, ``t 2^m`` terms instead of the events'
``~(m + 1)^t``); a cluster with more detections takes the GNN assignment as hard weights (0
or 1), counted in the result. Why exact for many tracks (measured, docs/tracking.md): in
clutter a target's confirmed track shares its cluster with the tentative tracks of false
alarms around it; their old limit of six tracks sent such clusters to GNN, whose ``d2`` cost
gave the target's detection to a tentative track with a wide gate, and the confirmed track
coasted, over-confident (matched Monte Carlo NEES 6.4, band 3.3-4.8).

With the spread of means: the tracker's PDA update (``agent.tracking.tracker``) is the
moments of the mixture ``beta_i0 N(x, P) + sum_j beta_ij N(x_j, P_j)``, whose covariance
holds ``sum beta (x_j - x_bar)(x_j - x_bar)^T``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from common.stats import chi2_ppf

JPDA_MAX_DETECTIONS = 10   # a cluster with more detections falls back to GNN weights (2^m sums)
# an ungated pair's cost in the GNN matrix is this plus the sum of every gated cost
_UNGATED_MARGIN = 1.0e6


@lru_cache(maxsize=64)
def gate_threshold(probability: float, dof: int = 2) -> float:
    """The chi-square quantile ``chi2.ppf(probability, dof)`` a gated ``d2`` stays below.

    ``dof = 2`` in closed form ``-2 ln(1 - p)``; other ``dof`` by :func:`common.stats.chi2_ppf`.
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1) (got {probability!r})")
    if dof == 2:
        # chi2 cdf with 2 dof is 1 - exp(-x / 2)
        return -2.0 * math.log1p(-probability)
    return chi2_ppf(probability, dof)


@dataclass(frozen=True, eq=False)
class Innovations:
    """Every track against every detection of one scan.

    Attributes
    ----------
    y : ndarray, shape (t, m, 2)
        ``z_j - H x_i``.
    s : ndarray, shape (t, m, 2, 2)
        ``H P_i H^T + R_j``.
    d2 : ndarray, shape (t, m)
        Squared Mahalanobis distance ``y^T S^-1 y``.
    log_det_s : ndarray, shape (t, m)
    """

    y: np.ndarray
    s: np.ndarray
    d2: np.ndarray
    log_det_s: np.ndarray


def innovations(zhat: np.ndarray, hph: np.ndarray, z: np.ndarray, r: np.ndarray) -> Innovations:
    """Innovations of ``m`` detections against ``t`` predicted measurements (eq. 3.18/3.19).

    Parameters
    ----------
    zhat : ndarray, shape (t, 2)
        ``H x_i``.
    hph : ndarray, shape (t, 2, 2)
        ``H P_i H^T``.
    z : ndarray, shape (m, 2)
    r : ndarray, shape (m, 2, 2)
        Measurement covariances.
    """
    zhat, hph = np.asarray(zhat, dtype=float).reshape(-1, 2), np.asarray(hph, dtype=float).reshape(-1, 2, 2)
    z, r = np.asarray(z, dtype=float).reshape(-1, 2), np.asarray(r, dtype=float).reshape(-1, 2, 2)
    # y = z - H x (3.18)
    y = z[None, :, :] - zhat[:, None, :]
    # S = H P H^T + R (3.19)
    s = hph[:, None] + r[None, :]
    a, b, c, d = s[..., 0, 0], s[..., 0, 1], s[..., 1, 0], s[..., 1, 1]
    det = a * d - b * c
    # y^T S^-1 y with the closed-form 2x2 inverse
    d2 = (d * y[..., 0] ** 2 - (b + c) * y[..., 0] * y[..., 1] + a * y[..., 1] ** 2) / det
    return Innovations(y=y, s=s, d2=d2, log_det_s=np.log(det))


def gate(d2: np.ndarray, threshold: float) -> np.ndarray:
    """Which pairs fall inside the gate: ``d2 <= threshold``, shape of ``d2`` (bool)."""
    return np.asarray(d2) <= threshold


def gnn(d2: np.ndarray, gated: np.ndarray) -> list[tuple[int, int]]:
    """Global nearest neighbour: ``(track, detection)`` pairs, sorted by track.

    The most gated pairs, then the least summed ``d2`` among those (see the module docstring).

    Parameters
    ----------
    d2 : ndarray, shape (t, m)
    gated : ndarray, shape (t, m), bool
    """
    d2 = np.asarray(d2, dtype=float)
    gated = np.asarray(gated, dtype=bool)
    if d2.size == 0 or not gated.any():
        return []
    # only rows and columns with a gated pair take part (smaller problem, same optimum)
    rows = np.flatnonzero(gated.any(axis=1))
    cols = np.flatnonzero(gated.any(axis=0))
    sub_g = gated[np.ix_(rows, cols)]
    sub = d2[np.ix_(rows, cols)]
    big = _UNGATED_MARGIN + float(np.sum(sub[sub_g]))
    cost = np.where(sub_g, sub, big)
    from scipy.optimize import linear_sum_assignment
    r, c = linear_sum_assignment(cost)
    return sorted((int(rows[i]), int(cols[j])) for i, j in zip(r, c) if sub_g[i, j])


def clusters(gated: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Connected components of the gating graph: ``(track indices, detection indices)`` each,
    tracks without any gated detection left out."""
    gated = np.asarray(gated, dtype=bool)
    t, m = gated.shape
    seen_t = np.zeros(t, dtype=bool)
    out = []
    for start in range(t):
        if seen_t[start] or not gated[start].any():
            continue
        tracks, dets = {start}, set()
        todo = [start]
        seen_t[start] = True
        while todo:
            i = todo.pop()
            for j in np.flatnonzero(gated[i]).tolist():
                if j in dets:
                    continue
                dets.add(j)
                for i2 in np.flatnonzero(gated[:, j]).tolist():
                    if not seen_t[i2]:
                        seen_t[i2] = True
                        tracks.add(i2)
                        todo.append(i2)
        out.append((np.array(sorted(tracks)), np.array(sorted(dets))))
    return out


@dataclass(frozen=True, eq=False)
class JpdaWeights:
    """Association weights of one scan.

    Attributes
    ----------
    beta : ndarray, shape (t, m)
        ``beta_ij``: probability that detection ``j`` is track ``i``'s.
    beta_miss : ndarray, shape (t,)
        ``beta_i0``: probability that track ``i`` has none of them.
    fallbacks : int
        Clusters too large to enumerate, given GNN's hard weights instead.
    """

    beta: np.ndarray
    beta_miss: np.ndarray
    fallbacks: int = 0


def _marginals(pair: np.ndarray, miss: np.ndarray, gated: np.ndarray) -> np.ndarray:
    """Exact JPDA marginals of one cluster: ``beta`` (t, m) from the pair weights ``pair`` (t, m)
    (``Pd N / lambda``), the miss weights ``miss`` (t,) and ``gated`` (t, m).

    ``f_i(U)``: the summed weight of the events of tracks ``0..i-1`` that use exactly the
    detections ``U``; ``b_i(U)``: of tracks ``i..t-1`` given ``U`` used. Then
    ``beta_ij = sum_{U not holding j} f_i(U) w_ij b_{i+1}(U + j) / b_0({})``.
    A track's weights may be scaled by any factor (each event takes one of them per track):
    :func:`jpda` passes them relative to the track's largest, so that nothing overflows.
    """
    t, m = gated.shape
    w, a = np.where(gated, pair, 0.0), miss
    n = 1 << m
    masks = np.arange(n)
    has = [(masks >> j) & 1 == 1 for j in range(m)]
    f = np.zeros((t + 1, n))
    f[0, 0] = 1.0
    for i in range(t):
        f[i + 1] = f[i] * a[i]
        for j in np.flatnonzero(gated[i]).tolist():
            bit = 1 << j
            f[i + 1, has[j]] += f[i, masks[has[j]] ^ bit] * w[i, j]
    b = np.ones((t + 1, n))
    for i in range(t - 1, -1, -1):
        b[i] = b[i + 1] * a[i]
        for j in np.flatnonzero(gated[i]).tolist():
            free = ~has[j]
            b[i, free] += w[i, j] * b[i + 1, masks[free] | (1 << j)]
    beta = np.zeros((t, m))
    for i in range(t):
        for j in np.flatnonzero(gated[i]).tolist():
            free = ~has[j]
            beta[i, j] = w[i, j] * float(f[i, free] @ b[i + 1, masks[free] | (1 << j)])
    return beta / b[0, 0]


def jpda(inn: Innovations, gated: np.ndarray, pd: np.ndarray, gate_probability: float,
         clutter_density_per_m2: float) -> JpdaWeights:
    """JPDA marginal association weights of one scan (see the module docstring).

    Parameters
    ----------
    inn : Innovations
        Of ``t`` tracks against ``m`` detections.
    gated : ndarray, shape (t, m), bool
    pd : ndarray, shape (t,)
        Each track's detection probability in (0, 1].
    gate_probability : float
        ``Pg``.
    clutter_density_per_m2 : float
        ``lambda`` > 0.
    """
    gated = np.asarray(gated, dtype=bool)
    t, m = gated.shape
    pd = np.asarray(pd, dtype=float).reshape(t)
    beta = np.zeros((t, m))
    beta_miss = np.ones(t)
    fallbacks = 0
    if t == 0 or m == 0:
        return JpdaWeights(beta, beta_miss)
    # ln(Pd N(y; 0, S) / lambda), N = exp(-d2 / 2) / (2 pi sqrt det S)
    log_pair = (np.log(pd)[:, None] - 0.5 * inn.d2 - math.log(2.0 * math.pi) - 0.5 * inn.log_det_s
                - math.log(clutter_density_per_m2))
    # ln(1 - Pd Pg)
    log_miss = np.log1p(-pd * gate_probability)
    for rows, cols in clusters(gated):
        g = gated[np.ix_(rows, cols)]
        if len(cols) > JPDA_MAX_DETECTIONS:
            fallbacks += 1
            for i, j in gnn(inn.d2[np.ix_(rows, cols)], g):
                beta[rows[i], cols[j]] = 1.0
                beta_miss[rows[i]] = 0.0
            continue
        # weights relative to each track's largest, in logs first (exp of a large ratio overflows)
        lp = np.where(g, log_pair[np.ix_(rows, cols)], -np.inf)
        top = np.maximum(log_miss[rows], lp.max(axis=1))
        b = _marginals(np.exp(lp - top[:, None]), np.exp(log_miss[rows] - top), g)
        beta[np.ix_(rows, cols)] = b
        beta_miss[rows] = np.maximum(0.0, 1.0 - b.sum(axis=1))
    return JpdaWeights(beta, beta_miss, fallbacks)
