"""The agent's receive rules: which messages a step takes, which it waits for, what it counts.

Pure functions over a frozen :class:`ReceiveState` (no zenoh, codec, clock or threads). The
decode contract of ``common.codec`` covers everything a message can be checked for on its
own; the rules here are the checks that depend on the RECEIVER: whose Sense this is and
whether its step is after ours, whether a share's key names its sender, whether the sender
is in our team and the share of our region, which shares of a step the link fault model
delivers, and when an operator's change applies. Every well-formed message a rule refuses
is dropped and counted here, in one place.

Counters (``common.messages.LinkStats``, per sender in ``ReceiveState.links`` and summed in
``ReceiveState.total``; the same names and meaning as the agent's recordings always had)
-----------------------------------------------------------------------------------------
- ``delivered``: a peer's share of the consumed step that the fault model lets through
  (handed to the core; a delayed one when its delay is over).
- ``dropped``: a share the fault model drops (:func:`fate`: partition, Bernoulli loss,
  Gilbert-Elliott, range, bandwidth; ``common.faults``). A roster peer of the consumed step
  whose share a content-free model (partition, loss, Gilbert-Elliott) drops counts as dropped
  whether or not its message had arrived: the decision is the fault model's alone, so the
  counters do not depend on arrival times. The range and bandwidth models need the share
  (its position, its encoded size): lockstep waits for it and decides when it is consumed.
- ``malformed``: failed decoding, or well-formed but not applicable: a share whose key's
  sender is not its header's sender, from an id outside the scenario's team, of another
  region, or beyond ``PENDING_PER_SENDER`` waiting shares of one sender; a Sense for another
  agent, not from ``world``, of a step not after the last one taken or after the run's last,
  or whose ``final`` flag is not exactly that of the run's last step; an operator message
  of the wrong kind or, in lockstep, of a step already begun (counted under ``"operator"``);
  a peer's map snapshot of another region or grid.
- ``late`` (lockstep only): an expected share (:attr:`ReceiveState.expected`) that was not
  there when its step was consumed (counted once, at consumption), plus a share that
  arrives after its step was consumed and whose ``(step, sender)`` was not decided then (a
  sender that was no candidate); no ``(step, sender)`` is counted twice. Counted keys are
  remembered for ``SETTLED_MEMORY_STEPS`` steps.

Not in the link counters (the Share's wire format has the four above): ``stale``
(:attr:`ReceiveState.stale`, lockstep only), a share of a consumed step whose
``(step, sender)`` is already decided (a duplicate, a replay, the share of one counted late
or dropped turning up) or that is older than the memory of decided keys (nothing of that step
is waited for any more). It changes nothing; the node counts it at its edge (``stale``).

Own shares (our own key) are ignored without counting. In realtime nobody waits and
nothing is late: every stashed share up to the current step is consumed.

Delay (``[comm.delay]``): a share the fault model delivers with a delay of ``d > 0`` steps is
held (:attr:`ReceiveState.held`, counted once in :attr:`ReceiveState.delayed`, not in the
link counters: the share is not lost) and handed to the core, counted delivered, at the
step ``d`` after the one that consumed it -- in lockstep a share of step j at step j + 1 + d,
where the core's late-share path takes it. In realtime it is held also until the node's
clock (``now_s`` of :func:`stash` and :func:`consume`) is ``wall_s`` past its arrival.

Call order: ``agent.step`` follows it, for the node and the in-process twin alike
-------------------------------------------------------------------------------
::

    rs = new_state(me, scenario, realtime)          # once; core = agent.core.new_core(me, scenario)
    ws = agent.core.new_workspace(core)             # the caller's scratch, reused every step
    loop:
        rs = stash(rs, [(key_sender, decode(share) or None, len(payload)), ...], now_s)  # any time
        rs = stash_control(rs, [decode(ctl) or None, ...])           # any time
        rs, sense = take_sense(rs, [decode(sense) or None, ...])     # None: nothing to do yet
        rs, weights = begin_step(rs, sense)         # control due at k applied; expected peers set
        for w in weights: core = agent.core.with_weights(core, w.weights)
        # lockstep, k > 0: keep stashing until missing(rs) is empty (the node also stops
        # waiting for peers whose process is gone, and after the stall limit)
        rs, shares = consume(rs, now_s)             # shares of k - 1 (lockstep) or <= k (realtime),
                                                    # and delayed ones due now
        core, out = agent.core.core_step(core, sense, shares, ws)
        publish Share(header=Header(me, k, sense.header.t_s), ..., stats=rs.total), then Cmd

Step ``k`` is ``sense.header.step``. In lockstep with every peer alive the node waits until
:func:`missing` is empty, so the shares given to the core and every counter are functions
of the seed alone: a twin that stashes every peer's share of ``k - 1`` before ``consume``
gets byte-identical messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from common.config import Scenario
from common.faults import (LinkFaults, LinkParams, Partition, apply_change, burst_lost, burst_state, delay_of,
                           delivered, in_range, params_of, partitioned, within_bandwidth)
from common.messages import DetectionReport, FaultChange, Header, LinkStats, MapSnapshot, MissionWeights, Sense, Share
from common.records import build, evolve

WORLD = "world"            # the only sender of Sense messages
OPERATOR = "operator"      # counter key of operator / launcher control messages
SCENARIO = "scenario"      # header sender of the scenario's scheduled link changes
SETTLED_MEMORY_STEPS = 64  # counted (step, sender) keys are remembered this many steps
PENDING_PER_SENDER = 8     # shares of one sender waiting for their step (normally 1 or 2)

_FIELDS = ("delivered", "dropped", "malformed", "late")
_INDEX = {f: i for i, f in enumerate(_FIELDS)}


@dataclass(frozen=True, eq=False)
class ReceiveState:
    """Everything the receive rules remember between calls (immutable; every rule returns a new one).

    Attributes
    ----------
    me : str
    team : frozenset of str
        The scenario's agent ids: shares from anyone else are malformed.
    region : str
        Our region: shares of another region are malformed.
    seed : int
        The run's seed (the link fault model's decisions).
    realtime : bool
    faults : LinkFaults
        The fault model of our incoming links (operator changes applied).
    last_step : int or None
        The run's final step (``scenario.steps - 1``): the only step whose Sense is ``final``,
        and no Sense is after it (None: not checked).
    step : int
        Step begun last (:func:`begin_step`); -1 before the first.
    roster : tuple of str
        That step's roster.
    candidates : frozenset of str
        Peers in the roster of ``step - 1`` and ``step``: the fault model decides on their
        shares of ``step - 1``.
    expected : frozenset of str
        The candidates whose share of ``step - 1`` the fault model delivers: lockstep waits for
        them (empty in realtime).
    decided : tuple
        ``(step - 1, faults, {candidate: passes})``: :func:`begin_step`'s decisions of
        :func:`passes`, which :func:`fate` does not take again (``()`` before the first step).
    consumed_step : int
        Last step whose shares were consumed (lockstep); shares of it or older are late.
    pending : mapping (step, sender) -> Share
        Stashed shares not consumed yet.
    settled : mapping step -> frozenset of sender
        Keys ``(step, sender)`` already counted at or after consumption (not counted again),
        by step (forgetting the old ones is one pass over steps, not keys).
    control : tuple of MissionWeights or FaultChange
        Control changes waiting for their step.
    links : mapping sender -> LinkStats
    total : LinkStats
    positions : mapping step -> (x, y)
        Our own positions of recent steps (from the Senses begun): the range model.
    burst : mapping sender -> (step, bad)
        The newest Gilbert-Elliott state computed of each incoming link (the memo that
        makes a step O(1)); ``burst_recent`` holds recent ``(step, sender) -> bad``.
    meta : mapping (step, sender) -> (payload bytes or None, arrival time or None)
        Of the pending shares: the bandwidth model and the realtime wall-clock delay.
    held : mapping (step, sender) -> (release step, release time or None, Share)
        Delivered shares waiting out their delay.
    delayed : mapping sender -> int
        Shares held for a delay (cumulative); ``delayed_total`` their sum.
    stale : mapping sender -> int
        Shares of a decided or forgotten ``(step, sender)`` that arrived after it (cumulative,
        module docstring).
    """

    me: str
    team: frozenset
    region: str
    seed: int
    realtime: bool
    faults: LinkFaults
    last_step: int | None = None
    step: int = -1
    roster: tuple = ()
    candidates: frozenset = frozenset()
    expected: frozenset = frozenset()
    decided: tuple = ()
    consumed_step: int = -1
    pending: Mapping = field(default_factory=dict)
    settled: Mapping = field(default_factory=dict)
    control: tuple = ()
    links: Mapping = field(default_factory=dict)
    total: LinkStats = LinkStats()
    positions: Mapping = field(default_factory=dict)
    burst: Mapping = field(default_factory=dict)
    burst_recent: Mapping = field(default_factory=dict)
    meta: Mapping = field(default_factory=dict)
    held: Mapping = field(default_factory=dict)
    delayed: Mapping = field(default_factory=dict)
    delayed_total: int = 0
    stale: Mapping = field(default_factory=dict)


def new_state(me: str, scenario: Scenario, realtime: bool) -> ReceiveState:
    """The receive state of agent ``me`` before its first step.

    The fault model starts from the scenario's ``[comm]``: loss and links, the link models of
    every link and per link, the partitions; the scenario's scheduled link changes wait in
    ``control`` as :class:`FaultChange` s from ``"scenario"`` at their steps, the path an
    operator's change takes.
    """
    comm = scenario.comm
    changes = tuple(FaultChange(header=Header(SCENARIO, c.step, c.step * scenario.dt_s), loss=c.loss,
                                links=dict(c.links), params=c.params(), link_params=c.link_params())
                    for c in comm.changes)
    faults = LinkFaults(loss=comm.loss, links=dict(comm.links), params=LinkParams(**comm.params()),
                        link_params=comm.link_params(),
                        partitions=tuple(Partition(p.groups, p.from_step, p.to_step) for p in comm.partitions))
    return ReceiveState(me=me, team=frozenset(scenario.agent_ids()), region=scenario.region().name,
                        seed=scenario.seed, realtime=realtime, last_step=scenario.steps - 1,
                        faults=faults, control=changes)


# --------------------------------------------------------------------------- the fault model


class _Chains:
    """The Gilbert-Elliott memo of one rule call (copied from the state, written back)."""

    def __init__(self, state: ReceiveState):
        self.state, self.memo, self.recent = state, dict(state.burst), dict(state.burst_recent)

    def bad(self, p: LinkParams, sender: str, step: int) -> bool:
        """The chain state of ``sender -> me`` at ``step`` (advanced from the memo when it can)."""
        key = (step, sender)
        if key in self.recent:
            return self.recent[key]
        st = self.state
        last = self.memo.get(sender)
        if last is not None and last[0] <= step:
            m, bad = last
            for j in range(m + 1, step + 1):
                bad = burst_state(st.seed, sender, st.me, j, p, (j - 1, bad))
                self.recent[(j, sender)] = bad
            self.memo[sender] = (step, bad)
            return bad
        bad = burst_state(st.seed, sender, st.me, step, p)
        if last is None:
            self.memo[sender] = (step, bad)
        self.recent[key] = bad
        return bad

    def changes(self, upto: int) -> dict:
        lo = upto - SETTLED_MEMORY_STEPS
        return {"burst": self.memo, "burst_recent": {k: v for k, v in self.recent.items() if k[0] > lo}}


class _Settled:
    """The settled keys of one rule call: the state's (step -> frozenset of senders) and those added."""

    def __init__(self, settled: Mapping):
        self.old, self.new = settled, {}

    def __contains__(self, key: tuple) -> bool:
        step, sender = key
        return sender in self.new.get(step, ()) or sender in self.old.get(step, ())

    def add(self, key: tuple) -> None:
        self.new.setdefault(key[0], set()).add(key[1])

    def merged(self, lo: int | None = None) -> Mapping:
        """The state's keys and those added, of steps after ``lo`` (None: all)."""
        if not self.new and lo is None:
            return self.old
        out = {j: s for j, s in self.old.items() if lo is None or j > lo}
        for j, s in self.new.items():
            if lo is None or j > lo:
                out[j] = out[j] | s if j in out else frozenset(s)
        return out


