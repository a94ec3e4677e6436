"""One agent step, pure: ``step(state, inbox) -> (state, outbox)``.

The receive rules (``agent.receive``) and the core (``agent.core``) joined once, for every
transport: the Zenoh node (``agent.node``) drains, decodes, asks :func:`waiting_for`, calls
:func:`step` and publishes the :class:`Outbox`; the in-process twin (``experiments.run.twin``)
calls the same :func:`step` with the same decoded messages. No zenoh, codec, clock or
threads here: what the shell needs to know (log lines, the peers still awaited) is data.

Per step ``k = inbox.sense.header.step``, :func:`step` does, in this order:

1. stash the shares of ``inbox.shares`` (``receive.stash``: key sender, decoded share or
   None, payload size) and the operator changes of ``inbox.controls``;
2. begin the step (``receive.begin_step``): control changes due at ``k`` (the fault model's
   change and every new weight vector become log lines of the outbox), the peers expected;
3. consume the shares of ``k - 1`` (``receive.consume``: the link fault model decides);
4. ``agent.core.core_step``; the outbox's ``Share`` (with the receive path's counters) and
   ``Cmd`` of step ``k``; the state remembers what the map snapshot of the step is made of.

Between steps the shell folds what arrives into the state with :func:`stash` and
:func:`stash_control`, and takes the step's Sense with :func:`take_sense`. Lockstep: before
:func:`step` the node waits while :func:`waiting_for` names a peer (the shares of ``k - 1``
that the fault model delivers and that are not stashed yet). A late joiner (:func:`joins_late`)
first adopts a peer's map: the query is the shell's, the verdict :func:`offer_map`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np

from agent import receive
from agent.core import AgentCore, cmd_of, core_step, new_core, share_of, with_recovered_map, with_weights
from agent.receive import ReceiveState
from common.config import Scenario
from common.messages import Cmd, FaultChange, Header, MapSnapshot, MissionWeights, Sense, Share


@dataclass(frozen=True, eq=False)
class AgentState:
    """One agent's whole state between steps (immutable; :func:`step` returns a new one).

    Attributes
    ----------
    receive : ReceiveState
        The receive rules' state (link counters, stashed shares, fault model).
    core : AgentCore
        Map, filters, controller state.
    header : Header or None
        The header of the last step's messages (None before the first step).
    map_digest : str
        The digest of the map after the last step.
    waypoint_m : ndarray, shape (2,) or None
        The last step's waypoint.
    link_stats : mapping sender -> LinkStats
        The link counters at the end of the last step (the snapshot's: what arrives between
        steps is counted in ``receive`` and shows in the next one).
    """

    receive: ReceiveState
    core: AgentCore
    header: Header | None = None
    map_digest: str = ""
    waypoint_m: np.ndarray | None = None
    link_stats: Mapping = field(default_factory=dict)

    @property
    def me(self) -> str:
        return self.receive.me


@dataclass(frozen=True, eq=False)
class Inbox:
    """The decoded messages of one step.

    Attributes
    ----------
    sense : Sense
        The world's Sense of the step, taken by :func:`take_sense`.
    shares : tuple of (str, Share or None, int)
        Shares arrived since the state last stashed: the sender named by the key, the decoded
        share (None: failed decoding), the payload's size in bytes.
    controls : tuple of MissionWeights, FaultChange or None
        Operator changes arrived since the state last stashed (None: failed decoding).
    now_s : float or None
        The shell's clock (realtime delays); None in lockstep.
    """

    sense: Sense
    shares: tuple = ()
    controls: tuple = ()
    now_s: float | None = None


@dataclass(frozen=True, eq=False)
class Outbox:
    """What one step gives the shell to publish and log.

    Attributes
    ----------
    share : Share
        Our share of the step (publish it first).
    cmd : Cmd
        Our command of the step (then this).
    log : tuple of str
        Lines for the agent's log (the fault model's change, new weights).
    late : frozenset of str
        Expected peers whose share of ``k - 1`` was not there when the step consumed (each
        counted late): empty in lockstep when the shell waited for them all.
    """

    share: Share
    cmd: Cmd
    log: tuple = ()
    late: frozenset = frozenset()


def new_state(me: str, scenario: Scenario, realtime: bool) -> AgentState:
    """Agent ``me`` before its first step (``receive.new_state`` and ``agent.core.new_core``)."""
    return AgentState(receive=receive.new_state(me, scenario, realtime), core=new_core(me, scenario))


# --------------------------------------------------------------------------- between steps


def stash(state: AgentState, arrivals: Sequence[tuple], now_s: float | None = None) -> AgentState:
    """The state with arrived shares stashed (``receive.stash``; any time)."""
    return replace(state, receive=receive.stash(state.receive, arrivals, now_s)) if arrivals else state


def stash_control(state: AgentState, messages: Sequence[MissionWeights | FaultChange | None]) -> AgentState:
    """The state with operator changes kept for their step (``receive.stash_control``; any time)."""
    return replace(state, receive=receive.stash_control(state.receive, messages)) if messages else state


def take_sense(state: AgentState, senses: Sequence[Sense | None]) -> tuple[AgentState, Sense | None]:
    """The newest applicable Sense of ``senses`` (``receive.take_sense``), or None: no step yet."""
    rs, sense = receive.take_sense(state.receive, senses)
    return replace(state, receive=rs), sense


def waiting_for(state: AgentState, sense: Sense, gone: frozenset = frozenset()) -> frozenset[str]:
    """The peers whose share of step ``k - 1`` the step on ``sense`` would wait for in lockstep:
    expected (in the rosters of ``k - 1`` and ``k``, delivered by the fault model) and not
    stashed yet, less those whose process is ``gone``. Empty in realtime and at step 0."""
    if sense.header.step <= 0:
        return frozenset()
    rs, _ = receive.begin_step(state.receive, sense)
    return receive.missing(rs) - gone


def joins_late(state: AgentState, sense: Sense) -> bool:
    """Whether the step on ``sense`` is our first and not the run's (a late start, a restart):
    the shell then offers peers' maps (:func:`offer_map`) instead of waiting for shares."""
    return state.core.step < 0 and sense.header.step > 0


