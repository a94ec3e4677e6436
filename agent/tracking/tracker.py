"""The tracker for detections without identities (camera ``identities = false``), pure.

The identity-known filter bank (``agent.tracking.kalman``) keys tracks by the true target id; a real
camera gives positions only, misses targets and reports false ones. This tracker keeps its
own tracks, named by serial ids scoped to the agent (``(agent, track id)`` names a track in
the team), and decides which detection is whose (``agent.tracking.association``).

One :func:`step` at step ``k`` (the agent core's order)
-------------------------------------------------------
1. Each peer's scan of ``k - 1`` (its footprint and detections, from its share), sorted by
   ``(step, sender)``, at the tracks' step: gate, associate (GNN or JPDA), update; with
   ``track_management = "existence"`` (the default) every track the scan's footprint may
   have seen gets the look's evidence in its existence score (``agent.tracking.existence``:
   Pd-weighted, a track no footprint covered is not penalised), and the initiator starts a
   track at each unused detection with the score of a new target against clutter
   (:func:`initial_score`; even odds for one just outside a track's gate).
2. Predict every track to ``k``; our own scan of ``k`` the same way.
3. Bookkeeping once per step (:func:`_confirm_or_delete`, the deleter): with existence, a
   track is confirmed once its existence reaches ``confirm_existence`` (a tentative one in
   the near gate of a confirmed track waits: one target's second track) and deleted below
   ``delete_existence``; with M-of-N, confirmation over the last
   ``confirm_n`` steps at which a footprint covered the track's predicted position (a
   tentative track whose window is full without ``confirm_m`` hits, or with no detection for
   ``confirm_n`` steps, is deleted) and deletion after
   ``delete_misses`` consecutive steps whose predicted position lay inside a footprint of
   the step (ours of ``k`` or a peer's of ``k - 1``) without an associated detection. Both:
   the covariance bound ``drop_position_sigma_m``; the NIS monitor.
4. Peers' confirmed tracks (their ``TrackTable`` s) associated track to track: gate on
   ``d2 = (xa - xb)^T (Pa + Pb)^-1 (xa - xb)`` (chi-square, 4 dof; near a wall also with the
   normal velocity mirrored, as one estimate may have bounced a step before the other), the
   pair of ``peer_map`` kept while it stays inside the gate, the rest by GNN; pairs fused by
   covariance intersection (``agent.tracking.kalman.covariance_intersection_batch``), a tentative
   track of ours so paired is confirmed (the team confirmed it; with existence its score is
   raised to the confirmation score, never summed with the peer's: the peer's evidence
   reached us as its scans); a peer track left over is
   adopted as a confirmed track of ours when it was detected recently
   (``last_detection_step > k - delete_misses``; with existence ``k - 2``, see
   ``EXISTENCE_ADOPT_STEPS``).
5. Confirmed own tracks that became duplicates of one target (gated against each other as
   in 4, not both hit by two or more scans of the last ``SCAN_MEMORY_STEPS`` steps: two
   targets are seen together scan after scan, a false alarm beside a target once) are
   merged by covariance intersection into the older one (``peer_map`` follows). Tentative
   tracks are left to confirmation: one near a confirmed track may be a second target.

Why existence and not M-of-N (measured, docs/tracking.md): a searching camera passes a
target in one to three looks and does not come back to a tentative track (the controller
plans on confirmed tracks only); M-of-N deleted such tracks six steps after their last
detection whether anybody had looked or not, and needed four hits, so the team confirmed
none of the targets on the schema defaults.

Decisions (the issue leaves them open)
--------------------------------------
- Misses count peers' footprints too: a track whose target has left is otherwise kept by
  every agent that does not look there, shared as confirmed, and re-adopted by the one that
  looked -- a ghost that circulates. With M-of-N a miss is counted per step, not per
  footprint; an existence score takes each footprint's look (independent draws).
- Adoption needs a recent detection, for the same reason (a peer's coasting track of a
  target we deleted is not brought back).
- The NIS monitor acts on the upper side of its band only (the filter is over-confident:
  its innovations are larger than it believes). Below the band the filter is pessimistic;
  re-initialising would make it more so (a static target's first steps, whose prior
  velocity variance is large, would loop). Both sides are counted.
- With JPDA, a detection starts a track when the tracks together explain less than half of
  it (``sum_i beta_ij < 0.5``); a track counts as hit when ``1 - beta_i0 >= 0.5``. The
  detection probability of a track is the camera's at its predicted position clipped into
  the footprint (a gated detection lies near it).
- IMM (``filter = "imm"``): two constant-velocity models with the white accelerations
  ``imm_accel_sigma_mps2`` and a symmetric switch probability; the equations are filterpy's
  ``IMMEstimator`` (tests compare them), the prediction mixes once per step. A fused or
  merged IMM track sets both models to the new estimate and keeps the mode probabilities; a
  re-initialised one starts afresh (equal probabilities). Peers' estimates are predicted
  with the KF's ``accel_sigma_mps2``.
- Per-track NIS counts every detection the track took (own and peers'); the step returns
  those of our own scan (``Share.nis``).

Inputs are trusted (``common.codec.decode`` and ``common.config``); nothing is re-validated.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from agent.tracking import association, existence
# the IMM pieces live with the identity-known filters, which use them too (_switch_matrix: tests)
from agent.tracking.kalman import (Modes, _dominated, _gauss_likelihood, _kf_update, _switch_matrix, _with_estimate,  # noqa: F401
                            covariance_intersection_batch, imm_combine, imm_predict, imm_update, new_modes, prior)
from common.config import CameraConfig, TrackingConfig
from common.messages import Detection, Footprint, TrackTable
from common.motion import predict_reflected
from common.stats import chi2_band

SCAN_MEMORY_STEPS = 4   # scans (sender, step) remembered so that a repeated one is applied once
T2T_DOF = 4             # track-to-track gating on the whole state [x, y, vx, vy]
_FLOOR = 1e-12          # floor of the detection probability and the clutter density (logs)
NEAR_GATE_PROBABILITY = 1.0 - 1e-6   # a new track this close to a track starts at even odds
# with existence scores a peer's track is adopted only if detected at one of the last two steps:
# two misses of a perfect camera delete a track, and its peers' older copies must not bring it back
EXISTENCE_ADOPT_STEPS = 2
LOOK_SIGMAS = 5.0   # beyond this many position sigmas outside a footprint a track's mass in it is below 3e-7


@dataclass(frozen=True, eq=False)
class Track:
    """One track of ours.

    Attributes
    ----------
    track_id : int
        Serial, scoped to the agent.
    x : ndarray, shape (4,)
    P : ndarray, shape (4, 4)
        The estimate (an IMM track's combined one). Do not mutate.
    step : int
    last_detection_step : int
    confirmed : bool
    hits : tuple of bool
        Per step since birth, whether a detection was associated (kept until confirmed).
    misses : int
        Consecutive steps seen by a footprint without an associated detection.
    nis : tuple of float
        The last ``nis_window`` NIS values since the track's (re)initialisation.
    last_z : tuple (step, x, y, variance)
        The newest associated detection (where a re-initialisation starts).
    modes : Modes or None
        IMM models (``filter = "imm"``).
    scans : frozenset of (sender, step)
        The scans of the last ``SCAN_MEMORY_STEPS`` steps that hit the track (two tracks hit
        together by two scans are two targets: never merged).
    score : float
        Log-odds of the target's existence (``track_management = "existence"``,
        ``agent.tracking.existence``); 0 with M-of-N.
    """

    track_id: int
    x: np.ndarray
    P: np.ndarray
    step: int
    last_detection_step: int
    confirmed: bool = False
    hits: tuple = ()
    misses: int = 0
    nis: tuple = ()
    last_z: tuple = ()
    modes: Modes | None = None
    scans: frozenset = frozenset()
    score: float = 0.0


@dataclass(frozen=True)
class Counters:
    """What the tracker did (cumulative)."""

    created: int = 0
    confirmed: int = 0
    deleted_tentative: int = 0
    deleted_misses: int = 0
    deleted_sigma: int = 0
    nis_high: int = 0
    nis_low: int = 0
    nis_reinit: int = 0
    nis_deleted: int = 0
    fused: int = 0
    adopted: int = 0
    merged: int = 0
    jpda_fallbacks: int = 0
    out_of_sequence: int = 0
    duplicate_scans: int = 0


@dataclass(frozen=True, eq=False)
class TrackerState:
    """One agent's tracks without identities (immutable by convention).

    Attributes
    ----------
    tracks : dict track id -> Track
        Every track is at ``step``.
    step : int
        -1 for a new tracker.
    next_id : int
    peer_map : dict (peer id, peer track id) -> own track id
    scans : frozenset of (sender, step)
        Scans applied in the last ``SCAN_MEMORY_STEPS`` steps.
    counters : Counters
    """

    tracks: dict = field(default_factory=dict)
    step: int = -1
    next_id: int = 0
    peer_map: dict = field(default_factory=dict)
    scans: frozenset = frozenset()
    counters: Counters = Counters()


# --------------------------------------------------------------------------- filters


def _mixture(x: np.ndarray, p: np.ndarray, w0: float, xs: list, ps: list, ws: list) -> tuple[np.ndarray, np.ndarray]:
    """Moments of ``w0 N(x, P) + sum_j w_j N(x_j, P_j)`` (the PDA update's Gaussian)."""
    wt = np.array([w0, *ws])
    wt = wt / wt.sum()
    allx = np.array([x, *xs])
    allp = np.array([p, *ps])
    m = wt @ allx
    d = allx - m
    c = np.einsum("i,ijk->jk", wt, allp + d[:, :, None] * d[:, None, :])
    return m, 0.5 * (c + c.T)


def _pda_kf(x: np.ndarray, p: np.ndarray, zs: np.ndarray, vs: np.ndarray, beta: np.ndarray, beta0: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """PDA update: the mixture of the missed hypothesis (weight ``beta0``) and each detection's
    Kalman update (weight ``beta_j``), moment-matched (each detection keeps its own ``R``)."""
    on = np.flatnonzero(beta > 0.0)
    xs, ps = [], []
    for j in on.tolist():
        xj, pj, _ = _kf_update(x, p, zs[j], float(vs[j]))
        xs.append(xj)
        ps.append(pj)
    return _mixture(x, p, beta0, xs, ps, beta[on].tolist())


def _pda_imm(modes: Modes, zs: np.ndarray, vs: np.ndarray, beta: np.ndarray, beta0: float, pd: float,
             gate_probability: float, clutter: float) -> Modes:
    """IMM-PDA: each model's PDA update with the track's weights; model likelihood
    ``L_i = (1 - Pd Pg) + Pd / lambda sum_j N(y_ij; 0, S_ij)`` over the gated detections."""
    on = np.flatnonzero(beta > 0.0)
    xs, ps, lik = np.empty_like(modes.x), np.empty_like(modes.P), np.empty(len(modes.mu))
    for i in range(len(modes.mu)):
        lik[i] = (1.0 - pd * gate_probability) + pd / clutter * sum(
            _gauss_likelihood(zs[j] - modes.x[i, :2], modes.P[i, :2, :2] + vs[j] * np.eye(2)) for j in on.tolist())
        xs[i], ps[i] = _pda_kf(modes.x[i], modes.P[i], zs, vs, beta, beta0)
    mu = modes.mu * lik
    total = mu.sum()
    return Modes(mu / total if total > 0.0 else modes.mu, xs, ps)


# --------------------------------------------------------------------------- track helpers


def _born(track_id: int, step: int, z: np.ndarray, var: float, cfg: TrackingConfig, confirmed: bool = False,
          hits: tuple = (), score: float = 0.0) -> Track:
    """A track started at a detection: ``x = [z, 0, 0]``, ``P = diag(R, R, v0^2, v0^2)``."""
    x, p = prior(z, var, cfg)
    return Track(track_id, x, p, step, step, confirmed=confirmed, hits=hits,
                 last_z=(step, float(z[0]), float(z[1]), float(var)), modes=new_modes(x, p, cfg), score=score)


# --------------------------------------------------------------------------- initiator and deleter


def _uses_existence(cfg: TrackingConfig) -> bool:
    return cfg.track_management == "existence"


def _thresholds(cfg: TrackingConfig) -> tuple[float, float, float]:
    """Scores ``(delete, confirm, max)`` of ``track_management = "existence"``."""
    return existence.logit(cfg.delete_existence), existence.logit(cfg.confirm_existence), \
        existence.logit(cfg.max_existence)


def initial_score(footprint: Footprint, cfg: TrackingConfig, camera: CameraConfig) -> float:
    """The initiator's score of a track started at one of the footprint's detections (0 with M-of-N)."""
    if not _uses_existence(cfg):
        return 0.0
    return min(existence.birth_score(cfg.birth_density_per_m2, clutter_density(footprint, cfg, camera)),
               _thresholds(cfg)[2])


def _looked_at(tracks: dict, ts: list, zhat: np.ndarray, hph: np.ndarray, footprint: Footprint, cfg: TrackingConfig,
               camera: CameraConfig, ratio_sum: np.ndarray) -> dict:
    """``tracks`` with the scores of ``ts`` (as predicted to the scan: positions ``zhat`` (t, 2),
    their covariances ``hph`` (t, 2, 2)) after one look (``agent.tracking.existence``): ``Pd``
    of the look is the camera's at the predicted position times the predicted position's
    mass inside the footprint."""
    if not ts:
        return tracks
    # tracks further than LOOK_SIGMAS from the rectangle have no mass in it (score unchanged)
    reach = np.asarray(footprint.half_width_m) + LOOK_SIGMAS * np.sqrt(np.diagonal(hph, axis1=1, axis2=2))
    on = np.flatnonzero(np.all(np.abs(zhat - np.asarray(footprint.center_m)) <= reach, axis=1))
    if not len(on):
        return tracks
    ts = [ts[i] for i in on.tolist()]
    pd = detection_probability(zhat[on], footprint, camera) * existence.look_probability(
        zhat[on], hph[on], footprint.center_m, footprint.half_width_m)
    new = existence.score_update(np.array([t.score for t in ts]), pd, cfg.gate_probability,
                                 np.asarray(ratio_sum)[on], _thresholds(cfg)[2])
    out = dict(tracks)
    for t, score in zip(ts, new.tolist()):
        if score != t.score:
            out[t.track_id] = replace(out[t.track_id], score=float(score))
    return out


def _shadowed(tracks: dict) -> set:
    """Tentative tracks inside the near gate of a confirmed track (position only,
    ``(za - zb)^T (Pa + Pb)^-1 (za - zb)``): one target's second track from a detection that
    missed an over-confident gate; confirmed only once the two are apart or the other is gone."""
    conf = [t for t in tracks.values() if t.confirmed]
    tent = [t for t in tracks.values() if not t.confirmed]
    if not conf or not tent:
        return set()
    inn = association.innovations(np.array([t.x[:2] for t in conf]), np.array([t.P[:2, :2] for t in conf]),
                                  np.array([t.x[:2] for t in tent]), np.array([t.P[:2, :2] for t in tent]))
    near = (inn.d2 <= association.gate_threshold(NEAR_GATE_PROBABILITY, 2)).any(axis=0)
    return {t.track_id for t, n in zip(tent, near.tolist()) if n}


def _confirm_or_delete(t: Track, k: int, hit: bool, looked: bool, cfg: TrackingConfig, c: dict,
                       shadowed: bool = False) -> Track | None:
    """The deleter and the confirmation of one track, once per step: the track kept (perhaps
    confirmed now) or None (deleted, counted)."""
    if _uses_existence(cfg):
        low, confirm, _ = _thresholds(cfg)
        if t.score < low:
            c["deleted_misses" if t.confirmed else "deleted_tentative"] += 1
            return None
        if not t.confirmed and t.score >= confirm and not shadowed:
            c["confirmed"] += 1
            t = replace(t, confirmed=True)
        return replace(t, misses=0 if hit else t.misses + looked)
    if not t.confirmed:
        # the window holds the steps a camera could have seen the track: a target crossing
        # two footprints a few steps apart is judged on its looks, not on the steps between
        hits = t.hits + (hit,) if hit or looked else t.hits
        if sum(hits[-cfg.confirm_n:]) >= cfg.confirm_m:
            t = replace(t, confirmed=True, hits=())
            c["confirmed"] += 1
        elif len(hits) >= cfg.confirm_n or k - t.last_detection_step >= cfg.confirm_n:
            c["deleted_tentative"] += 1
            return None
        else:
            t = replace(t, hits=hits)
    misses = 0 if hit else t.misses + looked
    if misses >= cfg.delete_misses:
        c["deleted_misses"] += 1
        return None
    return replace(t, misses=misses)


def _team_confirmed(t: Track, cfg: TrackingConfig) -> Track:
    """Our track after a peer's confirmed track of its target was paired with it (no sum of
    the two scores: the peers' detections reach us as their scans, counted there once)."""
    if _uses_existence(cfg):
        return replace(t, confirmed=True, hits=(), score=max(t.score, _thresholds(cfg)[1]))
    return replace(t, confirmed=True, hits=())


def _predict_tracks(tracks: dict, step: int, cfg: TrackingConfig, dt_s: float, bounds_m) -> dict:
    """Every track behind ``step`` predicted to it (KF tracks all at once)."""
    out = dict(tracks)
    kf = [t for t in tracks.values() if t.step < step and t.modes is None]
    if kf:
        x, p = predict_reflected(np.array([t.x for t in kf]), np.array([t.P for t in kf]),
                                 np.array([step - t.step for t in kf]), dt_s, cfg.accel_sigma_mps2, bounds_m)
        for i, t in enumerate(kf):
            out[t.track_id] = replace(t, x=x[i], P=p[i], step=step)
    for t in tracks.values():
        if t.step < step and t.modes is not None:
            modes = imm_predict(t.modes, step - t.step, dt_s, cfg.imm_accel_sigma_mps2, cfg.imm_switch_probability,
                                bounds_m)
            x, p = imm_combine(modes)
            out[t.track_id] = replace(t, x=x, P=p, step=step, modes=modes)
    return out


def detection_probability(positions_m: np.ndarray, footprint: Footprint, camera: CameraConfig) -> np.ndarray:
    """The camera's detection probability at ``positions_m`` (t, 2) clipped into the footprint
    (``CameraConfig.detection_probability_at`` of ``max(|dx|/hx, |dy|/hy)``, at most 1)."""
    c = np.asarray(footprint.center_m, dtype=float)
    hw = np.asarray(footprint.half_width_m, dtype=float)
    rel = np.minimum(np.max(np.abs(np.asarray(positions_m, dtype=float).reshape(-1, 2) - c) / hw, axis=1), 1.0)
    return np.clip(camera.detection_probability_at(rel), _FLOOR, 1.0)


def _inside(positions_m: np.ndarray, footprint: Footprint) -> np.ndarray:
    """Whether each position (t, 2) lies in the footprint's rectangle."""
    c = np.asarray(footprint.center_m, dtype=float)
    hw = np.asarray(footprint.half_width_m, dtype=float)
    return np.all(np.abs(np.asarray(positions_m, dtype=float).reshape(-1, 2) - c) <= hw, axis=1)


def clutter_density(footprint: Footprint, cfg: TrackingConfig, camera: CameraConfig) -> float:
    """``lambda`` per m^2: ``cfg.clutter_density_per_m2``, else the camera's false alarms over
    the footprint's area (floored: JPDA divides by it)."""
    if cfg.clutter_density_per_m2 is not None:
        return max(float(cfg.clutter_density_per_m2), _FLOOR)
    hx, hy = footprint.half_width_m
    return max(camera.false_alarms_per_footprint / (4.0 * hx * hy), _FLOOR)


# --------------------------------------------------------------------------- one scan


@dataclass
class _StepLog:
    """What one step's scans did to the tracks (scratch of :func:`step`, not state)."""

    hit: set = field(default_factory=set)
    looked: set = field(default_factory=set)
    new_nis: set = field(default_factory=set)
    nis_own: list = field(default_factory=list)
    fallbacks: int = 0
    created: int = 0


def _took(t: Track, x: np.ndarray, p: np.ndarray, modes: Modes | None, step: int, z: np.ndarray, var: float,
          nis: float) -> Track:
    """The track after it took detection ``z`` (variance ``var``) of ``step``: new estimate,
    the detection's NIS appended, ``z`` the point a re-initialisation starts from."""
    return replace(t, x=x, P=p, modes=modes, last_detection_step=max(t.last_detection_step, step),
                   nis=t.nis + (nis,), last_z=(step, float(z[0]), float(z[1]), var))


def _gnn_confirmed_first(ts: list, d2: np.ndarray, gated: np.ndarray) -> list[tuple[int, int]]:
    """GNN pairs ``(track index, detection)``: the confirmed tracks' assignment first, then the
    tentative tracks' on the detections left (Stone Soup's order: its initiator sees the
    detections its tracks did not take). One assignment of all would give a target's detection
    to a false alarm's tentative track whose wide gate holds it and a second detection
    (the most pairs first), and the target's track coasts (measured against Stone Soup 1.9:
    GOSPA 28 % above its own on the same detections)."""
    conf = np.array([t.confirmed for t in ts], dtype=bool)
    first = association.gnn(d2, gated & conf[:, None])
    used = np.zeros(d2.shape[1], dtype=bool)
    used[[j for _, j in first]] = True
    second = association.gnn(d2, gated & ~conf[:, None] & ~used[None, :])
    return sorted(first + second)


def _jpda_confirmed_first(ts: list, inn: association.Innovations, gated: np.ndarray, pd: np.ndarray,
                          gate_probability: float, lam: float) -> association.JpdaWeights:
    """JPDA weights: the confirmed tracks' first, then the tentative tracks' on the detections
    the confirmed ones explain less than half of (as :func:`_gnn_confirmed_first`; measured
    against Stone Soup 1.9, which starts tracks from the detections its tracks did not gate)."""
    conf = np.array([t.confirmed for t in ts], dtype=bool)
    first = association.jpda(inn, gated & conf[:, None], pd, gate_probability, lam)
    free = first.beta.sum(axis=0) < 0.5
    second = association.jpda(inn, gated & ~conf[:, None] & free[None, :], pd, gate_probability, lam)
    return association.JpdaWeights(np.where(conf[:, None], first.beta, second.beta),
                                   np.where(conf, first.beta_miss, second.beta_miss),
                                   first.fallbacks + second.fallbacks)


def _apply_scan(tracks: dict, next_id: int, footprint: Footprint, dets: Sequence[Detection], cfg: TrackingConfig,
                camera: CameraConfig, log: _StepLog, own: bool) -> tuple[dict, int]:
    """One scan (one camera's detections of one step) against the tracks at that step."""
    step = int(footprint.step)
    scan = (footprint.sender, step)
    ids = sorted(tracks)
    ts = [tracks[i] for i in ids]
    zhat = np.array([t.x[:2] for t in ts]).reshape(-1, 2)
    hph = np.array([t.P[:2, :2] for t in ts]).reshape(-1, 2, 2)
    for i in np.flatnonzero(_inside(zhat, footprint)).tolist():
        log.looked.add(ids[i])
    m = len(dets)
    scored = _uses_existence(cfg)
    if m == 0:
        if scored:
            tracks = _looked_at(tracks, ts, zhat, hph, footprint, cfg, camera, np.zeros(len(ts)))
        return tracks, next_id
    z = np.array([d.position_m for d in dets], dtype=float).reshape(m, 2)
    var = np.array([float(d.variance_m2) for d in dets])
    r = var[:, None, None] * np.eye(2)[None]
    inn = association.innovations(zhat, hph, z, r)
    gated = association.gate(inn.d2, association.gate_threshold(cfg.gate_probability, 2))
    tracks = dict(tracks)

    def hit(tid: int) -> None:
        log.hit.add(tid)
        log.new_nis.add(tid)
        tracks[tid] = replace(tracks[tid], scans=tracks[tid].scans | {scan})

    if cfg.associator == "jpda":
        pd = detection_probability(zhat, footprint, camera)
        lam = clutter_density(footprint, cfg, camera)
        w = _jpda_confirmed_first(ts, inn, gated, pd, cfg.gate_probability, lam)
        log.fallbacks += w.fallbacks
        for i, t in enumerate(ts):
            b = w.beta[i]
            if not (b > 0.0).any():
                continue
            if t.modes is None:
                x, p = _pda_kf(t.x, t.P, z, var, b, float(w.beta_miss[i]))
                modes = None
            else:
                modes = _pda_imm(t.modes, z, var, b, float(w.beta_miss[i]), float(pd[i]), cfg.gate_probability, lam)
                x, p = imm_combine(modes)
            if 1.0 - w.beta_miss[i] >= 0.5:
                # a hit: the NIS and the re-initialisation point are the likeliest detection's
                j = int(np.argmax(b))
                tracks[t.track_id] = _took(t, x, p, modes, step, z[j], float(var[j]), float(inn.d2[i, j]))
                hit(t.track_id)
                if own:
                    log.nis_own.append(float(inn.d2[i, j]))
            else:
                tracks[t.track_id] = replace(t, x=x, P=p, modes=modes)
        starts = np.flatnonzero(w.beta.sum(axis=0) < 0.5).tolist()
        if scored:
            # a detection's likelihood ratio shared among the tracks by their weights
            share = w.beta / np.maximum(w.beta.sum(axis=0, keepdims=True), _FLOOR)
            ratio = existence.likelihood_ratio(inn.d2, inn.log_det_s, lam)
            ratio_sum = np.where(gated, ratio * share, 0.0).sum(axis=1)
    else:
        pairs = _gnn_confirmed_first(ts, inn.d2, gated)
        for i, j in pairs:
            t = ts[i]
            if t.modes is None:
                x, p, _ = _kf_update(t.x, t.P, z[j], float(var[j]))
                p = 0.5 * (p + p.T)
                modes = None
            else:
                modes = imm_update(t.modes, z[j], float(var[j]))
                x, p = imm_combine(modes)
            tracks[t.track_id] = _took(t, x, p, modes, step, z[j], float(var[j]), float(inn.d2[i, j]))
            hit(t.track_id)
            if own:
                log.nis_own.append(float(inn.d2[i, j]))
        used = {j for _, j in pairs}
        starts = [j for j in range(m) if j not in used]
        if scored:
            ratio_sum = np.zeros(len(ts))
            if pairs:
                i, j = np.array(pairs).T
                ratio_sum[i] = existence.likelihood_ratio(inn.d2[i, j], inn.log_det_s[i, j],
                                                          clutter_density(footprint, cfg, camera))
    if scored:
        tracks = _looked_at(tracks, ts, zhat, hph, footprint, cfg, camera, ratio_sum)
    score0 = initial_score(footprint, cfg, camera)
    # a detection just outside a track's gate may be that target's (an over-confident
    # filter): its track starts at even odds and needs a second hit (measured: duplicates)
    near = (inn.d2 <= association.gate_threshold(NEAR_GATE_PROBABILITY, 2)).any(axis=0) if scored and ts else ()
    for j in starts:
        score = min(score0, 0.0) if len(near) and near[j] else score0
        tracks[next_id] = _born(next_id, step, z[j], float(var[j]), cfg, score=score)
        hit(next_id)
        log.new_nis.discard(next_id)
        log.created += 1
        next_id += 1
    return tracks, next_id


# --------------------------------------------------------------------------- bookkeeping


def _bookkeeping(tracks: dict, log: _StepLog, k: int, cfg: TrackingConfig, dt_s: float, bounds_m, c: dict) -> dict:
    """Confirmation, deletion and the NIS monitor, once per step (see the module docstring)."""
    shadowed = _shadowed(tracks) if _uses_existence(cfg) else set()
    out = {}
    limit_m2 = 2.0 * cfg.drop_position_sigma_m ** 2
    band = chi2_band(cfg.nis_band_probability, 2 * cfg.nis_window) if cfg.nis_window > 0 else None
    for tid, t in tracks.items():
        t = _confirm_or_delete(t, k, tid in log.hit, tid in log.looked, cfg, c, tid in shadowed)
        if t is None:
            continue
        if not t.P[0, 0] + t.P[1, 1] <= limit_m2:
            c["deleted_sigma"] += 1
            continue
        nis = t.nis[-cfg.nis_window:] if cfg.nis_window > 0 else ()
        t = replace(t, nis=nis, scans=frozenset(sc for sc in t.scans if sc[1] > k - SCAN_MEMORY_STEPS))
        if band is not None and cfg.nis_action != "none" and tid in log.new_nis and len(nis) == cfg.nis_window:
            # a consistent filter's NIS are chi2(2) and independent: their sum over the window
            # is chi2(2 window), the moving average's band times the window
            total = float(sum(nis))
            if total < band[0]:
                c["nis_low"] += 1
            elif total > band[1]:
                c["nis_high"] += 1
                if cfg.nis_action == "delete":
                    c["nis_deleted"] += 1
                    continue
                c["nis_reinit"] += 1
                zs, zx, zy, zv = t.last_z
                fresh = _born(tid, int(zs), np.array([zx, zy]), zv, cfg, confirmed=t.confirmed, hits=t.hits)
                fresh = _predict_tracks({tid: fresh}, k, cfg, dt_s, bounds_m)[tid]
                t = replace(fresh, last_detection_step=t.last_detection_step, score=t.score)
        out[tid] = t
    return out


# --------------------------------------------------------------------------- track to track


def _t2t_d2(xa: np.ndarray, pa: np.ndarray, xb: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """``d2_ij = (xa_i - xb_j)^T (Pa_i + Pb_j)^-1 (xa_i - xb_j)``: (a, 4), (a, 4, 4), (b, 4), (b, 4, 4) -> (a, b)."""
    d = xa[:, None, :] - xb[None, :, :]
    s = pa[:, None] + pb[None, :]
    return np.einsum("abi,abi->ab", d, np.linalg.solve(s, d[..., None])[..., 0])


# sign of (x, y, vx, vy) under each wall ambiguity: none, the x velocity, the y velocity, both
_FLIPS = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0], [1.0, 1.0, 1.0, -1.0], [1.0, 1.0, -1.0, -1.0]])


