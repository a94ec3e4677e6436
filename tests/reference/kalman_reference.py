"""The filters' measurement update one detection at a time (the reference of
``agent.tracking.kalman.update``, which applies the detections of a step in rounds, batched
over targets, bit for bit this). The bookkeeping around the update (predicting the bank,
the applied keys, the NIS monitor) is kalman's own, so that only the batching is compared."""

from dataclasses import replace

import numpy as np

from agent.tracking.kalman import (KEY_MEMORY_STEPS, _imm_took, _kf_update, _monitor, _predict_tracks, _took,
                                   new_track)


def update_naive(bank, detections, cfg, dt_s: float,
                 bounds_m: tuple[float, float, float, float] | None = None):
    """``update`` with the detections one at a time through ``_kf_update`` (IMM tracks
    ``_imm_took``), then the same NIS monitor."""
    if not detections:
        return replace(bank, nis=()) if bank.nis else bank
    checked = sorted(((d.step, d.sender, d.target_id, d.key, np.array(d.position_m, dtype=float),
                       float(d.variance_m2), d) for d in detections), key=lambda c: c[:3])
    tracks = dict(bank.tracks)
    step, dup, oos = bank.step, bank.duplicates, bank.out_of_sequence
    nis: list[float] = []
    touched: set = set()
    for d_step, _, tid, key, z, var, d in checked:
        if d_step > step:
            step = d_step
            tracks = _predict_tracks(tracks, step, cfg, dt_s, bounds_m)
        t = tracks.get(tid)
        if t is None:
            tracks[tid] = _predict_tracks({tid: new_track(d, cfg)}, step, cfg, dt_s, bounds_m)[tid]
            continue
        if key in t.applied:
            dup += 1
            continue
        if d_step < t.step:
            oos += 1
            continue
        if t.modes is None:
            # eq. 3.18-3.22 with R = variance I2 (3.12)
            x, p, e = _kf_update(t.x, t.P, z, var)
            p, modes = 0.5 * (p + p.T), None
        else:
            x, p, e, modes = _imm_took(t, d)
        nis.append(e)
        touched.add(tid)
        lo = t.step - KEY_MEMORY_STEPS
        applied = frozenset([k for k in t.applied if k[1] >= lo] + [key])
        tracks[tid] = _took(t, x, p, modes, d, applied, e, cfg)
    tracks, reinit, deleted = _monitor(tracks, touched, step, cfg, dt_s, bounds_m)
    return replace(bank, tracks=tracks, step=step, duplicates=dup, out_of_sequence=oos, nis=tuple(nis),
                   reinitialised=bank.reinitialised + reinit, nis_deleted=bank.nis_deleted + len(deleted),
                   deleted_at={**bank.deleted_at, **deleted} if deleted else bank.deleted_at)


def inv2(s: np.ndarray) -> np.ndarray:
    """The closed-form inverse of a 2x2 matrix, ``[[d, -b], [-c, a]] / (a d - b c)`` (the
    ``inv`` hook a filterpy ``KalmanFilter`` is given to compute the filters' update bit for bit)."""
    (a, b), (c, d) = np.asarray(s, dtype=float).tolist()
    return np.array([[d, -b], [-c, a]]) / (a * d - b * c)