def offer_map(state: AgentState, sender: str, snapshot: MapSnapshot, k: int) -> tuple[AgentState, str]:
    """What a late joiner at step ``k`` does with ``sender``'s map snapshot.

    Returns the state and the verdict: ``"unusable"`` (another region or grid: counted
    malformed for ``sender``), ``"not ready"`` (lockstep: not of step ``k - 1`` yet; ask
    again) or ``"adopted"`` (the core now holds that map, ``agent.core.with_recovered_map``).
    """
    rs = state.receive
    if not receive.map_usable(rs, snapshot, state.core.knowledge.grid.shape):
        return replace(state, receive=receive.count(rs, sender, "malformed")), "unusable"
    if not receive.map_ready(rs, snapshot, k):
        return state, "not ready"
    return replace(state, core=with_recovered_map(state.core, snapshot.knowledge, snapshot.map_step)), "adopted"


def count_malformed(state: AgentState, sender: str, n: int = 1) -> AgentState:
    """The state with ``n`` more malformed messages from ``sender`` (e.g. map replies)."""
    if n <= 0:
        return state
    rs = state.receive
    for _ in range(n):
        rs = receive.count(rs, sender, "malformed")
    return replace(state, receive=rs)


def map_snapshot(state: AgentState) -> MapSnapshot | None:
    """The ``MapSnapshot`` of the last step done (the ``map`` queryable's reply; None before
    the first step)."""
    if state.header is None:
        return None
    km = state.core.knowledge
    return MapSnapshot(header=state.header, region=km.region, map_step=km.step, digest=state.map_digest,
                       knowledge=km.values, waypoint_m=state.waypoint_m, link_stats=state.link_stats)


# --------------------------------------------------------------------------- the step


def step(state: AgentState, inbox: Inbox, workspace=None) -> tuple[AgentState, Outbox]:
    """One step ``k = inbox.sense.header.step`` (the module docstring lists the order).

    Parameters
    ----------
    state : AgentState
    inbox : Inbox
    workspace : agent.control.controller.Workspace, optional
        The planner's scratch memory (``agent.core.new_workspace``), the caller's; results
        are the same without one.

    Returns
    -------
    (AgentState, Outbox)
    """
    sense = inbox.sense
    k = int(sense.header.step)
    rs = state.receive
    if inbox.shares:
        rs = receive.stash(rs, inbox.shares, inbox.now_s)
    if inbox.controls:
        rs = receive.stash_control(rs, inbox.controls)
    faults = rs.faults
    rs, weights = receive.begin_step(rs, sense)
    lines = []
    if rs.faults != faults:
        lines.append(f"step {k}: fault model now {rs.faults}")
    core = state.core
    for w in weights:
        core = with_weights(core, w.weights)
        lines.append(f"step {k}: new weights {w.weights} from {w.header.sender}")
    late = receive.missing(rs)
    rs, shares = receive.consume(rs, inbox.now_s)
    core, out = core_step(core, sense, shares, workspace)
    header = Header(state.me, k, sense.header.t_s)
    outbox = Outbox(share=share_of(out, header, sense.state, rs.total), cmd=cmd_of(out, header), log=tuple(lines),
                    late=late)
    return AgentState(receive=rs, core=core, header=header, map_digest=out.map_digest,
                      waypoint_m=out.waypoint_m, link_stats=receive.link_stats(rs)), outbox
