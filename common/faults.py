"""Link fault model, applied in the RECEIVER's path (Zenoh itself has no loss injection).

Pure and deterministic: whether the message of ``sender`` for ``step`` reaches ``receiver``
is decided by one uniform ``u = rng.uniform_of(seed, "loss", sender, receiver, step)``; the
message is dropped when ``u < loss``. The decision does not depend on arrival order, on
threads, or on what else was received, so a seed gives the same losses in every run.

Per-link overrides are keyed ``"sender>receiver"`` where either side may be ``*``. The most
specific matching pattern wins: ``"a>b"``, then ``"a>*"``, then ``"*>b"``, then ``"*>*"``,
then the default ``loss``. An agent's own messages are never dropped (``sender == receiver``).

Bursts, delay, range limits and partitions are later additions: new fields with defaults
that leave today's decisions unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

from common.keys import is_valid_id
from common.messages import FaultChange
from common.rng import uniform_of

WILDCARD = "*"


def parse_link(pattern: object) -> tuple[str, str]:
    """``"sender>receiver"`` -> ``(sender, receiver)``; each side an id or ``*``.

    Raises ValueError naming the pattern when it is not of that form.
    """
    if not isinstance(pattern, str) or pattern.count(">") != 1:
        raise ValueError(f"invalid link pattern {pattern!r}: expected 'sender>receiver' "
                         "with ids or '*' on either side")
    sender, receiver = pattern.split(">")
    for side in (sender, receiver):
        if side != WILDCARD and not is_valid_id(side):
            raise ValueError(f"invalid link pattern {pattern!r}: {side!r} is neither an agent id "
                             "([A-Za-z0-9_.-]+) nor '*'")
    return sender, receiver


def check_probability(value: object, what: str) -> float:
    """``value`` as a float in [0, 1]; ValueError naming ``what`` and the value otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what} must be a number in [0, 1] (got {value!r})")
    p = float(value)
    if not (math.isfinite(p) and 0.0 <= p <= 1.0):
        raise ValueError(f"{what} must be in [0, 1] (got {value!r})")
    return p


@dataclass(frozen=True)
class LinkFaults:
    """The loss model of one receiver's incoming links.

    Attributes
    ----------
    loss : float
        Default loss probability in [0, 1] of every link.
    links : dict ``"sender>receiver"`` -> float
        Per-link loss overrides; ``*`` on either side matches any agent.
    """

    loss: float = 0.0
    links: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "loss", check_probability(self.loss, "loss"))
        if not isinstance(self.links, Mapping):
            raise ValueError(f"links must be a mapping 'sender>receiver' -> loss (got {self.links!r})")
        checked: dict[str, float] = {}
        for pattern, p in self.links.items():
            parse_link(pattern)
            checked[pattern] = check_probability(p, f"loss of link {pattern!r}")
        object.__setattr__(self, "links", checked)


def loss_of(faults: LinkFaults, sender: str, receiver: str) -> float:
    """The loss probability of the link ``sender -> receiver`` (most specific pattern wins)."""
    if sender == receiver:
        return 0.0
    links = faults.links
    for pattern in (f"{sender}>{receiver}", f"{sender}>*", f"*>{receiver}", "*>*"):
        if pattern in links:
            return links[pattern]
    return faults.loss


def delivered(faults: LinkFaults, seed: int, sender: str, receiver: str, step: int) -> bool:
    """Whether ``sender``'s message of ``step`` reaches ``receiver``.

    Dropped when ``uniform_of(seed, "loss", sender, receiver, step) < loss``; so loss 0 delivers
    everything and loss 1 nothing.
    """
    p = loss_of(faults, sender, receiver)
    if p <= 0.0:
        return True
    if p >= 1.0:
        return False
    return not uniform_of(seed, "loss", sender, receiver, int(step)) < p


def apply_change(faults: LinkFaults, change: FaultChange) -> LinkFaults:
    """The fault model after ``change``: a given ``loss`` replaces the default, ``links``
    entries are merged over the existing overrides (same pattern: the new value wins)."""
    loss = faults.loss if change.loss is None else change.loss
    links = {**faults.links, **dict(change.links)}
    return LinkFaults(loss=loss, links=links)
