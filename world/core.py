"""The pure world step: roster, sensing, receive rules for commands, truth advance.

Everything the world decides lives here; ``world.node`` only drains its inboxes, calls these
functions and publishes what they return. No Zenoh, codec, clock or threads: state and a
``numpy.random.Generator`` in, new state and messages out, so the same calls drive the mesh
run and an in-process loop.

Call order per step ``k`` (the lockstep protocol; the in-process twin follows it too)
------------------------------------------------------------------------------------
::

    streams = world_streams(scenario)
    state = new_world(scenario, streams.init)              # realtime=True for realtime mode
    for k in range(scenario.steps):
        state, senses = sense(state, alive, streams.cameras, streams.proximity)  # senses[a] to a
        # each roster agent computes its Cmd of step k; any number of calls, any grouping:
        state, refused = receive_cmds(state, [(key_sender, cmd), ...])
        #   (lockstep: until waiting_for(state, alive) is empty or the wait gives up)
        state, truth = advance(state, alive, streams.truth)     # publish truth; now at k + 1

``alive`` is the set of agent ids whose liveliness token is alive at the moment of the call
(any ids: those not in the scenario are ignored).

Rules
-----
- Roster of step ``k``: the scenario agents alive at :func:`sense` whose vehicle exists,
  sorted. A vehicle whose agent leaves (token gone) stays in the world and coasts with zero
  input outside the roster; when the id is alive again at a later :func:`sense`, the vehicle
  rejoins the roster at that step (listed in ``WorldState.joined``).
- Lost at step ``k`` (``Truth.lost``): the agents alive at the previous call and gone at this
  step's :func:`sense` or :func:`advance`. A lost agent coasts at step ``k`` even if its Cmd came.
- Receive rule (:func:`receive_cmds`): a Cmd is accepted only when the sender in its key
  equals its header's sender and is a scenario agent; otherwise it is refused and counted per
  key sender in ``WorldState.refused``. Accepted Cmds that feed no input (another step in
  lockstep, a sender outside the roster) are counted in ``WorldState.ignored``.
- Inputs of step ``k``, lockstep: each roster agent's accepted Cmd of step ``k`` (the last one
  if several). A roster agent that is not lost and has none is ``silent`` and gets zero input.
- Inputs of step ``k``, realtime: each roster agent's last accepted Cmd of any step (held
  across steps, forgotten when it leaves); an agent never heard since it joined is ``silent``
  and gets zero input.

Randomness: as the world always drew it, ``common.rng.stream(seed, "world", "init")`` places
targets and agents, ``("world", "truth")`` drives the target noise, and
``("world", "camera", agent)`` each camera's noise (drawn only while the agent is in the roster),
``("world", "proximity", agent)`` its proximity sense's (``world.proximity``, with
``[agents.proximity]`` only).

Targets: the cameras see and the Truth reports only the targets present at the step
(``targets.schedule``, :func:`world.truth.present_targets`); the Truth's ``detection_truth``
says, per roster agent, which target (or -1, a false alarm) each detection of its Sense is.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Collection, Iterable, Mapping

import numpy as np

from common.config import Scenario
from common.messages import Cmd, Footprint, Header, Sense, Truth
from common.rng import stream
from world.camera import sense_team
from world.proximity import is_due, sense_proximity
from world.truth import TruthState, advance_truth, init_truth, present_targets

WORLD_SENDER = "world"
NO_AGENT = ""  # refusal counter for a key that carries no valid agent id


@dataclass(frozen=True)
class WorldStreams:
    """The run's random streams of the world (see the module docstring)."""

    init: np.random.Generator
    truth: np.random.Generator
    cameras: Mapping[str, np.random.Generator]
    proximity: Mapping[str, np.random.Generator] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class WorldState:
    """Everything the world keeps between calls. Treat as immutable (functions return new ones).

    Attributes
    ----------
    scenario : Scenario
    agent_ids : frozenset of str
        The scenario's agents (the only senders whose Cmds are accepted).
    truth : TruthState
        True targets and every vehicle at step ``truth.step``.
    realtime : bool
        Hold each agent's last input across steps instead of waiting for the step's.
    sensed : bool
        :func:`sense` of step ``truth.step`` done, :func:`advance` due.
    alive : frozenset of str
        Scenario agents alive at the last call.
    roster : tuple of str
        Roster of the last :func:`sense`, sorted.
    joined : tuple of str
        Roster agents of the last :func:`sense` not in the roster before it (empty at step 0).
    footprints : tuple of Footprint
        The roster's footprints of the last :func:`sense`, in roster order.
    detection_truth : dict agent id -> tuple of int
        Per roster agent of the last :func:`sense`: the true target id of each of its
        detections in index order, -1 for a false alarm.
    inputs : dict agent id -> ndarray, shape (2,), m/s^2
        Lockstep: accepted inputs of the current step; realtime: last accepted input per agent.
    leaving : tuple of str
        Agents gone at this step's :func:`sense` (reported at :func:`advance`).
    refused : dict key sender -> int
        Cmds refused by the receive rule (cumulative).
    ignored : int
        Accepted Cmds that fed no input (cumulative).
    """

    scenario: Scenario
    agent_ids: frozenset[str]
    truth: TruthState
    realtime: bool = False
    sensed: bool = False
    alive: frozenset[str] = frozenset()
    roster: tuple[str, ...] = ()
    joined: tuple[str, ...] = ()
    footprints: tuple[Footprint, ...] = ()
    detection_truth: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    inputs: Mapping[str, np.ndarray] = field(default_factory=dict)
    leaving: tuple[str, ...] = ()
    refused: Mapping[str, int] = field(default_factory=dict)
    ignored: int = 0

    @property
    def step(self) -> int:
        """The step being sensed or about to be."""
        return self.truth.step