def passes(state: ReceiveState, faults: LinkFaults, sender: str, step: int, chains: _Chains) -> bool:
    """Whether the models that need no content (partition, Bernoulli loss, Gilbert-Elliott)
    deliver ``sender``'s share of ``step`` to us."""
    if ((faults.partitions and partitioned(faults, sender, state.me, step))
            or not delivered(faults, state.seed, sender, state.me, step)):
        return False
    p = params_of(faults, sender, state.me)
    return not (p.burst_on and burst_lost(state.seed, sender, state.me, step, p, chains.bad(p, sender, step)))


def own_position(state: ReceiveState, step: int) -> tuple[float, float] | None:
    """Our position at ``step`` (else the newest before it, else the newest we have)."""
    pos = state.positions
    if step in pos:
        return pos[step]
    before = [j for j in pos if j <= step]
    return pos[max(before)] if before else (pos[max(pos)] if pos else None)


def fate(state: ReceiveState, sender: str, msg: Share, nbytes: int | None, chains: _Chains) -> int | None:
    """What the fault model does with a share: None (dropped) or its delay in steps (0: now).

    Passes when :func:`passes` does, the range model receives it (distance between our
    position at its step and the position it carries) and its payload fits the link's
    byte budget (size unknown: it fits).
    """
    step = int(msg.header.step)
    memo = state.decided  # begin_step's, when of this step and these faults
    if memo and memo[0] == step and memo[1] is state.faults and sender in memo[2]:
        if not memo[2][sender]:
            return None
    elif not passes(state, state.faults, sender, step, chains):
        return None
    p = params_of(state.faults, sender, state.me)
    if p.range_d50_m > 0.0:
        mine = own_position(state, step)
        if mine is not None:
            d = math.hypot(float(msg.state[0]) - mine[0], float(msg.state[1]) - mine[1])
            if not in_range(state.seed, sender, state.me, step, p, d):
                return None
    if nbytes is not None and not within_bandwidth(p, nbytes):
        return None
    return delay_of(state.seed, sender, state.me, step, p)


