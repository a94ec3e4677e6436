"""Downward camera of an agent (thesis 3.6, eq. 3.12), and the detector behind it.

The field of view is the axis-aligned rectangle ``|x - cx| <= hx``, ``|y - cy| <= hy``
centred below the vehicle (closed: a target on the border is seen). Every detection has
isotropic position noise of variance

    Var(r) = sigma_disc^2 + sigma_lens^2 |r - r_center|^2          (3.12)

evaluated at the target's true position. The thesis's image processing is perfect (3.6):
every target inside is detected, with its identity, and nothing else. ``[agents.camera]``
makes the detector realistic:

- ``detection_probability``: a target in view is detected with probability
  ``P_D(s) = P_c + (P_e - P_c) s``, ``s = max(|dx|/hx, |dy|/hy)`` in [0, 1] its normalised
  distance from the centre at the target's true position (``P_e =
  detection_probability_edge``, default ``P_c``);
- ``false_alarms_per_footprint``: a Poisson number of false alarms per step, uniform in the
  footprint, with the variance of eq. 3.12 at their position and target id -1;
- ``identities = false``: every detection has target id -1 and the list is sorted by
  position (x, then y), so that its order says nothing about identities.

A detection's ``index`` is its position in the list. Randomness comes only from the
Generator passed in, in this order: per target in view in increasing id two standard normals
(the noise) and, only when ``P_D(s) < 1``, one uniform (detected when below ``P_D(s)``);
then, only when the false-alarm mean is > 0, one Poisson count and its uniform positions.
So the thesis's camera draws exactly what it always drew.

:func:`sense_with_truth` is one camera; :func:`sense_team`, what the world core calls, is
every roster camera at once (numpy over senders x targets), bit for bit the same.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from common.config import CameraConfig
from common.messages import DETECTION_FRAMES, UNKNOWN_TARGET, Detection, DetectionReport, Footprint, Header


def _position(state, what: str) -> tuple[float, float]:
    s = np.asarray(state, dtype=float)
    if s.shape != (4,):
        raise ValueError(f"{what}: state must have shape (4,) [x, y, vx, vy], got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{what}: state must be finite, got {s.tolist()}")
    return float(s[0]), float(s[1])


def footprint_of(sender: str, step: int, vehicle_state, camera: CameraConfig) -> Footprint:
    """Where the camera of ``sender`` looks at ``step``: centred on the vehicle's position.

    Parameters
    ----------
    vehicle_state : array_like, shape (4,)
        ``[x, y, vx, vy]`` of the vehicle.
    """
    center = _position(vehicle_state, f"vehicle {sender!r}")
    return Footprint(sender=sender, step=int(step), center_m=center,
                     half_width_m=(float(camera.half_width_m[0]), float(camera.half_width_m[1])),
                     sigma_disc_m=float(camera.sigma_disc_m), sigma_lens=float(camera.sigma_lens))


def detection_variance(position_m, center_m, camera: CameraConfig) -> float:
    """Isotropic measurement variance (m^2) at ``position_m`` for a camera centred at ``center_m``."""
    dx = float(position_m[0]) - float(center_m[0])
    dy = float(position_m[1]) - float(center_m[1])
    # Var = sigma_disc^2 + sigma_lens^2 |r - r_center|^2 (3.12)
    return camera.sigma_disc_m ** 2 + camera.sigma_lens ** 2 * (dx * dx + dy * dy)


def in_view(position_m, center_m, camera: CameraConfig) -> bool:
    """Whether a point lies in the closed field-of-view rectangle."""
    return (abs(float(position_m[0]) - float(center_m[0])) <= camera.half_width_m[0]
            and abs(float(position_m[1]) - float(center_m[1])) <= camera.half_width_m[1])


def normalised_distance(position_m, center_m, camera: CameraConfig) -> float:
    """``max(|dx| / hx, |dy| / hy)``: 0 at the footprint's centre, 1 on its border."""
    return max(abs(float(position_m[0]) - float(center_m[0])) / camera.half_width_m[0],
               abs(float(position_m[1]) - float(center_m[1])) / camera.half_width_m[1])