def world_streams(scenario: Scenario) -> WorldStreams:
    """The world's Generators for ``scenario.seed`` (one camera stream per scenario agent)."""
    seed = scenario.seed
    return WorldStreams(init=stream(seed, "world", "init"), truth=stream(seed, "world", "truth"),
                        cameras={a: stream(seed, "world", "camera", a) for a in scenario.agent_ids()},
                        proximity={a: stream(seed, "world", "proximity", a) for a in scenario.agent_ids()})


def new_world(scenario: Scenario, rng_init: np.random.Generator, *, realtime: bool = False) -> WorldState:
    """The world at step 0, before its first :func:`sense` (``rng_init``: ``WorldStreams.init``)."""
    return WorldState(scenario=scenario, agent_ids=frozenset(scenario.agent_ids()),
                      truth=init_truth(scenario, rng_init), realtime=realtime)


def _scenario_alive(state: WorldState, alive: Collection[str]) -> frozenset[str]:
    return frozenset(a for a in alive if a in state.truth.agents)


def sense(state: WorldState, alive: Collection[str], cameras: Mapping[str, np.random.Generator],
          proximity: Mapping[str, np.random.Generator] | None = None) -> tuple[WorldState, dict[str, Sense]]:
    """Fix the roster of step ``k`` and take every roster camera's measurement.

    Parameters
    ----------
    alive : collection of str
        Ids whose liveliness token is alive now.
    cameras : mapping agent id -> Generator
        ``WorldStreams.cameras``; only the roster's are drawn from.
    proximity : mapping agent id -> Generator, optional
        ``WorldStreams.proximity``, with ``[agents.proximity]`` enabled (``world.proximity``);
        None: the Senses carry no proximity reports.

    Returns
    -------
    (WorldState, dict agent id -> Sense)
        One Sense per roster agent, for it alone.
    """
    if state.sensed:
        raise ValueError(f"world: sense of step {state.step} already done; advance first")
    sc, k, truth = state.scenario, state.step, state.truth
    now = _scenario_alive(state, alive)
    roster = tuple(sorted(now))
    header = Header(WORLD_SENDER, k, k * sc.dt_s)
    senses: dict[str, Sense] = {}
    footprints = []
    detection_truth = {}
    targets = present_targets(truth.targets, k, sc)
    final = k == sc.steps - 1
    seen = sense_team(roster, k, truth.agents, sc.agents.camera, targets, cameras)
    near = sense_proximity(roster, k, truth.agents, sc.agents.proximity, proximity) \
        if proximity is not None and is_due(sc.agents.proximity, k) else {}
    for a in roster:
        fp, dets, detection_truth[a] = seen[a]
        footprints.append(fp)
        senses[a] = Sense(header=header, agent=a, state=truth.agents[a].copy(), footprint=fp, detections=dets,
                          roster=roster, final=final, proximity=near.get(a, ()))
    joined = tuple(a for a in roster if a not in state.roster) if k > 0 else ()
    return replace(state, sensed=True, alive=now, roster=roster, joined=joined, footprints=tuple(footprints),
                   detection_truth=detection_truth, leaving=tuple(sorted(state.alive - now))), senses