def _near_walls(x: np.ndarray, p: np.ndarray, bounds_m, dt_s: float) -> np.ndarray:
    """Per state (m, 4), whether it is within ``3 sigma + 2 |v| dt`` of an x wall and of a y wall: (m, 2)."""
    out = np.zeros((len(x), 2), dtype=bool)
    if bounds_m is None:
        return out
    for axis, (lo, hi) in enumerate(((bounds_m[0], bounds_m[1]), (bounds_m[2], bounds_m[3]))):
        margin = 3.0 * np.sqrt(p[:, axis, axis]) + 2.0 * np.abs(x[:, 2 + axis]) * dt_s
        out[:, axis] = np.minimum(x[:, axis] - lo, hi - x[:, axis]) <= margin
    return out


def _t2t_match(xa: np.ndarray, pa: np.ndarray, xb: np.ndarray, pb: np.ndarray, bounds_m, dt_s: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Track-to-track distances allowing for the walls: ``(d2 (a, b), flip (a, b) index into _FLIPS)``.

    Near a wall one estimate may have bounced and the other not yet (the mean is reflected
    when it crosses, a step early or late): the velocity component normal to that wall is
    then compared mirrored too, and the nearer reading kept.
    """
    d2 = _t2t_d2(xa, pa, xb, pb)
    flip = np.zeros(d2.shape, dtype=np.int64)
    near_a, near_b = _near_walls(xa, pa, bounds_m, dt_s), _near_walls(xb, pb, bounds_m, dt_s)
    near = near_a[:, None, :] | near_b[None, :, :]                   # (a, b, 2)
    if not near.any():
        return d2, flip
    for f in (1, 2, 3):
        need = (near[..., 0] | (f & 1 == 0)) & (near[..., 1] | (f & 2 == 0))
        if not need.any():
            continue
        j = _FLIPS[f]
        # P' = J P J^T with J diagonal
        alt = np.where(need, _t2t_d2(xa, pa, xb * j, pb * np.outer(j, j)), np.inf)
        better = alt < d2
        d2 = np.where(better, alt, d2)
        flip = np.where(better, f, flip)
    return d2, flip


def _fuse_pairs(tracks: dict, pairs: list, xb: np.ndarray, pb: np.ndarray, lasts: list, cfg: TrackingConfig
                ) -> dict:
    """Our tracks and peers' estimates of their targets fused by covariance intersection, all
    pairs ``(own id, row)`` at once.

    Every pair is fused: skipping estimates whose newest detection is not newer than ours
    (``agent.tracking.kalman.fuse`` does) lets the agents' tracks drift apart under loss, and drifted
    tracks no longer gate, so the team picture gets duplicates (measured).
    """
    if not pairs:
        return tracks
    rows = [b for _, b in pairs]
    pa = np.array([tracks[own].P for own, _ in pairs])
    # an estimate ours dominates (Pb >= Pa) has the CI optimum w = 1: ours unchanged
    todo = np.flatnonzero(~_dominated(pa, pb[rows]))
    if len(todo):
        x, p, _ = covariance_intersection_batch(np.array([tracks[pairs[n][0]].x for n in todo]), pa[todo],
                                                xb[[rows[n] for n in todo]], pb[[rows[n] for n in todo]])
    fused = {int(n): m for m, n in enumerate(todo)}
    tracks = dict(tracks)
    for n, (own, b) in enumerate(pairs):
        t = tracks[own]
        changes = {"last_detection_step": max(t.last_detection_step, int(lasts[b]))}
        if lasts[b] > t.last_detection_step:
            changes["misses"] = 0  # a peer saw the target after our last detection
            if _uses_existence(cfg):
                changes["score"] = max(t.score, _thresholds(cfg)[1])
        if n in fused:
            tracks[own] = _with_estimate(t, x[fused[n]], p[fused[n]], **changes)
        else:
            tracks[own] = replace(t, **changes)
    return tracks


def _fuse_peers(tracks: dict, next_id: int, peer_map: dict, tables: Sequence[tuple[str, TrackTable]], k: int,
                cfg: TrackingConfig, dt_s: float, bounds_m, c: dict) -> tuple[dict, int, dict]:
    """Step 4 of the module docstring: peers' confirmed tracks associated, fused or adopted."""
    thr = association.gate_threshold(cfg.gate_probability, T2T_DOF)
    limit_m2 = 2.0 * cfg.drop_position_sigma_m ** 2
    recent = EXISTENCE_ADOPT_STEPS if _uses_existence(cfg) else cfg.delete_misses
    tracks, peer_map = dict(tracks), dict(peer_map)
    for peer, table in sorted(tables, key=lambda pt: pt[0]):
        keep = table.steps <= k
        c["out_of_sequence"] += int((~keep).sum())
        rows = np.flatnonzero(keep)
        # the peer's tracks that are gone from its table are no longer mapped
        present = set(table.target_ids[rows].tolist())
        for key in [key for key in peer_map if key[0] == peer and key[1] not in present]:
            del peer_map[key]
        if not len(rows):
            continue
        xb, pb = predict_reflected(table.states[rows], table.covariances[rows], k - table.steps[rows], dt_s,
                                   cfg.accel_sigma_mps2, bounds_m)
        xb, pb = xb.copy(), pb.copy()   # rows are mirrored in place below
        pids = table.target_ids[rows].tolist()
        lasts = table.last_detection_steps[rows].tolist()
        ids = sorted(tracks)
        pos = {tid: n for n, tid in enumerate(ids)}
        if ids:
            d2, flip = _t2t_match(np.array([tracks[i].x for i in ids]), np.array([tracks[i].P for i in ids]), xb, pb,
                                  bounds_m, dt_s)
        else:
            d2, flip = np.zeros((0, len(rows))), np.zeros((0, len(rows)), dtype=np.int64)
        gated = association.gate(d2, thr)
        pairs: dict[int, int] = {}  # peer row -> own track id
        for b, pid in enumerate(pids):
            own = peer_map.get((peer, pid))
            if own in pos and gated[pos[own], b] and own not in pairs.values():
                pairs[b] = own
        free_a = [a for a, tid in enumerate(ids) if tid not in pairs.values()]
        free_b = [b for b in range(len(pids)) if b not in pairs]
        if free_a and free_b:
            sub = association.gnn(d2[np.ix_(free_a, free_b)], gated[np.ix_(free_a, free_b)])
            for a, b in sub:
                pairs[free_b[b]] = ids[free_a[a]]
        for b, own in pairs.items():
            # the peer's estimate in our estimate's wall convention (P' = J P J^T)
            j = _FLIPS[flip[pos[own], b]]
            xb[b], pb[b] = xb[b] * j, pb[b] * np.outer(j, j)
            t = tracks[own]
            if not t.confirmed:
                tracks[own] = _team_confirmed(t, cfg)   # the team confirmed it
                c["confirmed"] += 1
            peer_map[(peer, pids[b])] = own
        c["fused"] += len(pairs)
        tracks = _fuse_pairs(tracks, sorted((own, b) for b, own in pairs.items()), xb, pb, lasts, cfg)
        for b, pid in enumerate(pids):
            if b in pairs:
                continue
            # adopted only if detected after the newest step at which a looker may have deleted it
            if lasts[b] > k - recent and pb[b][0, 0] + pb[b][1, 1] <= limit_m2:
                t = _born(next_id, k, xb[b][:2], 1.0, cfg, confirmed=True,
                          score=_thresholds(cfg)[1] if _uses_existence(cfg) else 0.0)
                tracks[next_id] = _with_estimate(t, xb[b].copy(), pb[b].copy(), last_detection_step=int(lasts[b]),
                                                 last_z=())
                peer_map[(peer, pid)] = next_id
                next_id += 1
                c["adopted"] += 1
            else:
                peer_map.pop((peer, pid), None)
    return tracks, next_id, peer_map


def _merge_duplicates(tracks: dict, peer_map: dict, cfg: TrackingConfig, dt_s: float, bounds_m, c: dict
                      ) -> tuple[dict, dict]:
    """Step 5 of the module docstring: own duplicates of one target merged into the older track."""
    ids = sorted(i for i, t in tracks.items() if t.confirmed)
    if len(ids) < 2:
        return tracks, peer_map
    x = np.array([tracks[i].x for i in ids])
    p = np.array([tracks[i].P for i in ids])
    d2, flip = _t2t_match(x, p, x, p, bounds_m, dt_s)
    thr = association.gate_threshold(cfg.gate_probability, T2T_DOF)
    cand = [(float(d2[a, b]), a, b) for a in range(len(ids)) for b in range(a + 1, len(ids)) if d2[a, b] <= thr]
    if not cand:
        return tracks, peer_map
    tracks, peer_map = dict(tracks), dict(peer_map)
    gone: set = set()
    for _, a, b in sorted(cand):
        ia, ib = ids[a], ids[b]
        if ia in gone or ib in gone:
            continue
        ta, tb = tracks[ia], tracks[ib]
        if len(ta.scans & tb.scans) >= 2:
            continue  # two scans saw both: two targets (one may be a false alarm's coincidence)
        j = _FLIPS[flip[a, b]]
        # tb in ta's wall convention (P' = J P J^T)
        x2, p2, _ = covariance_intersection_batch(ta.x[None], ta.P[None], (tb.x * j)[None],
                                                  (tb.P * np.outer(j, j))[None])
        last = max(ta.last_detection_step, tb.last_detection_step)
        newest = ta if ta.last_detection_step >= tb.last_detection_step else tb
        tracks[ia] = _with_estimate(ta, x2[0], p2[0], last_detection_step=last, misses=min(ta.misses, tb.misses),
                                    last_z=newest.last_z or ta.last_z, scans=ta.scans | tb.scans,
                                    score=max(ta.score, tb.score))
        del tracks[ib]
        gone.add(ib)
        for key, own in list(peer_map.items()):
            if own == ib:
                peer_map[key] = ia
        c["merged"] += 1
    return tracks, peer_map


# --------------------------------------------------------------------------- the step


def step(state: TrackerState, k: int, own_footprint: Footprint, own_detections: Sequence[Detection],
         peer_scans: Sequence[tuple[Footprint, Sequence[Detection]]],
         peer_tables: Sequence[tuple[str, TrackTable]], cfg: TrackingConfig, camera: CameraConfig, dt_s: float,
         bounds_m: tuple[float, float, float, float] | None = None) -> tuple[TrackerState, tuple[float, ...]]:
    """One tracker step ``k`` (the order of the module docstring).

    Parameters
    ----------
    state : TrackerState
        At a step before ``k``.
    k : int
    own_footprint : Footprint
        Ours of step ``k``.
    own_detections : sequence of Detection
        Ours of step ``k``.
    peer_scans : sequence of (Footprint, detections)
        Each peer share's footprint and detections (normally of ``k - 1``).
    peer_tables : sequence of (peer id, TrackTable)
        Each peer share's (confirmed) tracks.
    cfg, camera : the scenario's ``[tracking]`` and ``[agents.camera]``
    dt_s : float
    bounds_m : ``(x_min, x_max, y_min, y_max)`` or None
        Walls the predicted means bounce off.

    Returns
    -------
    (TrackerState, nis)
        ``nis``: the NIS of each own detection applied this step, in application order.
    """
    if k <= state.step:
        raise ValueError(f"tracker is at step {state.step}; step {k} is not after it")
    c = {name: getattr(state.counters, name) for name in Counters.__dataclass_fields__}
    log = _StepLog()
    tracks, at, next_id = state.tracks, state.step, state.next_id
    done = set(state.scans)
    scans = sorted(((fp, tuple(dets)) for fp, dets in peer_scans), key=lambda fd: (fd[0].step, fd[0].sender))
    scans.append((own_footprint, tuple(own_detections)))
    for n, (fp, dets) in enumerate(scans):
        key = (fp.sender, int(fp.step))
        if key in done:
            c["duplicate_scans"] += 1
            continue
        if fp.step < at or fp.step > k:
            c["out_of_sequence"] += 1
            continue
        done.add(key)
        if fp.step > at:
            tracks = _predict_tracks(tracks, int(fp.step), cfg, dt_s, bounds_m)
            at = int(fp.step)
        tracks, next_id = _apply_scan(tracks, next_id, fp, dets, cfg, camera, log, own=n == len(scans) - 1)
    if at < k:
        tracks = _predict_tracks(tracks, k, cfg, dt_s, bounds_m)
    c["created"] += log.created
    c["jpda_fallbacks"] += log.fallbacks
    tracks = _bookkeeping(tracks, log, k, cfg, dt_s, bounds_m, c)
    tracks, next_id, peer_map = _fuse_peers(tracks, next_id, {key: v for key, v in state.peer_map.items()
                                                              if v in tracks}, peer_tables, k, cfg, dt_s, bounds_m, c)
    tracks, peer_map = _merge_duplicates(tracks, peer_map, cfg, dt_s, bounds_m, c)
    scans_kept = frozenset(key for key in done if key[1] >= k - SCAN_MEMORY_STEPS)
    return (TrackerState(tracks=tracks, step=k, next_id=next_id, peer_map=peer_map, scans=scans_kept,
                         counters=Counters(**c)), tuple(log.nis_own))


def estimates(state: TrackerState, confirmed_only: bool = True) -> TrackTable:
    """The tracks as a table of shareable estimates, sorted by own track id (copies); their
    ``target_ids`` are our track ids."""
    ts = [t for _, t in sorted(state.tracks.items()) if t.confirmed or not confirmed_only]
    n = len(ts)
    return TrackTable(target_ids=np.array([t.track_id for t in ts], dtype=np.int64).reshape(n),
                      steps=np.array([t.step for t in ts], dtype=np.int64).reshape(n),
                      last_detection_steps=np.array([t.last_detection_step for t in ts], dtype=np.int64).reshape(n),
                      states=np.array([t.x for t in ts], dtype=float).reshape(n, 4),
                      covariances=np.array([t.P for t in ts], dtype=float).reshape(n, 4, 4))


def targets(state: TrackerState) -> list[tuple[np.ndarray, np.ndarray]]:
    """The controller's targets: ``(x (4,), P (4, 4))`` of each confirmed track, by track id."""
    return [(t.x, t.P) for _, t in sorted(state.tracks.items()) if t.confirmed]