# --------------------------------------------------------------------------- counting


def _counted(state: ReceiveState, events: Sequence[tuple[str, str]], **changes) -> ReceiveState:
    """``state`` with each ``(sender, counter)`` of ``events`` added once, and ``changes`` applied."""
    if not events:
        return evolve(state, **changes) if changes else state
    links = dict(state.links)
    per: dict[str, list[int]] = {}
    added = [0, 0, 0, 0]
    for sender, what in events:
        c = per.get(sender)
        if c is None:
            old = links.get(sender)
            c = per[sender] = [0, 0, 0, 0] if old is None else [old.delivered, old.dropped, old.malformed, old.late]
        i = _INDEX[what]
        c[i] += 1
        added[i] += 1
    for sender, c in per.items():
        links[sender] = build(LinkStats, delivered=c[0], dropped=c[1], malformed=c[2], late=c[3])
    t = state.total
    total = build(LinkStats, delivered=t.delivered + added[0], dropped=t.dropped + added[1],
                  malformed=t.malformed + added[2], late=t.late + added[3])
    return evolve(state, links=links, total=total, **changes)


def count(state: ReceiveState, sender: str, what: str) -> ReceiveState:
    """``state`` with one more ``what`` (a LinkStats field) for ``sender``."""
    if what not in _FIELDS:
        raise ValueError(f"unknown link counter {what!r} (known: {', '.join(_FIELDS)})")
    return _counted(state, [(sender, what)])


