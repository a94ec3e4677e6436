"""Link fault models, applied in the RECEIVER's path (Zenoh itself has no loss injection).

Every decision is a pure function of ``(seed, sender, receiver, step)`` and what the model
needs (the positions the two agents shared, the payload's size), drawn with
``common.rng.uniform_of`` under its own name, so it does not depend on arrival order,
threads or on what else was received: a seed gives the same decisions in every run, and a
replay equals the live run. ``step`` is always the step of the SHARE (the sender's step).
An agent's own messages are never dropped (``sender == receiver``).

The models (all but Bernoulli off by default; with them off every decision is today's)
------------------------------------------------------------------------------------
- Bernoulli loss (``loss``, ``links``): dropped when ``uniform_of(seed, "loss", s, r, step) <
  loss`` -- exactly the draws recordings and tests have always used.
- Gilbert-Elliott (two-state Markov dropout, Zhou et al., J. Commun. 7(6), 2012): per
  directed link a chain good/bad. Its state at step 0 is bad when ``uniform_of(seed, "ge",
  s, r, 0) < pi_bad = p_gb / (p_gb + p_bg)`` (the chain starts stationary); at step j > 0 it
  moves with ``u = uniform_of(seed, "ge", s, r, j)``: good -> bad when ``u < p_gb``, bad ->
  good when ``u < p_bg``. In a state the share is lost with ``loss_good`` / ``loss_bad``
  (``uniform_of(seed, "ge-loss", s, r, j)``; no draw at 0 or 1). The state at (link, j) is
  thus a pure function of the seed and the parameters applied at each step; the receive
  rules memoise it so that a step costs O(1) (:func:`burst_state`). Parameters changed
  mid-run (``[[comm.changes]]``, ``swarmtrack inject``) apply to the transitions from the
  change's step on; the chain carries on from its state (every receiver changes at the
  same step, so all stay equal). A chain left alone for a while (the model off on that
  link, the peer out of the roster) catches up from its last state with the parameters it
  has then; one never computed (switched on mid-run, a restarted receiver) is iterated from
  step 0 with them.
  :func:`burst_params` turns a mean loss L and a mean burst length b (steps) into the four
  probabilities of the Gilbert model: ``p_bg = 1 / b``, ``p_gb = L / (b (1 - L))``,
  ``loss_good = 0``, ``loss_bad = 1`` (needs ``L <= b / (1 + b)``; ``b = 1 / (1 - L)`` is
  independent loss).
- Range: reception probability ``1 / (1 + exp((d - d50) / w))`` and none beyond the cut-off,
  ``d`` the distance between the receiver's own position at the share's step (its Sense of
  that step) and the position in the share; drawn with ``uniform_of(seed, "range", s, r,
  step)``. ``d50_m = 0``: off; ``width_m = 0``: a step at ``d50``; ``cutoff_m = 0``: none.
- Partitions: groups of agents from ``from_step`` to ``to_step`` (shares of steps
  ``from_step <= step < to_step``): a link between two groups delivers nothing. Agents in
  no group form one more group.
- Bandwidth: a byte budget per directed link per step (``bytes_per_step``; 0: none). An
  agent sends one share per step, so a share whose encoded payload is larger than the
  budget is dropped whole (nothing is cut from it: a partial share would hand the core a
  footprint without its detections, or the reverse).
- Delay (of a delivered share): ``steps + floor(u * (jitter_steps + 1))`` steps with ``u =
  uniform_of(seed, "delay", s, r, step)`` (no draw without jitter). In lockstep a share of
  step k, normally used at step k + 1, is used at step k + 1 + d (the core's late-share
  path). In realtime the rules hold a share ``d`` of the receiver's steps and at least
  ``wall_s`` seconds after it arrived (the node's monotonic clock; lockstep ignores
  ``wall_s``: its time is the step).

A share is delivered when no model drops it; the order of the tests (partition, Bernoulli,
Gilbert-Elliott, range, bandwidth) does not change the outcome, as each draws its own
uniform.

Parameters per link
-------------------
Per-link Bernoulli overrides are keyed ``"sender>receiver"`` where either side may be
``*``; the most specific matching pattern wins: ``"a>b"``, then ``"a>*"``, then ``"*>b"``,
then ``"*>*"``, then the default ``loss``. The other models' parameters
(:class:`LinkParams`) have per-link overrides keyed the same way (``link_params``: pattern
-> some fields), resolved field by field with the same order of specificity.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Mapping

from common.keys import is_valid_id
from common.messages import FaultChange
from common.rng import uniform_of

WILDCARD = "*"
MAX_DELAY_STEPS = 60  # steps + jitter_steps: a delayed share is held at most this long


class ModelError(ValueError):
    """A bad link-model parameter; ``field`` names it (``"burst.mean_loss"``)."""

    def __init__(self, field_name: str, problem: str, value: object = None):
        self.field, self.problem = field_name, problem
        super().__init__(f"{field_name}: {problem}" + ("" if value is None else f" (got {value!r})"))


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


def _patterns(sender: str, receiver: str) -> tuple[str, ...]:
    """Link patterns matching ``sender -> receiver``, most specific first."""
    return (f"{sender}>{receiver}", f"{sender}>*", f"*>{receiver}", "*>*")


# --------------------------------------------------------------------------- the parameters


@dataclass(frozen=True)
class LinkParams:
    """The parameters of the link models beyond Bernoulli loss, of one directed link.

    Named ``<model>_<field>`` after the scenario's ``[comm.<model>]`` tables; the defaults
    switch every model off.
    """

    burst_p_gb: float = 0.0          # Gilbert-Elliott: P(good -> bad) per step
    burst_p_bg: float = 1.0          # P(bad -> good) per step
    burst_loss_good: float = 0.0     # loss probability in the good state
    burst_loss_bad: float = 1.0      # loss probability in the bad state
    delay_steps: int = 0             # fixed delay of a delivered share
    delay_jitter_steps: int = 0      # plus a uniform integer in [0, jitter_steps]
    delay_wall_s: float = 0.0        # realtime: held at least this long after arrival
    range_d50_m: float = 0.0         # distance of 50 % reception (0: range model off)
    range_width_m: float = 0.0       # width w of the logistic fall-off
    range_cutoff_m: float = 0.0      # nothing beyond this distance (0: no cut-off)
    bandwidth_bytes_per_step: int = 0  # byte budget per link and step (0: none)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, check_param(f.name, getattr(self, f.name)))
        if self.delay_steps + self.delay_jitter_steps > MAX_DELAY_STEPS:
            raise ModelError("delay", f"steps + jitter_steps must be <= {MAX_DELAY_STEPS}",
                             self.delay_steps + self.delay_jitter_steps)

    @property
    def burst_on(self) -> bool:
        return self.burst_p_gb > 0.0 or self.burst_loss_good > 0.0

    @property
    def delayed(self) -> bool:
        return self.delay_steps > 0 or self.delay_jitter_steps > 0 or self.delay_wall_s > 0.0


PARAM_NAMES = tuple(f.name for f in dataclasses.fields(LinkParams))
_INT_PARAMS = {"delay_steps", "delay_jitter_steps", "bandwidth_bytes_per_step"}
_PROB_PARAMS = {"burst_p_gb", "burst_p_bg", "burst_loss_good", "burst_loss_bad"}

# the scenario's / command line's model tables and their fields (flat name: model_field)
MODELS: dict[str, tuple[str, ...]] = {
    "burst": ("mean_loss", "burst_steps", "p_gb", "p_bg", "loss_good", "loss_bad"),
    "delay": ("steps", "jitter_steps", "wall_s"),
    "range": ("d50_m", "width_m", "cutoff_m"),
    "bandwidth": ("bytes_per_step",),
}


def check_param(name: str, value: object) -> float | int:
    """One :class:`LinkParams` field checked (ModelError naming it and the value otherwise):
    probabilities in [0, 1], step and byte counts integers >= 0, the rest finite >= 0."""
    if name not in PARAM_NAMES:
        raise ModelError(name, f"is not a link-model parameter (known: {', '.join(PARAM_NAMES)})")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ModelError(name, "must be a finite number", value)
    if name in _PROB_PARAMS:
        if not 0.0 <= value <= 1.0:
            raise ModelError(name, "must be in [0, 1]", value)
        return float(value)
    if value < 0:
        raise ModelError(name, "must be >= 0", value)
    if name in _INT_PARAMS:
        if value != int(value) or value >= 2 ** 62:
            raise ModelError(name, "must be an integer", value)
        return int(value)
    return float(value)


def check_params(values: Mapping[str, object]) -> dict[str, float | int]:
    """Some :class:`LinkParams` fields checked one by one (:func:`check_param`)."""
    return {name: check_param(name, v) for name, v in values.items()}


def burst_params(mean_loss: float, burst_steps: float) -> dict[str, float]:
    """The Gilbert model (loss only in the bad state) of mean loss L and mean burst b steps.

    ``p_bg = 1 / b`` (the bad state's sojourn, a burst, is geometric of mean b), and
    ``pi_bad = p_gb / (p_gb + p_bg) = L`` gives ``p_gb = L p_bg / (1 - L)``.
    """
    if not (isinstance(mean_loss, (int, float)) and 0.0 <= mean_loss < 1.0):
        raise ModelError("burst.mean_loss", "must be in [0, 1)", mean_loss)
    if not (isinstance(burst_steps, (int, float)) and math.isfinite(burst_steps) and burst_steps >= 1.0):
        raise ModelError("burst.burst_steps", "must be >= 1 (a burst lasts at least one step)", burst_steps)
    # p_bg = 1 / b
    p_bg = 1.0 / burst_steps
    # p_gb = L p_bg / (1 - L)
    p_gb = mean_loss * p_bg / (1.0 - mean_loss)
    if p_gb > 1.0:
        raise ModelError("burst.mean_loss", f"is more than bursts of {burst_steps:g} steps can give "
                         f"(at most burst_steps / (1 + burst_steps) = {burst_steps / (1 + burst_steps):.4g})",
                         mean_loss)
    return {"burst_p_gb": p_gb, "burst_p_bg": p_bg, "burst_loss_good": 0.0, "burst_loss_bad": 1.0}


def model_params(model: str, given: Mapping[str, object]) -> dict[str, float | int]:
    """The :class:`LinkParams` fields of one model table (``"burst"``, ``"delay"``,
    ``"range"``, ``"bandwidth"``): the fields ``given``, the others at their defaults (a
    table states a link's whole model). ModelError names ``model.field`` and the value.

    ``burst`` takes ``mean_loss`` with ``burst_steps`` (:func:`burst_params`), or some of the
    four probabilities ``p_gb``, ``p_bg``, ``loss_good``, ``loss_bad``, not both.
    """
    if model not in MODELS:
        raise ModelError(model, f"is not a link model (known: {', '.join(MODELS)})")
    for name in given:
        if name not in MODELS[model]:
            raise ModelError(f"{model}.{name}", f"is not a field of the {model} model "
                             f"(known: {', '.join(MODELS[model])})", given[name])
    defaults = LinkParams()
    out = {f"{model}_{name}": getattr(defaults, f"{model}_{name}") for name in MODELS[model]
           if f"{model}_{name}" in PARAM_NAMES}
    if model == "burst" and ("mean_loss" in given or "burst_steps" in given):
        four = sorted(set(given) - {"mean_loss", "burst_steps"})
        if four:
            raise ModelError(f"burst.{four[0]}", "give mean_loss and burst_steps or the four probabilities, "
                             "not both", given[four[0]])
        if "mean_loss" not in given or "burst_steps" not in given:
            missing = "burst_steps" if "mean_loss" in given else "mean_loss"
            raise ModelError(f"burst.{missing}", "is needed with "
                             + ("mean_loss" if missing == "burst_steps" else "burst_steps"))
        return burst_params(given["mean_loss"], given["burst_steps"])
    for name, v in given.items():
        try:
            out[f"{model}_{name}"] = check_param(f"{model}_{name}", v)
        except ModelError as exc:
            raise ModelError(f"{model}.{name}", exc.problem, v) from None
    total = out.get("delay_steps", 0) + out.get("delay_jitter_steps", 0)
    if total > MAX_DELAY_STEPS:
        raise ModelError("delay.jitter_steps" if given.get("jitter_steps") else "delay.steps",
                         f"steps + jitter_steps = {total} must be <= {MAX_DELAY_STEPS}")
    return out


@dataclass(frozen=True)
class Partition:
    """Groups of agents that cannot hear each other, for the shares of steps
    ``from_step <= step < to_step`` (``to_step`` None: until healed). Agents in no group
    form one more group."""

    groups: tuple[tuple[str, ...], ...]
    from_step: int
    to_step: int | None = None

    def __post_init__(self) -> None:
        groups = tuple(tuple(str(a) for a in g) for g in self.groups)
        seen: set[str] = set()
        for g in groups:
            for a in g:
                if not is_valid_id(a):
                    raise ModelError("partition", f"{a!r} is not an agent id", list(map(list, groups)))
                if a in seen:
                    raise ModelError("partition", f"{a!r} is in two groups", list(map(list, groups)))
                seen.add(a)
        object.__setattr__(self, "groups", groups)
        if self.to_step is not None and self.to_step < self.from_step:
            raise ModelError("partition.to_step", f"must be >= from_step ({self.from_step})", self.to_step)

    def active(self, step: int) -> bool:
        return self.from_step <= step and (self.to_step is None or step < self.to_step)

    def group_of(self, agent: str) -> int:
        """Index of ``agent``'s group; -1: in none (the rest)."""
        for i, g in enumerate(self.groups):
            if agent in g:
                return i
        return -1


@dataclass(frozen=True)
class LinkFaults:
    """The fault model of one receiver's incoming links.

    Attributes
    ----------
    loss : float
        Default Bernoulli loss probability in [0, 1] of every link.
    links : dict ``"sender>receiver"`` -> float
        Per-link loss overrides; ``*`` on either side matches any agent.
    params : LinkParams
        The other models' parameters of every link.
    link_params : dict ``"sender>receiver"`` -> dict name -> value
        Per-link overrides of some :class:`LinkParams` fields.
    partitions : tuple of Partition
    """

    loss: float = 0.0
    links: Mapping[str, float] = field(default_factory=dict)
    params: LinkParams = LinkParams()
    link_params: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    partitions: tuple[Partition, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "loss", check_probability(self.loss, "loss"))
        if not isinstance(self.links, Mapping):
            raise ValueError(f"links must be a mapping 'sender>receiver' -> loss (got {self.links!r})")
        checked: dict[str, float] = {}
        for pattern, p in self.links.items():
            parse_link(pattern)
            checked[pattern] = check_probability(p, f"loss of link {pattern!r}")
        object.__setattr__(self, "links", checked)
        per: dict[str, dict] = {}
        for pattern, values in self.link_params.items():
            parse_link(pattern)
            per[pattern] = check_params(values)
            dataclasses.replace(self.params, **per[pattern])  # the combination must hold too
        object.__setattr__(self, "link_params", per)
        object.__setattr__(self, "partitions", tuple(self.partitions))


def loss_of(faults: LinkFaults, sender: str, receiver: str) -> float:
    """The loss probability of the link ``sender -> receiver`` (most specific pattern wins)."""
    if sender == receiver:
        return 0.0
    links = faults.links
    for pattern in _patterns(sender, receiver):
        if pattern in links:
            return links[pattern]
    return faults.loss


def delivered(faults: LinkFaults, seed: int, sender: str, receiver: str, step: int) -> bool:
    """Whether Bernoulli loss lets ``sender``'s message of ``step`` reach ``receiver``.

    Dropped when ``uniform_of(seed, "loss", sender, receiver, step) < loss``; so loss 0 delivers
    everything and loss 1 nothing.
    """
    p = loss_of(faults, sender, receiver)
    if p <= 0.0:
        return True
    if p >= 1.0:
        return False
    return not uniform_of(seed, "loss", sender, receiver, int(step)) < p


def params_of(faults: LinkFaults, sender: str, receiver: str) -> LinkParams:
    """The :class:`LinkParams` of ``sender -> receiver``: each field from the most specific
    pattern of ``link_params`` that sets it, else ``params``."""
    if not faults.link_params:
        return faults.params
    merged: dict[str, float] = {}
    for pattern in reversed(_patterns(sender, receiver)):
        merged.update(faults.link_params.get(pattern, {}))
    return dataclasses.replace(faults.params, **merged) if merged else faults.params


def partitioned(faults: LinkFaults, sender: str, receiver: str, step: int) -> bool:
    """Whether a partition in effect at ``step`` puts the two in different groups."""
    return sender != receiver and any(p.active(step) and p.group_of(sender) != p.group_of(receiver)
                                      for p in faults.partitions)


# --------------------------------------------------------------------------- Gilbert-Elliott


def burst_stationary_bad(p: LinkParams) -> float:
    """pi_bad = p_gb / (p_gb + p_bg): the chain's stationary share of bad steps."""
    s = p.burst_p_gb + p.burst_p_bg
    return 0.0 if s <= 0.0 else p.burst_p_gb / s


def burst_state(seed: int, sender: str, receiver: str, step: int, p: LinkParams,
                memo: tuple[int, bool] | None = None) -> bool:
    """Whether the link's chain is bad at ``step`` (module docstring), continuing from
    ``memo = (step m, bad at m)`` when ``m <= step``, else from step 0."""
    if memo is None or memo[0] > step:
        m, bad = 0, uniform_of(seed, "ge", sender, receiver, 0) < burst_stationary_bad(p)
    else:
        m, bad = memo
    for j in range(m + 1, step + 1):
        u = uniform_of(seed, "ge", sender, receiver, j)
        bad = (u >= p.burst_p_bg) if bad else (u < p.burst_p_gb)
    return bad


def burst_lost(seed: int, sender: str, receiver: str, step: int, p: LinkParams, bad: bool) -> bool:
    """Whether the share is lost in the chain's state (``loss_bad`` or ``loss_good``)."""
    q = p.burst_loss_bad if bad else p.burst_loss_good
    if q <= 0.0:
        return False
    if q >= 1.0:
        return True
    return uniform_of(seed, "ge-loss", sender, receiver, int(step)) < q


# --------------------------------------------------------------------------- range, bandwidth, delay


def reception_probability(p: LinkParams, distance_m: float) -> float:
    """``1 / (1 + exp((d - d50) / w))``, 0 beyond the cut-off, 1 with the range model off."""
    if p.range_d50_m <= 0.0:
        return 1.0
    if p.range_cutoff_m > 0.0 and distance_m > p.range_cutoff_m:
        return 0.0
    if p.range_width_m <= 0.0:
        return 1.0 if distance_m < p.range_d50_m else (0.5 if distance_m == p.range_d50_m else 0.0)
    z = (distance_m - p.range_d50_m) / p.range_width_m
    if z > 700.0:  # exp overflows; the probability is 0 to double precision
        return 0.0
    # P(receive) = 1 / (1 + exp((d - d50) / w))
    return 1.0 / (1.0 + math.exp(z))


def in_range(seed: int, sender: str, receiver: str, step: int, p: LinkParams, distance_m: float) -> bool:
    """Whether the range model delivers: ``uniform_of(seed, "range", s, r, step) < P(receive)``."""
    q = reception_probability(p, distance_m)
    if q >= 1.0:
        return True
    if q <= 0.0:
        return False
    return uniform_of(seed, "range", sender, receiver, int(step)) < q


def within_bandwidth(p: LinkParams, nbytes: int) -> bool:
    """Whether a payload of ``nbytes`` fits the link's budget of one step."""
    return p.bandwidth_bytes_per_step <= 0 or nbytes <= p.bandwidth_bytes_per_step


def delay_of(seed: int, sender: str, receiver: str, step: int, p: LinkParams) -> int:
    """Steps a delivered share is delayed: ``steps + floor(u (jitter_steps + 1))``."""
    if p.delay_jitter_steps <= 0:
        return p.delay_steps
    u = uniform_of(seed, "delay", sender, receiver, int(step))
    return p.delay_steps + min(p.delay_jitter_steps, int(u * (p.delay_jitter_steps + 1)))


# --------------------------------------------------------------------------- changes


def apply_change(faults: LinkFaults, change: FaultChange) -> LinkFaults:
    """The fault model after ``change``: a given ``loss`` replaces the default, ``links``
    entries are merged over the existing overrides (same pattern: the new value wins),
    ``params`` fields replace those of every link, ``link_params`` fields are merged per
    pattern, and a ``partition`` (groups; ``[]`` heals) replaces every partition in effect
    from the shares of ``step - 1`` on (a change holds from its step, which consumes those)."""
    loss = faults.loss if change.loss is None else change.loss
    links = {**faults.links, **dict(change.links)}
    params = dataclasses.replace(faults.params, **check_params(change.params)) if change.params else faults.params
    link_params = {p: dict(v) for p, v in faults.link_params.items()}
    for pattern, values in change.link_params.items():
        link_params[pattern] = {**link_params.get(pattern, {}), **values}
    partitions = faults.partitions
    if change.partition is not None:
        j0 = int(change.header.step) - 1
        kept = []
        for p in partitions:
            if not p.active(j0):
                kept.append(p)  # over, or scheduled for later: not the change's business
            elif p.from_step < j0:
                kept.append(dataclasses.replace(p, to_step=j0))
        if change.partition:
            kept.append(Partition(groups=tuple(tuple(g) for g in change.partition), from_step=max(j0, 0)))
        partitions = tuple(kept)
    return LinkFaults(loss=loss, links=links, params=params, link_params=link_params, partitions=partitions)
