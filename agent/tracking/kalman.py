"""Target state estimation (thesis 3.8, eq. 3.16-3.22) and track-to-track fusion.

One Kalman filter per target id (identities are known, 3.4), on the motion model of
``common.motion``: state ``[x, y, vx, vy]``, ``F`` of eq. 3.10, ``Q = sigma_a^2 B B^T``
(white acceleration of ``TrackingConfig.accel_sigma_mps2``), unknown target input
``u = 0``, measurement ``z = H x + v`` with ``H = [I2 0]`` and ``R = variance_m2 I2`` from
each :class:`~common.messages.Detection` (eq. 3.12).

Filter equations::

    x = F x                                  (3.16)
    P = F P F^T + Q                          (3.17)
    y = z - H x                              (3.18)
    S = H P H^T + R                          (3.19)
    K = P H^T S^-1                           (3.20)
    x = x + K y                              (3.21)
    P = (I - K H) P (I - K H)^T + K R K^T    (3.22, Joseph form)

The update is the arithmetic of filterpy's ``KalmanFilter.update``, call for call, as a pure
function of ``(x, P, z, R)`` (no filter object is kept; tests check it bit for bit against a
fresh ``KalmanFilter``), with a closed-form 2x2 inverse of ``S``. It uses the Joseph form:
equal to eq. 3.22 ``P = (I - K H) P`` for the optimal gain, but symmetric positive definite
under rounding. :func:`update` applies the detections of one step to all targets at once
(:func:`_kf_update_batch`, bit for bit the per-detection update; the tests compare it with a
one-at-a-time reference). The prediction ``n`` steps ahead is
``x = F^n x``, ``P = F^n P F^nT + Q_n``, reflected at the region's walls step by step as the
truth moves (``x' = b(x)``,
``P' = J P J^T``): ``common.motion.predict_reflected``, the one multi-step prediction, used
by :func:`predict_to`, the catch-up inside :func:`update`, :func:`fuse` and the metrics; all
tracks at once (a test checks it against ``KalmanFilter.predict`` repeated). ``P`` is
symmetrised after each free flight.

Inputs are trusted: detections and estimates come from ``common.codec.decode`` (finite,
positive variances, symmetric positive definite covariances) and the configuration from
``common.config``; nothing is re-validated here.

A track is created on a target's first detection: ``x = [z, 0, 0]``,
``P = diag(R, R, v0^2, v0^2)`` with ``v0 = TrackingConfig.init_velocity_sigma_mps`` (the
filter's prior velocity; the position prior is the measurement itself).

Sequencing (out-of-sequence measurements)
-----------------------------------------
All tracks of a bank sit at the bank's step (``predict_to`` moves them together).
:func:`update` applies detections sorted by ``(step, sender, target_id)``; a detection of a
later step first predicts the whole bank to that step. A detection whose ``key`` was
already applied is skipped (counted in ``duplicates``); a detection of a step older than
its track's step is skipped (counted in ``out_of_sequence``) rather than retrodicted: the
agent core's order -- at step k peers' detections of k-1, then ``predict_to(k)``, then own
detections of k -- never produces one, and a late peer's information still reaches us
through covariance intersection of its track estimates (:func:`fuse`), which is
consistent whatever the correlation. A new target's first detection may be older than the
bank: its track is created at the detection's step and predicted to the bank's step.

NIS monitor and IMM (issue 12 item 3)
-------------------------------------
With ``nis_action`` "reinit" or "delete" each track keeps the NIS of its last ``nis_window``
detection updates (own and peers') since its (re)initialisation; after an :func:`update`,
a track whose window is full and sums past the upper end of the two-sided
``nis_band_probability`` band of chi2(2 window) (``common.stats.chi2_band``, as
``agent.tracking.tracker``) is re-initialised at its newest detection (``x = [z, 0, 0]``, ``P`` as a
new track, predicted to the bank's step) or deleted; counted in ``TrackBank.reinitialised``,
``nis_deleted``. A deleted track is not re-adopted from a peer's estimate without a detection
newer than its own (``TrackBank.deleted_at``): the peers' tracks of the target are as wrong,
and adopting them undid every deletion (measured). Only the upper side acts (below the band the filter is pessimistic, not
wrong). ``nis_action = "none"`` turns it off: the bank is then bit for bit the one before
the monitor existed (the monitor never changes a number until it fires).

With ``filter = "imm"`` each track carries two constant-velocity models (white
accelerations ``imm_accel_sigma_mps2``, symmetric switch probability) and their
probabilities: predicted by :func:`imm_predict`, updated by :func:`imm_update` (filterpy's
``IMMEstimator``, which tests compare), ``x``, ``P`` the combined estimate
(:func:`imm_combine`); an IMM track's NIS is that of the combined prediction. Fusion is
covariance intersection on the combined estimate, then both models set to it
(probabilities kept), as ``agent.tracking.tracker`` does; peers' estimates are predicted with the
KF's ``accel_sigma_mps2``; a re-initialised or adopted track starts with equal
probabilities. These IMM pieces are shared with ``agent.tracking.tracker``, which imports them.

Track-to-track fusion
---------------------
:func:`fuse` merges the estimates of peers' :class:`~common.messages.TrackTable` s by
covariance intersection (CI, Julier and Uhlmann 1997)::

    P^-1 = w Pa^-1 + (1 - w) Pb^-1,   x = P (w Pa^-1 xa + (1 - w) Pb^-1 xb),   w in [0, 1]

with ``w`` minimising ``trace(P)``. CI is consistent for any unknown cross-correlation, so a
peer estimate that contains measurements we already applied is never double counted. The
minimiser is found exactly: with the generalised eigendecomposition ``Pa = W D W^T``,
``Pb = W W^T``, ``trace P(w) = sum_i c_i mu_i / (mu_i + w (1 - mu_i))`` (``c_i = |W_i|^2``,
``mu_i = D_ii``), a convex function of ``w`` whose derivative is zeroed by safeguarded
Newton iterations. A peer estimate our track dominates (``Pb - Pa`` positive semidefinite up
to ``DOMINANCE_RTOL * trace``) has optimum ``w = 1`` (``P(w) >= Pa`` for every ``w``) and is
skipped without computing -- the usual case with no message loss, since our track then
holds a superset of the peer's measurements. All estimates are predicted and
tested for dominance at once; only targets with a non-dominated estimate are fused one
estimate at a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from common.config import TrackingConfig
from common.messages import Detection, TrackTable
from common.motion import predict_reflected
from common.records import evolve
from common.stats import chi2_band

# Applied detection keys are remembered for this many steps before the track's step
# (older detections are out of sequence anyway, so forgetting them changes no result,
# only which counter a stale repeat lands in).
KEY_MEMORY_STEPS = 4
# A peer estimate counts as dominated by ours when min eig(Pb - Pa) >= -this * trace(Pa + Pb).
DOMINANCE_RTOL = 1e-9

_H = np.hstack([np.eye(2), np.zeros((2, 2))])
_EYE2 = np.eye(2)
_EYE4 = np.eye(4)
_NEWTON_ITERATIONS = 60
_BATCH_MIN = 3  # fewer updates than this go one by one (the batch's fixed cost is ~2 updates)


@dataclass(frozen=True, eq=False)
class Modes:
    """An IMM track's models: probabilities ``mu`` (r,), means ``x`` (r, 4), covariances ``P`` (r, 4, 4)."""

    mu: np.ndarray
    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True, eq=False)