def link_stats(state: ReceiveState) -> dict[str, LinkStats]:
    """Per-sender counters, sorted by sender (the MapSnapshot's ``link_stats``)."""
    return {s: state.links[s] for s in sorted(state.links)}


# --------------------------------------------------------------------------- Sense


def sense_applies(state: ReceiveState, sense: Sense) -> bool:
    """Whether a decoded Sense is for us, from the world, of a step after the last begun and not
    after the run's last, and ``final`` exactly at the run's last step (the end-of-run signal is
    the world's, and only at the end the scenario states)."""
    k = sense.header.step
    if state.last_step is not None and (k > state.last_step or sense.final != (k == state.last_step)):
        return False
    return sense.agent == state.me and sense.header.sender == WORLD and k > state.step


def take_sense(state: ReceiveState, senses: Sequence[Sense | None]) -> tuple[ReceiveState, Sense | None]:
    """The newest applicable Sense of ``senses`` (None: failed decoding), or None.

    Failed and inapplicable ones count as malformed from ``"world"``; older applicable ones in
    the same batch are superseded (realtime skips steps), not counted.
    """
    events, best = [], None
    for s in senses:
        if s is None or not sense_applies(state, s):
            events.append((WORLD, "malformed"))
        elif best is None or s.header.step > best.header.step:
            best = s
    return _counted(state, events), best


