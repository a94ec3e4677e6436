"""Seeded random streams derived from the run's seed.

Every consumer gets its own ``numpy.random.Generator`` keyed by the run seed and a
tuple of names (``("world", "targets")``, ``("agent", "uav_2")``), so adding a
consumer never shifts another's numbers, and a process can rebuild its stream alone.
"""

from __future__ import annotations

import zlib

import numpy as np


def _word(part: str | int) -> int:
    if isinstance(part, int):
        return part & 0xFFFFFFFF
    return zlib.crc32(part.encode("utf-8"))


def stream(seed: int, *names: str | int) -> np.random.Generator:
    """The Generator of one named consumer of a run's randomness."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), *map(_word, names)])))


def uniform_of(seed: int, *names: str | int) -> float:
    """A deterministic uniform in [0, 1) for one event, e.g. (seed, "loss", sender, receiver, step).

    Used where a decision must not depend on the order in which events are drawn
    (packet loss decided at the receiver).
    """
    word = np.random.SeedSequence([int(seed), *map(_word, names)]).generate_state(2, dtype=np.uint32)
    return float(((int(word[0]) << 32) | int(word[1])) >> 11) / float(1 << 53)