class Track:
    """One target's filter state.

    Attributes
    ----------
    target_id : int
    x : ndarray, shape (4,)
        State estimate ``[x, y, vx, vy]``. Do not mutate.
    P : ndarray, shape (4, 4)
        Its covariance, symmetric positive definite. Do not mutate.
    step : int
        Step the estimate refers to.
    last_detection_step : int
        Step of the newest measurement (own, a peer's, or inside a fused estimate).
    applied : frozenset of (sender, step, target_id)
        Keys of the detections applied in the last ``KEY_MEMORY_STEPS`` steps.
    nis : tuple of float
        With the NIS monitor on: the NIS of the last ``nis_window`` detections applied since
        the track's (re)initialisation; else empty.
    last_z : tuple (step, x, y, variance)
        With the NIS monitor on: the newest detection applied (where a re-initialisation
        starts); else empty.
    modes : Modes or None
        IMM models (``filter = "imm"``); ``x``, ``P`` are then their combined estimate.
    """

    target_id: int
    x: np.ndarray
    P: np.ndarray
    step: int
    last_detection_step: int
    applied: frozenset = frozenset()
    nis: tuple = ()
    last_z: tuple = ()
    modes: Modes | None = None


@dataclass(frozen=True, eq=False)
class TrackBank:
    """All of one agent's tracks, by target id; immutable by convention.

    Attributes
    ----------
    tracks : dict target id -> Track
        Every track is at ``step``.
    step : int
        Step the bank has been predicted to; -1 for a new bank.
    duplicates, out_of_sequence : int
        Detections skipped by :func:`update` (cumulative).
    estimates_ahead : int
        Peer estimates skipped by :func:`fuse` because they were newer than the bank.
    lost : int
        Tracks deleted by :func:`predict_to` as too uncertain (cumulative).
    nis : tuple of float
        Normalised innovation squared ``y' S^-1 y`` (2 dof) of each detection the latest
        :func:`update` applied, in the order applied (what a Share's ``nis`` reports).
    reinitialised, nis_deleted : int
        Tracks the NIS monitor re-initialised or deleted (cumulative).
    deleted_at : dict target id -> int
        The newest detection step of each track the monitor deleted: :func:`fuse` adopts no
        peer estimate of that target without a newer detection (else the peers' equally wrong
        tracks bring it straight back).
    """

    tracks: dict = field(default_factory=dict)
    step: int = -1
    duplicates: int = 0
    out_of_sequence: int = 0
    estimates_ahead: int = 0
    lost: int = 0
    nis: tuple = ()
    reinitialised: int = 0
    nis_deleted: int = 0
    deleted_at: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers


def _inv2(s: np.ndarray) -> np.ndarray:
    """Inverse of a 2x2 matrix in closed form (``S`` of eq. 3.19 is 2x2 and positive definite)."""
    # Python floats: the same IEEE arithmetic as numpy scalars, without their overhead
    (a, b), (c, d) = s.tolist()
    det = a * d - b * c
    if not det > 0.0:
        raise ValueError(f"innovation covariance S is not positive definite (det {det!r})")
    return np.array([[d, -b], [-c, a]]) / det


# --------------------------------------------------------------------------- IMM


def _switch_matrix(probability: float, r: int = 2) -> np.ndarray:
    """Markov mode transition matrix ``M[i, j] = P(j at k | i at k-1)``, symmetric switching."""
    m = np.full((r, r), probability / (r - 1))
    np.fill_diagonal(m, 1.0 - probability)
    return m


def imm_combine(modes: Modes) -> tuple[np.ndarray, np.ndarray]:
    """Combined estimate ``x = sum mu_i x_i``, ``P = sum mu_i (P_i + (x_i - x)(x_i - x)^T)``."""
    x = modes.mu @ modes.x
    d = modes.x - x
    p = np.einsum("i,ijk->jk", modes.mu, modes.P + d[:, :, None] * d[:, None, :])
    return x, 0.5 * (p + p.T)