def receive_cmds(state: WorldState, received: Iterable[tuple[str | None, Cmd]]
                 ) -> tuple[WorldState, tuple[tuple[str | None, Cmd], ...]]:
    """Apply the receive rule to decoded Cmds and keep the inputs they carry.

    Parameters
    ----------
    received : iterable of (key sender, Cmd), in arrival order
        The agent id in the key the Cmd came on (None when the key has none) and the Cmd.

    Returns
    -------
    (WorldState, refused)
        ``refused``: the pairs refused by the rule (also counted in ``WorldState.refused``).
    """
    if not state.sensed:
        raise ValueError(f"world: Cmds of step {state.step} received before its sense")
    inputs = dict(state.inputs)
    refused_counts = dict(state.refused)
    refused = []
    ignored = state.ignored
    for key_sender, cmd in received:
        sender = cmd.header.sender
        if key_sender != sender or sender not in state.agent_ids:
            who = key_sender if key_sender is not None else NO_AGENT
            refused_counts[who] = refused_counts.get(who, 0) + 1
            refused.append((key_sender, cmd))
        elif sender not in state.roster or (not state.realtime and cmd.header.step != state.step):
            ignored += 1
        else:
            inputs[sender] = cmd.u_mps2
    return replace(state, inputs=inputs, refused=refused_counts, ignored=ignored), tuple(refused)


def waiting_for(state: WorldState, alive: Collection[str]) -> tuple[str, ...]:
    """Lockstep: the roster agents still alive whose Cmd of this step has not come, sorted."""
    return tuple(a for a in state.roster if a in alive and a not in state.inputs)


def advance(state: WorldState, alive: Collection[str], rng: np.random.Generator) -> tuple[WorldState, Truth]:
    """Close step ``k``: its Truth (roster, silent, lost), then the truth one step later.

    Parameters
    ----------
    alive : collection of str
        Ids whose liveliness token is alive now.
    rng : Generator
        ``WorldStreams.truth`` (target noise).

    Returns
    -------
    (WorldState at step k + 1, Truth of step k)
    """
    if not state.sensed:
        raise ValueError(f"world: advance of step {state.step} before its sense")
    sc, k, truth = state.scenario, state.step, state.truth
    now = _scenario_alive(state, alive)
    lost = tuple(sorted(set(state.leaving) | (state.alive - now)))
    steering = [a for a in state.roster if a not in lost]
    silent = tuple(a for a in steering if a not in state.inputs)
    zero = np.zeros(2)
    inputs = {a: state.inputs.get(a, zero) for a in steering}
    # every vehicle, in the roster or coasting without its agent process
    msg = Truth(header=Header(WORLD_SENDER, k, k * sc.dt_s),
                agent_states={a: s.copy() for a, s in truth.agents.items()},
                target_states={i: s.copy() for i, s in present_targets(truth.targets, k, sc).items()},
                footprints=state.footprints, roster=state.roster, silent=silent, lost=lost,
                detection_truth=dict(state.detection_truth))
    held = {a: u for a, u in state.inputs.items() if a not in lost} if state.realtime else {}
    return replace(state, truth=advance_truth(truth, inputs, sc, rng), sensed=False, alive=now,
                   footprints=(), detection_truth={}, inputs=held, leaving=()), msg