def sense_with_truth(sender: str, step: int, vehicle_state, camera: CameraConfig,
                     target_states: Mapping[int, np.ndarray], rng: np.random.Generator
                     ) -> tuple[Footprint, tuple[Detection, ...], tuple[int, ...]]:
    """One camera measurement: the footprint, the detections and what each one truly is.

    Parameters
    ----------
    vehicle_state : array_like, shape (4,)
    target_states : mapping target id -> ndarray, shape (4,)
        True states of the targets present.
    rng : numpy.random.Generator
        The camera's stream (draws in the order of the module docstring).

    Returns
    -------
    (Footprint, tuple of Detection, tuple of int)
        The detections in index order (by target id then false alarms; without identities
        sorted by position) and, for each, the true target id or -1 for a false alarm.
    """
    fp = footprint_of(sender, step, vehicle_state, camera)
    found: list[tuple[float, float, float, int]] = []  # x, y, variance, true target id
    for tid in sorted(target_states):
        pos = _position(target_states[tid], f"target {tid!r}")
        if not in_view(pos, fp.center_m, camera):
            continue
        var = detection_variance(pos, fp.center_m, camera)
        # z = r + v, v ~ N(0, Var I2)
        noise = rng.standard_normal(2) * math.sqrt(var)
        p_detect = float(camera.detection_probability_at(normalised_distance(pos, fp.center_m, camera)))
        if p_detect < 1.0 and not rng.random() < p_detect:
            continue
        found.append((pos[0] + float(noise[0]), pos[1] + float(noise[1]), var, int(tid)))
    found += _false_alarms(fp, camera, rng)
    return fp, *_detections(sender, step, camera, found)


def _false_alarms(fp: Footprint, camera: CameraConfig, rng: np.random.Generator
                  ) -> list[tuple[float, float, float, int]]:
    """This step's false alarms in the footprint (x, y, variance, -1); none drawn when the
    camera has none."""
    if camera.false_alarms_per_footprint <= 0.0:
        return []
    (cx, cy), (hx, hy) = fp.center_m, fp.half_width_m
    n = int(rng.poisson(camera.false_alarms_per_footprint))
    xs = rng.uniform(cx - hx, cx + hx, n)
    ys = rng.uniform(cy - hy, cy + hy, n)
    return [(x, y, detection_variance((x, y), fp.center_m, camera), UNKNOWN_TARGET)
            for x, y in zip(xs.tolist(), ys.tolist())]


def _detections(sender: str, step: int, camera: CameraConfig, found: list[tuple[float, float, float, int]]
                ) -> tuple[tuple[Detection, ...], tuple[int, ...]]:
    """The Detections of ``found`` (x, y, variance, true id: the targets in increasing id,
    then the false alarms) in index order, and what each one truly is."""
    if not found:
        return (), ()
    if not camera.identities:
        found.sort(key=lambda d: (d[0], d[1]))
    detections = tuple(
        Detection(sender=sender, step=int(step), target_id=tid if camera.identities else UNKNOWN_TARGET,
                  position_m=(x, y), variance_m2=var, index=i)
        for i, (x, y, var, tid) in enumerate(found))
    return detections, tuple(d[3] for d in found)