def imm_predict(modes: Modes, n: int, dt_s: float, sigmas: Sequence[float], switch_probability: float,
                bounds_m=None) -> Modes:
    """``n`` IMM prediction steps (filterpy ``IMMEstimator.predict``: mix, then each model).

    Mixing: ``cbar = mu M``, ``omega_ij = M_ij mu_i / cbar_j``, ``x0_j = sum_i omega_ij x_i``,
    ``P0_j = sum_i omega_ij (P_i + (x_i - x0_j)(x_i - x0_j)^T)``; then each model one step
    of eq. 3.16/3.17 with its own noise; ``mu`` becomes ``cbar``.
    """
    mat = _switch_matrix(switch_probability, len(sigmas))
    mu, xs, ps = modes.mu, modes.x, modes.P
    for _ in range(n):
        cbar = mu @ mat
        omega = mat * mu[:, None] / cbar[None, :]
        x0 = omega.T @ xs
        d = xs[:, None, :] - x0[None, :, :]                       # (i, j, 4)
        p0 = np.einsum("ij,iab->jab", omega, ps) + np.einsum("ij,ija,ijb->jab", omega, d, d)
        out_x, out_p = np.empty_like(xs), np.empty_like(ps)
        for j, sigma in enumerate(sigmas):
            xj, pj = predict_reflected(x0[j][None], p0[j][None], 1, dt_s, float(sigma), bounds_m)
            out_x[j], out_p[j] = xj[0], pj[0]
        mu, xs, ps = cbar, out_x, out_p
    return Modes(mu, xs, ps)


def _gauss_likelihood(y: np.ndarray, s: np.ndarray) -> float:
    """``N(y; 0, S)`` for a 2-vector ``y``."""
    det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    d2 = (s[1, 1] * y[0] ** 2 - (s[0, 1] + s[1, 0]) * y[0] * y[1] + s[0, 0] * y[1] ** 2) / det
    return math.exp(-0.5 * d2) / (2.0 * math.pi * math.sqrt(det))


def imm_update(modes: Modes, z: np.ndarray, var: float) -> Modes:
    """One measurement: each model's Kalman update, ``mu_i ~ mu_i N(y_i; 0, S_i)`` (filterpy's
    ``IMMEstimator.update``)."""
    xs, ps, lik = np.empty_like(modes.x), np.empty_like(modes.P), np.empty(len(modes.mu))
    for i in range(len(modes.mu)):
        # y = z - H x, S = H P H^T + R (3.18/3.19)
        lik[i] = _gauss_likelihood(z - modes.x[i, :2], modes.P[i, :2, :2] + var * np.eye(2))
        xi, pi, _ = _kf_update(modes.x[i], modes.P[i], z, var)
        xs[i], ps[i] = xi, 0.5 * (pi + pi.T)
    mu = modes.mu * lik
    total = mu.sum()
    mu = mu / total if total > 0.0 else modes.mu
    return Modes(mu, xs, ps)


def new_modes(x: np.ndarray, p: np.ndarray, cfg: TrackingConfig) -> Modes | None:
    """A fresh IMM track's models, all at ``(x, P)`` with equal probabilities (None with ``filter = "kf"``)."""
    if cfg.filter != "imm":
        return None
    r = len(cfg.imm_accel_sigma_mps2)
    return Modes(np.full(r, 1.0 / r), np.repeat(x[None], r, axis=0), np.repeat(p[None], r, axis=0))


def _with_estimate(t, x: np.ndarray, p: np.ndarray, **changes):
    """The track (of this module or ``agent.tracking.tracker``) with a new estimate (an IMM track's models all set
    to it, ``mu`` kept)."""
    modes = t.modes
    if modes is not None:
        r = len(modes.mu)
        modes = Modes(modes.mu, np.repeat(x[None], r, axis=0), np.repeat(p[None], r, axis=0))
    return replace(t, x=x, P=p, modes=modes, **changes)


# --------------------------------------------------------------------------- prediction