# --------------------------------------------------------------------------- control


def control_applies(state: ReceiveState, m: object) -> bool:
    """Whether a decoded operator message is a change we keep (not, in lockstep, for a step
    already begun)."""
    return isinstance(m, (MissionWeights, FaultChange)) and (state.realtime or m.header.step > state.step)


def stash_control(state: ReceiveState, messages: Sequence[MissionWeights | FaultChange | None]) -> ReceiveState:
    """Keep operator/launcher changes for their step.

    None (failed decoding), another kind, or in lockstep a step already begun (it would reach
    agents at different steps) count as malformed under ``"operator"``.
    """
    events, keep = [], list(state.control)
    for m in messages:
        if not control_applies(state, m):
            events.append((OPERATOR, "malformed"))
        else:
            keep.append(m)
    return _counted(state, events, control=tuple(keep))


# --------------------------------------------------------------------------- the step


def begin_step(state: ReceiveState, sense: Sense) -> tuple[ReceiveState, tuple[MissionWeights, ...]]:
    """Begin step ``k = sense.header.step``: apply the control changes due, set the peers.

    Changes whose header names a step ``<= k`` (realtime: all) apply now, sorted by
    ``(step, sender)``: fault changes to ``faults`` (``common.faults.apply_change``), weight
    changes are returned in that order for the caller to apply to the core. Then, with the new
    fault model, ``candidates`` = peers in the rosters of ``k - 1`` and ``k`` (none when step
    ``k - 1`` was not ours, e.g. after a late join) and ``expected`` = those whose share of
    ``k - 1`` the models that need no content deliver (:func:`passes`; lockstep only). Our
    position of step ``k`` is remembered (the range model) and every candidate's
    Gilbert-Elliott chain is advanced to ``k - 1`` with the fault model of step ``k``.
    """
    k = int(sense.header.step)
    due, keep = [], []
    for m in state.control:
        (due if state.realtime or m.header.step <= k else keep).append(m)
    faults, weights = state.faults, []
    for m in sorted(due, key=lambda m: (m.header.step, m.header.sender)):
        if isinstance(m, FaultChange):
            faults = apply_change(faults, m)
        else:
            weights.append(m)
    prev = state.roster if state.step == k - 1 else ()
    candidates = frozenset(prev).intersection(sense.roster) - {state.me}
    positions = {j: xy for j, xy in state.positions.items() if j > k - SETTLED_MEMORY_STEPS}
    positions[k] = (float(sense.state[0]), float(sense.state[1]))
    state = evolve(state, faults=faults, positions=positions)
    chains = _Chains(state)
    # every chain of the candidates advanced to k - 1 now, with the parameters of step k
    decided = {p: passes(state, faults, p, k - 1, chains) for p in sorted(candidates)}
    expected = frozenset() if state.realtime else frozenset(p for p, ok in decided.items() if ok)
    return evolve(state, step=k, roster=tuple(sense.roster), candidates=candidates, expected=expected,
                   decided=(k - 1, faults, decided), control=tuple(keep), **chains.changes(k - 1)), tuple(weights)


