"""Downward camera of an agent (thesis 3.6, eq. 3.12).

The field of view is the axis-aligned rectangle ``|x - cx| <= hx``, ``|y - cy| <= hy``
centred below the vehicle (closed: a target on the border is seen). Image processing is
perfect (thesis 3.6): every target inside is detected, with isotropic position noise of
variance

    Var(r) = sigma_disc^2 + sigma_lens^2 |r - r_center|^2          (3.12)

evaluated at the target's true position. Randomness comes only from the Generator passed in.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from common.config import CameraConfig
from common.messages import Detection, Footprint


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


def sense(sender: str, step: int, vehicle_state, camera: CameraConfig,
          target_states: Mapping[int, np.ndarray], rng: np.random.Generator
          ) -> tuple[Footprint, tuple[Detection, ...]]:
    """One camera measurement: the footprint and a detection of every target in view.

    Targets are visited in increasing id, and only those in view draw noise (two standard
    normals each), so the same Generator state and inputs give the same detections.

    Parameters
    ----------
    vehicle_state : array_like, shape (4,)
    target_states : mapping target id -> ndarray, shape (4,)
        True target states.
    rng : numpy.random.Generator

    Returns
    -------
    (Footprint, tuple of Detection sorted by target id)
    """
    fp = footprint_of(sender, step, vehicle_state, camera)
    detections = []
    for tid in sorted(target_states):
        pos = _position(target_states[tid], f"target {tid!r}")
        if not in_view(pos, fp.center_m, camera):
            continue
        var = detection_variance(pos, fp.center_m, camera)
        # z = r + v, v ~ N(0, Var I2)
        noise = rng.standard_normal(2) * math.sqrt(var)
        detections.append(Detection(sender=sender, step=int(step), target_id=int(tid),
                                    position_m=(pos[0] + float(noise[0]), pos[1] + float(noise[1])),
                                    variance_m2=var))
    return fp, tuple(detections)