def _predict_batch(x: np.ndarray, p: np.ndarray, lags: np.ndarray, cfg: TrackingConfig, dt_s: float,
                   bounds_m: tuple[float, float, float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3.16/3.17 applied ``lags[i]`` times to state ``i`` of ``x`` (m, 4), ``p`` (m, 4, 4),
    bouncing off the walls of ``bounds_m`` step by step as the targets do
    (``common.motion.predict_reflected``, the one prediction). Returns new arrays."""
    return predict_reflected(x, p, np.asarray(lags), dt_s, cfg.accel_sigma_mps2, bounds_m)


def _predict_many(ts: list, step: int, cfg: TrackingConfig, dt_s: float,
                  bounds_m: tuple[float, float, float, float] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, list]:
    """Tracks ``ts`` (all behind ``step``) predicted to it: the KF tracks all at once, each IMM
    track through :func:`imm_predict` (its combined estimate).

    Returns ``x`` (m, 4), ``P`` (m, 4, 4) and each track's new ``Modes`` (None for a KF track).
    """
    kf = [i for i, t in enumerate(ts) if t.modes is None]
    modes: list = [None] * len(ts)
    if len(kf) == len(ts):
        x, p = _predict_batch(np.array([t.x for t in ts]), np.array([t.P for t in ts]),
                              np.array([step - t.step for t in ts]), cfg, dt_s, bounds_m)
        return x, p, modes
    x, p = np.empty((len(ts), 4)), np.empty((len(ts), 4, 4))
    if kf:
        x[kf], p[kf] = _predict_batch(np.array([ts[i].x for i in kf]), np.array([ts[i].P for i in kf]),
                                      np.array([step - ts[i].step for i in kf]), cfg, dt_s, bounds_m)
    for i, t in enumerate(ts):
        if t.modes is not None:
            modes[i] = imm_predict(t.modes, step - t.step, dt_s, cfg.imm_accel_sigma_mps2, cfg.imm_switch_probability,
                                   bounds_m)
            x[i], p[i] = imm_combine(modes[i])
    return x, p, modes


def _moved(t: Track, x: np.ndarray, p: np.ndarray, step: int, modes: Modes | None) -> Track:
    """Track ``t`` with its prediction to ``step``."""
    return evolve(t, x=x, P=p, step=step, modes=modes)


def _predict_tracks(tracks: dict, step: int, cfg: TrackingConfig, dt_s: float,
                    bounds_m: tuple[float, float, float, float] | None = None) -> dict:
    """The tracks behind ``step`` predicted to it (all at once), the others unchanged."""
    behind = [t for t in tracks.values() if t.step < step]
    if not behind:
        return tracks
    x, p, modes = _predict_many(behind, step, cfg, dt_s, bounds_m)
    out = dict(tracks)
    for i, t in enumerate(behind):
        out[t.target_id] = _moved(t, x[i], p[i], step, modes[i])
    return out


def _kf_update(x: np.ndarray, p: np.ndarray, z: np.ndarray, var: float
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """One measurement update, the arithmetic of filterpy's ``KalmanFilter.update`` call for call
    (``R = var I2``, ``H = [I2 0]``), with its ``inv`` the closed-form 2x2 inverse.

    Returns new ``(x (4,), P (4, 4))`` and the innovation's NIS ``y' S^-1 y``; the inputs are
    not modified.
    """
    r = _EYE2 * var
    # y = z - H x (3.18)
    y = z - np.dot(_H, x)
    pht = np.dot(p, _H.T)
    # S = H P H^T + R (3.19)
    s = np.dot(_H, pht) + r
    # K = P H^T S^-1 (3.20)
    s_inv = _inv2(s)
    k = np.dot(pht, s_inv)
    # x = x + K y (3.21)
    x = x + np.dot(k, y)
    # P = (I - K H) P (I - K H)^T + K R K^T (3.22, Joseph form)
    i_kh = _EYE4 - np.dot(k, _H)
    p = np.dot(np.dot(i_kh, p), i_kh.T) + np.dot(np.dot(k, r), k.T)
    # NIS = y' S^-1 y
    return x, p, float(y @ s_inv @ y)


def _kf_update_batch(x: np.ndarray, p: np.ndarray, z: np.ndarray, var: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_kf_update` of ``m`` independent tracks at once (one detection each).

    The same operations row by row: the products by ``H`` are exact selections
    (``H x = x[:2]``, ``P H^T = P[:, :2]``, ``K H = [K 0]``), the 2x2 inverse the same closed
    form, and the remaining products ``np.matmul`` of contiguous stacks, which numpy hands to
    the BLAS matrix by matrix as ``np.dot`` does: the results are bit for bit those of
    :func:`_kf_update` (a test checks it).

    Parameters
    ----------
    x : ndarray, shape (m, 4)
    p : ndarray, shape (m, 4, 4)
    z : ndarray, shape (m, 2)
    var : ndarray, shape (m,)

    Returns
    -------
    x : ndarray, shape (m, 4)
    P : ndarray, shape (m, 4, 4)
        Not symmetrised (as :func:`_kf_update`).
    nis : ndarray, shape (m,)
    """
    m = len(x)
    r = _EYE2 * var[:, None, None]
    # y = z - H x (3.18)
    y = z - x[:, :2]
    pht = np.ascontiguousarray(p[:, :, :2])
    # S = H P H^T + R (3.19)
    s = p[:, :2, :2] + r
    a, b, c, d = s[:, 0, 0], s[:, 0, 1], s[:, 1, 0], s[:, 1, 1]
    det = a * d - b * c
    if not np.all(det > 0.0):
        raise ValueError(f"innovation covariance S is not positive definite (det {det.min()!r})")
    s_inv = np.empty((m, 2, 2))
    s_inv[:, 0, 0], s_inv[:, 0, 1], s_inv[:, 1, 0], s_inv[:, 1, 1] = d, -b, -c, a
    s_inv /= det[:, None, None]
    # K = P H^T S^-1 (3.20)
    k = pht @ s_inv
    # x = x + K y (3.21)
    x = x + (k @ y[:, :, None])[:, :, 0]
    # P = (I - K H) P (I - K H)^T + K R K^T (3.22, Joseph form)
    i_kh = np.repeat(_EYE4[None], m, axis=0)
    i_kh[:, :, :2] -= k
    p = (i_kh @ p) @ np.swapaxes(i_kh, -1, -2) + (k @ r) @ np.swapaxes(k, -1, -2)
    # NIS = y' S^-1 y
    nis = ((y[:, None, :] @ s_inv) @ y[:, :, None])[:, 0, 0]
    return x, p, nis


def prior(z_m, var_m2: float, cfg: TrackingConfig) -> tuple[np.ndarray, np.ndarray]:
    """A track started at detection ``z_m`` (2,): ``x = [z, 0, 0]`` (4,), ``P = diag(R, R, v0^2, v0^2)`` (4, 4)."""
    v0 = cfg.init_velocity_sigma_mps
    return (np.array([float(z_m[0]), float(z_m[1]), 0.0, 0.0]),
            np.diag([float(var_m2), float(var_m2), v0 * v0, v0 * v0]))


def monitor_on(cfg: TrackingConfig) -> bool:
    """Whether the NIS monitor acts in identity mode (``nis_action`` "reinit" or "delete", not "none")."""
    return cfg.nis_action != "none" and cfg.nis_window > 0


def _last_z(d: Detection) -> tuple:
    return (int(d.step), float(d.position_m[0]), float(d.position_m[1]), float(d.variance_m2))


def new_track(d: Detection, cfg: TrackingConfig) -> Track:
    """The track a target's first detection creates: :func:`prior` (IMM: both models at it)."""
    x, p = prior(d.position_m, d.variance_m2, cfg)
    return Track(target_id=int(d.target_id), x=x, P=p, step=int(d.step), last_detection_step=int(d.step),
                 applied=frozenset([d.key]), last_z=_last_z(d) if monitor_on(cfg) else (), modes=new_modes(x, p, cfg))


def _took(t: Track, x: np.ndarray, p: np.ndarray, modes: Modes | None, d: Detection, applied: frozenset, nis: float,
          cfg: TrackingConfig) -> Track:
    """Track ``t`` after it took detection ``d``: new estimate; with the monitor on, the NIS
    appended to its window and ``d`` the point a re-initialisation starts from."""
    last = max(t.last_detection_step, int(d.step))
    if not monitor_on(cfg):
        return evolve(t, x=x, P=p, last_detection_step=last, applied=applied, nis=(), last_z=(), modes=modes)
    return evolve(t, x=x, P=p, last_detection_step=last, applied=applied, nis=(t.nis + (nis,))[-cfg.nis_window:],
                  last_z=_last_z(d), modes=modes)


def _imm_took(t: Track, d: Detection) -> tuple[np.ndarray, np.ndarray, float, Modes]:
    """An IMM track's update by detection ``d`` (:func:`imm_update`): combined ``x``, ``P``, the
    NIS of the combined prediction ``y' S^-1 y`` (``y = z - H x``, ``S = H P H^T + R``), the models."""
    z, var = np.array(d.position_m, dtype=float), float(d.variance_m2)
    # y = z - H x, S = H P H^T + R (3.18/3.19) on the combined estimate
    y = z - t.x[:2]
    nis = float(y @ _inv2(t.P[:2, :2] + var * _EYE2) @ y)
    modes = imm_update(t.modes, z, var)
    x, p = imm_combine(modes)
    return x, p, nis, modes


def _monitor(tracks: dict, touched: set, step: int, cfg: TrackingConfig, dt_s: float,
             bounds_m: tuple[float, float, float, float] | None) -> tuple[dict, int, int]:
    """The NIS monitor on the tracks ``touched`` (that took a detection): a track whose last
    ``nis_window`` NIS sum past the upper end of their band is re-initialised at its newest
    detection (:func:`prior`, predicted to ``step``; IMM: equal probabilities) or, with
    ``nis_action = "delete"``, deleted.

    A consistent filter's NIS are chi2(2) and independent, so their sum over the window is
    chi2(2 window): the moving average's band times the window. Only the upper side acts
    (as ``agent.tracking.tracker``: below the band the filter is pessimistic, not wrong).

    Returns the tracks (the dict modified in place), the count re-initialised and the deleted
    tracks' newest detection steps by target id.
    """
    if not touched or not monitor_on(cfg):
        return tracks, 0, {}
    reinit, deleted = 0, {}
    for tid in sorted(touched):
        t = tracks.get(tid)
        if t is None or len(t.nis) < cfg.nis_window:
            continue
        # the band only once a window is full (scipy.stats is imported on first use)
        if not sum(t.nis) > chi2_band(cfg.nis_band_probability, 2 * cfg.nis_window)[1]:
            continue
        if cfg.nis_action == "delete":
            deleted[tid] = t.last_detection_step
            del tracks[tid]
            continue
        z_step, zx, zy, var = t.last_z
        x, p = prior((zx, zy), var, cfg)
        fresh = Track(tid, x, p, z_step, t.last_detection_step, t.applied, (), t.last_z, new_modes(x, p, cfg))
        tracks[tid] = _predict_tracks({tid: fresh}, step, cfg, dt_s, bounds_m)[tid]
        reinit += 1
    return tracks, reinit, deleted


# --------------------------------------------------------------------------- predict / update


def predict_to(bank: TrackBank, step: int, cfg: TrackingConfig, dt_s: float,
               bounds_m: tuple[float, float, float, float] | None = None) -> TrackBank:
    """All tracks predicted to ``step`` (eq. 3.16/3.17 applied ``step - track.step`` times).

    With ``bounds_m = (x_min, x_max, y_min, y_max)`` the predictions bounce off the region's
    walls step by step as the targets do (3.8.1: "the same model as for the target is used";
    ``common.motion.predict_reflected``: the mean reflected, ``P' = J P J^T``). A track whose
    position standard deviation ``sqrt((P_xx + P_yy) / 2)`` exceeds
    ``cfg.drop_position_sigma_m`` is lost and deleted: its ever wider Gaussian would otherwise
    pull every agent towards a place the target has long left (thesis silent; counted in
    ``TrackBank.lost``).

    Raises ValueError when ``step`` is before the bank's step (filters do not run backwards).
    """
    if step < bank.step:
        raise ValueError(f"track bank is at step {bank.step}; cannot predict back to step {step}")
    if step == bank.step:
        return bank
    limit_m2 = 2.0 * cfg.drop_position_sigma_m ** 2
    behind = [t for t in bank.tracks.values() if t.step < step]
    tracks = dict(bank.tracks)
    if behind:
        # the tracks behind, predicted all at once; the loss test on the arrays (one numpy
        # call, not a few per track)
        x, p, modes = _predict_many(behind, step, cfg, dt_s, bounds_m)
        gone = ~(p[:, 0, 0] + p[:, 1, 1] <= limit_m2)
        for i, t in enumerate(behind):
            if gone[i]:
                del tracks[t.target_id]
                continue
            tracks[t.target_id] = _moved(t, x[i], p[i], step, modes[i])
    # tracks already at the step (none while the bank's invariant holds): the loss test only
    for t in bank.tracks.values():
        if t.step >= step and not t.P[0, 0] + t.P[1, 1] <= limit_m2:
            del tracks[t.target_id]
    return evolve(bank, tracks=tracks, step=step, lost=bank.lost + len(bank.tracks) - len(tracks))


def update(bank: TrackBank, detections: Sequence[Detection], cfg: TrackingConfig, dt_s: float,
           bounds_m: tuple[float, float, float, float] | None = None) -> TrackBank:
    """Apply detections (own or peers', this step or earlier ones), each key at most once.

    Detections are applied in ``(step, sender, target_id)`` order. One of a step after the
    bank's predicts the bank there first (bouncing off the walls of ``bounds_m`` as
    :func:`predict_to`, without its loss test); one already applied is skipped and counted in
    ``duplicates``; one older than its track is skipped and counted in ``out_of_sequence``
    (see the module docstring). A target's first detection creates its track.

    Tracks of different targets are independent, so the detections of one step are applied
    in rounds: round ``r`` holds each target's ``r``-th detection of the step, and its
    updates run as one batch (:func:`_kf_update_batch`, bit for bit the per-detection
    update); each target still sees its detections in order, and ``nis`` keeps the applied
    order (bit for bit the detections one at a time, the tests' reference). IMM tracks are updated one
    by one (:func:`imm_update`). Then the NIS monitor (:func:`_monitor`) judges the tracks
    that took a detection.
    """
    if not detections:
        return replace(bank, nis=()) if bank.nis else bank
    checked = sorted(((d.step, d.sender, d.target_id, d.key, d) for d in detections), key=lambda c: c[:3])
    tracks = dict(bank.tracks)
    step, dup, oos = bank.step, bank.duplicates, bank.out_of_sequence
    nis: list[tuple[int, float]] = []
    touched: set = set()
    start = 0
    while start < len(checked):
        d_step = checked[start][0]
        end = start
        while end < len(checked) and checked[end][0] == d_step:
            end += 1
        if d_step > step:
            step = d_step
            tracks = _predict_tracks(tracks, step, cfg, dt_s, bounds_m)
        # round r: the r-th detection of each target in this step, in applied order
        rounds: list[list[int]] = []
        seen: dict[int, int] = {}
        for i in range(start, end):
            r = seen.get(checked[i][2], 0)
            seen[checked[i][2]] = r + 1
            if r == len(rounds):
                rounds.append([])
            rounds[r].append(i)
        for members in rounds:
            batch = []
            for i in members:
                _, _, tid, key, d = checked[i]
                t = tracks.get(tid)
                if t is None:
                    tracks[tid] = _predict_tracks({tid: new_track(d, cfg)}, step, cfg, dt_s, bounds_m)[tid]
                elif key in t.applied:
                    dup += 1
                elif d_step < t.step:
                    oos += 1
                else:
                    batch.append((i, t, d))
            if not batch:
                continue
            imm = [b for b in batch if b[1].modes is not None]
            if imm:
                batch = [b for b in batch if b[1].modes is None]
            done = []   # (i, track, detection, x, P, nis, modes)
            if 0 < len(batch) < _BATCH_MIN:
                # eq. 3.18-3.22 with R = variance I2 (3.12), one detection at a time
                for i, t, d in batch:
                    x, p, e = _kf_update(t.x, t.P, np.array(d.position_m, dtype=float), float(d.variance_m2))
                    done.append((i, t, d, x, 0.5 * (p + p.T), e, None))
            elif batch:
                # eq. 3.18-3.22 with R = variance I2 (3.12), one batch
                xs, ps, es = _kf_update_batch(np.array([t.x for _, t, _ in batch]),
                                              np.array([t.P for _, t, _ in batch]),
                                              np.array([d.position_m for _, _, d in batch], dtype=float),
                                              np.array([d.variance_m2 for _, _, d in batch], dtype=float))
                ps = 0.5 * (ps + np.swapaxes(ps, -1, -2))
                es = es.tolist()
                done.extend((i, t, d, xs[n], ps[n], es[n], None) for n, (i, t, d) in enumerate(batch))
            done.extend((i, t, d) + _imm_took(t, d) for i, t, d in imm)
            for i, t, d, x, p, e, modes in done:
                key, tid = checked[i][3], checked[i][2]
                nis.append((i, e))
                touched.add(tid)
                lo = t.step - KEY_MEMORY_STEPS
                applied = frozenset([k for k in t.applied if k[1] >= lo] + [key])
                tracks[tid] = _took(t, x, p, modes, d, applied, e, cfg)
        start = end
    nis.sort()
    tracks, reinit, deleted = _monitor(tracks, touched, step, cfg, dt_s, bounds_m)
    return evolve(bank, tracks=tracks, step=step, duplicates=dup, out_of_sequence=oos,
                  nis=tuple(e for _, e in nis), reinitialised=bank.reinitialised + reinit,
                  nis_deleted=bank.nis_deleted + len(deleted),
                  deleted_at={**bank.deleted_at, **deleted} if deleted else bank.deleted_at)


# --------------------------------------------------------------------------- covariance intersection


def covariance_intersection_batch(xa: np.ndarray, pa: np.ndarray, xb: np.ndarray, pb: np.ndarray
                                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Covariance intersection of ``m`` pairs at once, ``w`` minimising ``trace(P)``.

    Parameters
    ----------
    xa, xb : ndarray, shape (m, n)
    pa, pb : ndarray, shape (m, n, n), symmetric positive definite

    Returns
    -------
    x : ndarray, shape (m, n)
    P : ndarray, shape (m, n, n)
    w : ndarray, shape (m,), the weight of ``a`` in [0, 1]
    """
    try:
        lb = np.linalg.cholesky(pb)
        np.linalg.cholesky(pa)
    except np.linalg.LinAlgError as exc:
        raise ValueError("covariance intersection needs positive definite covariances") from exc
    # M = Lb^-1 Pa Lb^-T = V D V^T, W = Lb V: Pa = W D W^T, Pb = W W^T
    li = np.linalg.inv(lb)
    m = li @ pa @ np.swapaxes(li, -1, -2)
    mu, v = np.linalg.eigh(0.5 * (m + np.swapaxes(m, -1, -2)))
    mu = np.maximum(mu, np.finfo(float).tiny)
    w_mat = lb @ v
    c = np.sum(w_mat * w_mat, axis=-2)            # c_i = |W_:,i|^2
    g = c * mu * (1.0 - mu)                       # f'(w) = -sum g_i / d_i(w)^2
    h = c * mu * (1.0 - mu) ** 2                  # f''(w) = 2 sum h_i / d_i(w)^3

    def d_of(w):
        # d_i(w) = mu_i + w (1 - mu_i) > 0 on [0, 1]
        return mu + w[:, None] * (1.0 - mu)

    def f1(w):
        return -np.sum(g / d_of(w) ** 2, axis=-1)

    lo = np.zeros(len(mu))
    hi = np.ones(len(mu))
    w = np.where(f1(lo) >= 0, 0.0, np.where(f1(hi) <= 0, 1.0, 0.5))
    interior = (w > 0) & (w < 1)
    for _ in range(_NEWTON_ITERATIONS):
        if not interior.any():
            break
        d = d_of(w)
        fp = -np.sum(g / d ** 2, axis=-1)
        fpp = 2.0 * np.sum(h / d ** 3, axis=-1)
        lo = np.where(interior & (fp < 0), w, lo)
        hi = np.where(interior & (fp > 0), w, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            newton = w - fp / fpp
        # safeguard: bisect whenever Newton leaves the bracket
        nxt = np.where((newton > lo) & (newton < hi), newton, 0.5 * (lo + hi))
        done = np.abs(nxt - w) <= 1e-15 + 1e-12 * w
        w = np.where(interior, nxt, w)
        interior &= ~done
    # P(w) = W diag(mu / d(w)) W^T; x = W ((w a / mu + (1 - w) b) mu / d(w)), a = W^-1 xa, b = W^-1 xb
    d = d_of(w)
    a = np.linalg.solve(w_mat, xa[..., None])[..., 0]
    b = np.linalg.solve(w_mat, xb[..., None])[..., 0]
    s = mu / d
    p = (w_mat * s[:, None, :]) @ np.swapaxes(w_mat, -1, -2)
    x = (w_mat @ ((w[:, None] * a / mu + (1.0 - w[:, None]) * b) * s)[..., None])[..., 0]
    # the end points are the inputs exactly
    x = np.where((w == 1.0)[:, None], xa, np.where((w == 0.0)[:, None], xb, x))
    p = np.where((w == 1.0)[:, None, None], pa, np.where((w == 0.0)[:, None, None], pb, p))
    return x, 0.5 * (p + np.swapaxes(p, -1, -2)), w


def covariance_intersection(xa: np.ndarray, pa: np.ndarray, xb: np.ndarray, pb: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, float]:
    """Covariance intersection of two estimates, ``w`` minimising ``trace(P)``.

    ``P^-1 = w Pa^-1 + (1 - w) Pb^-1`` and ``x = P (w Pa^-1 xa + (1 - w) Pb^-1 xb)``.

    Parameters
    ----------
    xa, xb : ndarray, shape (n,)
    pa, pb : ndarray, shape (n, n), symmetric positive definite

    Returns
    -------
    x : ndarray, shape (n,)
    P : ndarray, shape (n, n)
    w : float in [0, 1]
    """
    xa, xb = np.asarray(xa, dtype=float), np.asarray(xb, dtype=float)
    pa, pb = np.asarray(pa, dtype=float), np.asarray(pb, dtype=float)
    n = xa.shape[0]
    if xa.shape != (n,) or xb.shape != (n,) or pa.shape != (n, n) or pb.shape != (n, n):
        raise ValueError(f"covariance intersection: shapes {xa.shape}, {pa.shape}, {xb.shape}, {pb.shape} "
                         "do not match (n,), (n, n), (n,), (n, n)")
    x, p, w = covariance_intersection_batch(xa[None], pa[None], xb[None], pb[None])
    return x[0], p[0], float(w[0])


_CROSS = (np.array([0, 0, 1, 2, 1, 3]), np.array([1, 3, 2, 3, 0, 2]))  # x-y couplings of [x, y, vx, vy]


def _min_eig_2x2(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of ``[[a, b], [b, c]]``, elementwise."""
    return 0.5 * (a + c) - np.hypot(0.5 * (a - c), b)


def _dominated(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Whether ``Pb - Pa`` is positive semidefinite (to ``DOMINANCE_RTOL``), per pair.

    Covariances of this model have no x-y coupling (``F``, ``Q``, ``H``, isotropic ``R`` and CI
    keep the (x, vx) and (y, vy) blocks apart); for those the smallest eigenvalue is the
    closed form of two 2x2 blocks, for any other ``eigvalsh``.
    """
    d = pb - pa
    d = 0.5 * (d + np.swapaxes(d, -1, -2))
    tol = DOMINANCE_RTOL * (np.trace(pa, axis1=-2, axis2=-1) + np.trace(pb, axis1=-2, axis2=-1))
    blocky = np.all(d[:, _CROSS[0], _CROSS[1]] == 0.0, axis=-1)
    lam = np.minimum(_min_eig_2x2(d[:, 0, 0], d[:, 0, 2], d[:, 2, 2]), _min_eig_2x2(d[:, 1, 1], d[:, 1, 3], d[:, 3, 3]))
    if not blocky.all():
        lam[~blocky] = np.linalg.eigvalsh(d[~blocky])[:, 0]
    return lam >= -tol


def _rows_of(ours: np.ndarray, tids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each id of ``tids`` (m,), its row in the sorted ids ``ours`` (k,) and whether it is
    there: ``(rows (m,) int, known (m,) bool)``."""
    rows = np.minimum(np.searchsorted(ours, tids), max(len(ours) - 1, 0))
    known = (ours[rows] == tids) if len(ours) else np.zeros(len(tids), dtype=bool)
    return rows, known


def fuse(bank: TrackBank, tables: Sequence[TrackTable], cfg: TrackingConfig, dt_s: float,
         bounds_m: tuple[float, float, float, float] | None = None) -> TrackBank:
    """Fuse peers' track estimates into ours by covariance intersection (never double counts).

    The estimates of ``tables`` are taken in order (the agent core passes the tables sorted
    by sender), table after table, row after row. Each estimate is predicted to the bank's
    step (bouncing off the walls of ``bounds_m`` as :func:`predict_to`), then fused into our track of its target; an estimate of a target we have no track
    for is adopted as our track (not one the NIS monitor deleted, without a newer detection:
    ``TrackBank.deleted_at``). Estimates newer than the bank are skipped and counted in
    ``estimates_ahead``; so are estimates with no detection newer than our track's (see the
    comment in the body).
    """
    tables = [t for t in tables if len(t)]
    if not tables:
        return bank
    tids = np.concatenate([t.target_ids for t in tables])
    lasts = np.concatenate([t.last_detection_steps for t in tables])
    tracks = bank.tracks
    ours = np.array(sorted(tracks), dtype=np.int64)
    rows, known = _rows_of(ours, tids)
    # an estimate whose newest detection is not newer than our track's brings no detection we
    # lack (exactly so with no loss; under loss a peer's older lost detections are not
    # recovered while we keep detecting the target ourselves): skip it before any arithmetic
    if known.any():
        our_lasts = np.array([tracks[t].last_detection_step for t in ours.tolist()], dtype=np.int64)
        keep = ~known | (lasts > our_lasts[rows])
    else:
        keep = np.ones(len(tids), dtype=bool)
    if not keep.any():
        return bank
    steps = np.concatenate([t.steps for t in tables])[keep]
    now = steps <= bank.step
    ahead = bank.estimates_ahead + int((~now).sum())
    if not now.any():
        return replace(bank, estimates_ahead=ahead)
    idx = np.flatnonzero(keep)[now]
    xs = np.concatenate([t.states for t in tables])
    ps = np.concatenate([t.covariances for t in tables])
    xb, pb = _predict_batch(xs[idx], ps[idx], bank.step - steps[now], cfg, dt_s, bounds_m)
    tids, lasts, rows, known = tids[idx], lasts[idx], rows[idx], known[idx]
    tracks = dict(bank.tracks)
    lost_m2 = 2.0 * cfg.drop_position_sigma_m ** 2
    # quick pass: estimates our current tracks dominate change nothing (CI optimum w = 1)
    skip = np.zeros(len(tids), dtype=bool)
    if known.any():
        pa = np.array([tracks[int(t)].P for t in ours])
        skip[known] = _dominated(pa[rows[known]], pb[known])
    order = np.argsort(tids, kind="stable")
    ids, starts = np.unique(tids[order], return_index=True)
    all_skip = np.logical_and.reduceat(skip[order], starts)
    newest = np.maximum.reduceat(lasts[order], starts)
    ends = np.append(starts[1:], len(order))
    for g in range(len(ids)):
        tid = int(ids[g])
        t = tracks.get(tid)
        if t is not None and all_skip[g]:
            if newest[g] > t.last_detection_step:
                tracks[tid] = evolve(t, last_detection_step=int(newest[g]))
            continue
        for n in order[starts[g]:ends[g]].tolist():
            if t is None:
                if pb[n][0, 0] + pb[n][1, 1] > lost_m2:
                    continue  # a peer's lost track is not adopted (else it circulates for ever)
                if lasts[n] <= bank.deleted_at.get(tid, -1):
                    continue  # nor one the NIS monitor deleted here, without a newer detection
                x, p = xb[n].copy(), pb[n].copy()
                t = Track(tid, x, p, bank.step, int(lasts[n]), modes=new_modes(x, p, cfg))
                continue
            last = max(t.last_detection_step, int(lasts[n]))
            # a dominated estimate has CI optimum w = 1 (ours): P(w) >= Pa for every w
            if not _dominated(t.P[None], pb[n][None])[0]:
                x, p, _ = covariance_intersection_batch(t.x[None], t.P[None], xb[n][None], pb[n][None])
                # IMM: CI on the combined estimate, then both models set to it
                t = _with_estimate(t, x[0], p[0], last_detection_step=last)
            elif last > t.last_detection_step:
                t = evolve(t, last_detection_step=last)
        if t is not None:
            tracks[tid] = t
    return evolve(bank, tracks=tracks, estimates_ahead=ahead)


def estimates(bank: TrackBank) -> TrackTable:
    """The bank's tracks as a table of shareable estimates, sorted by target id (copies)."""
    ts = [t for _, t in sorted(bank.tracks.items())]
    n = len(ts)
    return TrackTable(target_ids=np.array([t.target_id for t in ts], dtype=np.int64),
                      steps=np.array([t.step for t in ts], dtype=np.int64),
                      last_detection_steps=np.array([t.last_detection_step for t in ts], dtype=np.int64),
                      states=np.array([t.x for t in ts], dtype=float).reshape(n, 4),
                      covariances=np.array([t.P for t in ts], dtype=float).reshape(n, 4, 4))