def missing(state: ReceiveState) -> frozenset[str]:
    """Expected peers whose share of ``step - 1`` is not stashed yet (what lockstep waits for)."""
    k1 = state.step - 1
    return frozenset(p for p in state.expected if (k1, p) not in state.pending)


def share_refused(state: ReceiveState, sender: str, msg: Share) -> bool:
    """Whether a decoded share on the key of ``sender`` is refused: its header names another
    sender, the sender is outside the team, or the share is of another region."""
    return msg.header.sender != sender or sender not in state.team or msg.region != state.region


def stash(state: ReceiveState, arrivals: Sequence[tuple], now_s: float | None = None) -> ReceiveState:
    """Stash decoded shares until their step is consumed.

    ``arrivals`` are ``(sender named by the key, Share or None when decoding failed)``, or
    with a third element, the payload's size in bytes (the bandwidth model; without it a
    share fits any budget); ``now_s`` the node's clock (the realtime wall-clock delay). Our own
    are ignored; failed, key/header sender mismatch, sender outside the team, another region
    count as malformed; in lockstep a share of a consumed step is stale if its key was decided
    or is forgotten, else late (once per key). A second share of one ``(step, sender)``
    replaces the first. More than ``PENDING_PER_SENDER`` waiting shares of one sender: the
    newest steps are malformed.
    """
    events: list[tuple[str, str]] = []
    pending = dict(state.pending)
    meta = dict(state.meta)
    settled = _Settled(state.settled)
    stale: dict[str, int] = {}
    me, team, region = state.me, state.team, state.region
    consumed = -math.inf if state.realtime else state.consumed_step
    forgotten = consumed - SETTLED_MEMORY_STEPS  # settled keeps the steps after it
    for arrival in arrivals:
        sender, msg = arrival[0], arrival[1]
        if sender == me:
            continue
        # share_refused, inlined
        if msg is None or msg.header.sender != sender or sender not in team or msg.region != region:
            events.append((sender, "malformed"))
            continue
        key = (int(msg.header.step), sender)
        if key[0] <= consumed:
            if key in settled or key[0] <= forgotten:
                stale[sender] = stale.get(sender, 0) + 1
            else:
                events.append((sender, "late"))
                settled.add(key)
            continue
        pending[key] = msg
        nbytes = arrival[2] if len(arrival) > 2 else None
        meta[key] = (None if nbytes is None else int(nbytes), now_s)
    waiting: dict[str, int] = {}
    for _, sender in pending:
        waiting[sender] = waiting.get(sender, 0) + 1
    if max(waiting.values(), default=0) > PENDING_PER_SENDER:
        per: dict[str, list] = {}
        for key in sorted(pending):
            if waiting[key[1]] > PENDING_PER_SENDER:
                per.setdefault(key[1], []).append(key)
        for sender, ks in per.items():
            for key in ks[PENDING_PER_SENDER:]:
                del pending[key]
                events.append((sender, "malformed"))
    meta = {key: m for key, m in meta.items() if key in pending}
    if stale:
        stale = {s: state.stale.get(s, 0) + stale.get(s, 0) for s in sorted({*state.stale, *stale})}
        return _counted(state, events, pending=pending, meta=meta, settled=settled.merged(), stale=stale)
    return _counted(state, events, pending=pending, meta=meta, settled=settled.merged())


