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
"""

from __future__ import annotations

import math
from typing import Mapping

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
    if camera.false_alarms_per_footprint > 0.0:
        (cx, cy), (hx, hy) = fp.center_m, fp.half_width_m
        n = int(rng.poisson(camera.false_alarms_per_footprint))
        xs = rng.uniform(cx - hx, cx + hx, n)
        ys = rng.uniform(cy - hy, cy + hy, n)
        for x, y in zip(xs.tolist(), ys.tolist()):
            found.append((x, y, detection_variance((x, y), fp.center_m, camera), UNKNOWN_TARGET))
    if not camera.identities:
        found.sort(key=lambda d: (d[0], d[1]))
    detections = tuple(
        Detection(sender=sender, step=int(step), target_id=tid if camera.identities else UNKNOWN_TARGET,
                  position_m=(x, y), variance_m2=var, index=i)
        for i, (x, y, var, tid) in enumerate(found))
    return fp, detections, tuple(d[3] for d in found)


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