def sense_team(senders: Sequence[str], step: int, vehicle_states: Mapping[str, np.ndarray],
               camera: CameraConfig, target_states: Mapping[int, np.ndarray],
               rngs: Mapping[str, np.random.Generator]
               ) -> dict[str, tuple[Footprint, tuple[Detection, ...], tuple[int, ...]]]:
    """:func:`sense_with_truth` of every sender, bit for bit, with the fields of view,
    variances, detection probabilities and noisy positions computed for all senders x
    targets at once.

    Each sender's Generator gives exactly the draws of :func:`sense_with_truth`, in its
    order (its targets, then its false alarms, before the next sender's); when none of the
    targets a sender sees has ``P_D(s) < 1``, their noise is one draw of shape ``(m, 2)``:
    the same numbers as ``m`` draws of two.

    Parameters
    ----------
    senders : sequence of str
    vehicle_states : mapping sender -> ndarray, shape (4,)
    target_states : mapping target id -> ndarray, shape (4,)
        True states of the targets present.
    rngs : mapping sender -> Generator

    Returns
    -------
    dict sender -> (Footprint, tuple of Detection, tuple of int), in the order of ``senders``
    """
    tids = sorted(target_states)
    vehicles = _finite_rows([vehicle_states[a] for a in senders])
    targets = _finite_rows([target_states[t] for t in tids])
    if vehicles is None or targets is None:
        # a bad state: the one-camera function raises the error that names it
        return {a: sense_with_truth(a, step, vehicle_states[a], camera, target_states, rngs[a]) for a in senders}
    hx, hy = camera.half_width_m
    tx, ty, vx, vy = targets[:, 0].copy(), targets[:, 1].copy(), vehicles[:, 0].copy(), vehicles[:, 1].copy()
    # in view: |r - r_center| <= half width on both axes, senders (rows) x targets (columns)
    seen = (np.abs(tx[None, :] - vx[:, None]) <= hx) & (np.abs(ty[None, :] - vy[:, None]) <= hy)
    # the hits, sender by sender, each sender's in increasing target id
    rows, cols = np.divmod(np.flatnonzero(seen), len(tids))
    dx, dy = tx[cols] - vx[rows], ty[cols] - vy[rows]
    # Var = sigma_disc^2 + sigma_lens^2 |r - r_center|^2 (3.12)
    var = camera.sigma_disc_m ** 2 + camera.sigma_lens ** 2 * (dx * dx + dy * dy)
    p_detect = np.broadcast_to(camera.detection_probability_at(np.maximum(np.abs(dx) / hx, np.abs(dy) / hy)),
                               var.shape)
    unsure = p_detect < 1.0
    ends = np.cumsum(np.bincount(rows, minlength=len(senders))).tolist()
    draw_one_by_one = (np.bincount(rows[unsure], minlength=len(senders)) > 0).tolist()
    half_width = (float(hx), float(hy))
    centers = vehicles[:, :2].tolist()
    noise = np.empty((len(rows), 2))
    kept = np.ones(len(rows), dtype=bool)
    footprints, false_alarms = [], []
    start = 0
    for i, a in enumerate(senders):
        rng, stop = rngs[a], ends[i]
        fp = Footprint(sender=a, step=int(step), center_m=(centers[i][0], centers[i][1]), half_width_m=half_width,
                       sigma_disc_m=float(camera.sigma_disc_m), sigma_lens=float(camera.sigma_lens))
        if not draw_one_by_one[i]:
            if stop > start:
                rng.standard_normal(out=noise[start:stop])
        else:
            for j in range(start, stop):
                noise[j] = rng.standard_normal(2)
                p = float(p_detect[j])
                if p < 1.0 and not rng.random() < p:
                    kept[j] = False
        footprints.append(fp)
        false_alarms.append(_false_alarms(fp, camera, rng))
        start = stop
    # z = r + v, v ~ N(0, Var I2)
    sd = np.sqrt(var)
    zx = (tx[cols] + noise[:, 0] * sd).tolist()
    zy = (ty[cols] + noise[:, 1] * sd).tolist()
    var_l, hit_ids, kept_l = var.tolist(), [tids[c] for c in cols.tolist()], kept.tolist()
    out = {}
    start = 0
    for i, a in enumerate(senders):
        stop = ends[i]
        found = [(zx[j], zy[j], var_l[j], hit_ids[j]) for j in range(start, stop) if kept_l[j]]
        out[a] = (footprints[i], *_detections(a, step, camera, found + false_alarms[i]))
        start = stop
    return out


def _finite_rows(states: list) -> np.ndarray | None:
    """The states as one float array of shape (m, 4), or None if one is not 4 finite numbers."""
    if not states:
        return np.zeros((0, 4))
    try:
        arr = np.array(states, dtype=float)
    except (TypeError, ValueError):
        return None
    return arr if arr.shape == (len(states), 4) and np.isfinite(arr).all() else None


def sense(sender: str, step: int, vehicle_state, camera: CameraConfig,
          target_states: Mapping[int, np.ndarray], rng: np.random.Generator
          ) -> tuple[Footprint, tuple[Detection, ...]]:
    """:func:`sense_with_truth` without the truth: the footprint and the detections."""
    fp, detections, _ = sense_with_truth(sender, step, vehicle_state, camera, target_states, rng)
    return fp, detections


def detection_report(sender: str, frame_step: int, t_s: float, footprint: Footprint,
                     detections: tuple[Detection, ...], frame: str = "map") -> DetectionReport:
    """The :class:`~common.messages.DetectionReport` an onboard detector sends for these
    detections: ``frame = "map"`` the positions as they are, ``"camera"`` their offsets from
    the footprint's centre (scenario axes)."""
    if frame not in DETECTION_FRAMES:
        raise ValueError(f"frame {frame!r}: must be one of {', '.join(DETECTION_FRAMES)}")
    m = len(detections)
    positions = np.array([d.position_m for d in detections], dtype=np.float64).reshape(m, 2)
    if frame == "camera":
        positions = positions - np.asarray(footprint.center_m, dtype=np.float64)
    return DetectionReport(header=Header(sender, int(frame_step), float(t_s)), frame=frame, positions_m=positions,
                           variances_m2=np.array([d.variance_m2 for d in detections], dtype=np.float64),
                           target_ids=np.array([d.target_id for d in detections], dtype=np.int64))