def consume(state: ReceiveState, now_s: float | None = None) -> tuple[ReceiveState, tuple[Share, ...]]:
    """The shares the core takes at step ``state.step``, sorted by ``(step, sender)``, counted.

    Lockstep: the stashed shares of ``step - 1`` that the fault model (:func:`fate`) delivers
    (delivered; the others dropped; a delayed one held and counted delayed); older stashed
    ones are late; then each candidate peer without a consumed share is late if expected,
    dropped if not. Realtime: every stashed share up to ``step``, delivered, held or dropped
    by the fault model. Both: held shares whose delay is over (release step reached and, in
    realtime, ``now_s`` past the release time) are delivered with them.
    """
    events: list[tuple[str, str]] = []
    out: list[Share] = []
    pending = dict(state.pending)
    held = dict(state.held)
    delayed = dict(state.delayed)
    n_delayed = state.delayed_total
    realtime = state.realtime
    upto = state.step if realtime else state.step - 1
    settled = _Settled(state.settled)
    chains = _Chains(state)
    meta = state.meta
    for key in sorted(k for k in pending if k[0] <= upto):
        step, sender = key
        msg = pending.pop(key)
        if not realtime and step < upto:
            if key not in settled:
                events.append((sender, "late"))
            settled.add(key)
            continue
        nbytes, arrived_s = meta.get(key, (None, None))
        d = fate(state, sender, msg, nbytes, chains)
        if d is None:
            events.append((sender, "dropped"))
        else:
            wall_s = params_of(state.faults, sender, state.me).delay_wall_s if realtime else 0.0
            release_s = None
            if wall_s > 0.0 and (arrived_s is not None or now_s is not None):
                release_s = (arrived_s if arrived_s is not None else now_s) + wall_s
            if d > 0 or release_s is not None:
                held[key] = (state.step + d, release_s, msg)
                delayed[sender] = delayed.get(sender, 0) + 1
                n_delayed += 1
            else:
                events.append((sender, "delivered"))
                out.append(msg)
        settled.add(key)
    released = False
    for key in sorted(held):
        release_step, release_s, msg = held[key]
        if release_step <= state.step and (release_s is None or (now_s is not None and now_s >= release_s)):
            del held[key]
            events.append((key[1], "delivered"))
            out.append(msg)
            released = True
    if released:  # else out is in the order of the pending keys, (step, sender) already
        out.sort(key=lambda m: (int(m.header.step), m.header.sender))
    common = dict(held=held, delayed=delayed, delayed_total=n_delayed,
                  meta={k: m for k, m in meta.items() if k in pending}, **chains.changes(upto))
    if realtime:
        return _counted(state, events, pending=pending, **common), tuple(out)
    for p in sorted(state.candidates):
        if (upto, p) not in settled:
            events.append((p, "late" if p in state.expected else "dropped"))
            settled.add((upto, p))
    return _counted(state, events, pending=pending, consumed_step=max(state.consumed_step, upto),
                    settled=settled.merged(upto - SETTLED_MEMORY_STEPS), **common), tuple(out)


# --------------------------------------------------------------------------- the onboard detector


OUT_OF_FRAME_SIGMAS = 3.0  # a detection this many of its std beyond the footprint's edge is out of frame


def report_applies(state: ReceiveState, report: DetectionReport) -> bool:
    """Whether a decoded ``DetectionReport`` is from our own detector (its header names us)."""
    return report.header.sender == state.me


def in_frame(positions_m: np.ndarray, variances_m2: np.ndarray, center_m, half_width_m) -> np.ndarray:
    """Which map-frame detections (positions (m, 2), variances (m,)) lie in the footprint at
    ``center_m`` with ``half_width_m``, widened by ``OUT_OF_FRAME_SIGMAS`` of each one's noise
    (a target in view can be measured just outside it); bool (m,). The others are dropped."""
    slack = OUT_OF_FRAME_SIGMAS * np.sqrt(variances_m2)
    off = np.abs(positions_m - np.asarray(center_m, dtype=float))
    return (off[:, 0] <= half_width_m[0] + slack) & (off[:, 1] <= half_width_m[1] + slack)


# --------------------------------------------------------------------------- a peer's map (late join)


def map_usable(state: ReceiveState, snapshot: MapSnapshot, grid_shape: tuple[int, int]) -> bool:
    """Whether a peer's map snapshot is of our region and grid (else the node counts it malformed)."""
    return snapshot.region == state.region and tuple(snapshot.knowledge.shape) == tuple(grid_shape)


def map_ready(state: ReceiveState, snapshot: MapSnapshot, k: int) -> bool:
    """Whether a usable snapshot is the one to adopt before step ``k``: of step ``k - 1`` in
    lockstep (a peer's map is there once it has done step ``k``), any in realtime."""
    return state.realtime or snapshot.map_step == k - 1
