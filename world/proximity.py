"""The agents' proximity sense (``[agents.proximity]``): ADS-B In, FLARM, a short-range radar.

At a step that is a multiple of ``update_every_steps`` every roster agent gets a
:class:`~common.messages.ProximityReport` of each other vehicle in the world (roster or
coasting) within ``range_m`` of it (true distance, closed), in increasing vehicle id: its
true position and velocity plus independent Gaussian noise of ``position_sigma_m`` and
``velocity_sigma_mps`` per coordinate, the report lost with ``drop_probability``.

Randomness: only the receiving agent's Generator (``("world", "proximity", agent)``, a stream
of its own, so runs without proximity draw what they always drew), per vehicle in range four
standard normals (position x, y, velocity x, y) and, only when ``drop_probability > 0``, one
uniform (lost when below it). Pure: states and Generators in, reports out.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from common.config import ProximityConfig
from common.messages import ProximityReport


def is_due(config: ProximityConfig, step: int) -> bool:
    """Whether the sense reports at ``step``."""
    return config.enabled and step % config.update_every_steps == 0


def sense_proximity(receivers: Sequence[str], step: int, vehicle_states: Mapping[str, np.ndarray],
                    config: ProximityConfig, rngs: Mapping[str, np.random.Generator]
                    ) -> dict[str, tuple[ProximityReport, ...]]:
    """Each receiver's reports of ``step`` (empty when the sense is off or not due).

    Parameters
    ----------
    receivers : sequence of str
        The roster (each gets its reports; only their Generators are drawn from).
    vehicle_states : mapping id -> ndarray, shape (4,)
        Every vehicle's true state ``[x, y, vx, vy]``.
    rngs : mapping id -> Generator
        ``world.core.WorldStreams.proximity``.
    """
    if not is_due(config, step):
        return {a: () for a in receivers}
    ids = sorted(vehicle_states)
    states = np.array([vehicle_states[i] for i in ids], dtype=float).reshape(len(ids), 4)
    sigma = np.array([config.position_sigma_m] * 2 + [config.velocity_sigma_mps] * 2)
    out = {}
    for a in receivers:
        me = states[ids.index(a)]
        near = np.hypot(states[:, 0] - me[0], states[:, 1] - me[1]) <= config.range_m
        reports = []
        rng = rngs[a]
        for j in np.flatnonzero(near).tolist():
            if ids[j] == a:
                continue
            x = states[j] + rng.standard_normal(4) * sigma
            if config.drop_probability > 0.0 and rng.random() < config.drop_probability:
                continue
            reports.append(ProximityReport(vehicle=ids[j], step=int(step), position_m=(float(x[0]), float(x[1])),
                                           velocity_mps=(float(x[2]), float(x[3]))))
        out[a] = tuple(reports)
    return out
