"""The world process: the shell around ``world.core`` on a Zenoh session.

Per step k: :func:`world.core.sense` fixes the roster and measures; the node publishes each
roster agent's ``Sense`` (congestion control BLOCK), gathers the Cmds of step k through
:func:`world.core.receive_cmds`, then :func:`world.core.advance` closes the step and the
node publishes its ``Truth`` (BLOCK) for the recorder. Every rule (roster, coasting,
rejoining, silent agents, which Cmds count) is in ``world.core``.

Lockstep wait rule: the world waits for the Cmd of step k of every roster agent for as
long as that agent's liveliness token is alive. An agent whose process is gone is not waited
for (its token's DELETE arrives within milliseconds of a kill on one host; a frozen or
partitioned process is noticed after the Zenoh lease, so lockstep runs on a loaded machine
use a long one, e.g. ``--lease-ms 10000``). The only other bound is the stall limit
``comm.cmd_wait_s``: when no awaited Cmd came and no awaited token went for that long, the
world gives up on the rest, which are then ``silent`` in that step's Truth (zero input) and
the run is not exact. The main thread sleeps on one event that the Cmd and liveliness
callbacks (and a stop request) set; it never polls. The Cmd callback sets it only once every
awaited agent has a Cmd queued (``SenderQueues.wake_when``): one wake-up per step, not one per
agent.

In realtime mode step k starts at ``t0 + k * dt_s`` by the wall clock and the world uses
whatever Cmd arrived last from each agent (held), waiting for nobody.

Callbacks only enqueue; all logic runs on the main thread.

Edges: a Cmd's size is checked against ``codec.SIZE_CAPS["cmd"]`` from its length before it
is copied; Cmds queue in one bounded queue per key sender whose header claims it too
(``common.session.SenderQueues``, ``common.edges.key_sender``: the scenario's agents, and one
queue for anything else), so no flood, not even garbage on its own key, evicts an agent's Cmd. Oversized, evicted, malformed and refused (``world.core.receive_cmds``) Cmds are counted
per sender (``common.edges``) and published on ``keys.edges(run, "world")`` after the last
step, for the run's summary.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import codec, keys
from common.config import Scenario, load_scenario
from common.edges import EdgeCounters, key_sender, pack_edges
from common.lifecycle import add_lifecycle_arguments, stop_event
from common.messages import Cmd
from common.session import (LivelinessWatcher, SenderQueues, add_mesh_arguments, mesh_config_from_args,
                            node_exit_code, open_session, subscribe_edge)
from world import core
from world.core import WorldState

log = logging.getLogger("swarmtrack.world")

CMD_QUEUE_PER_SENDER = 64  # Cmds of one key sender held between two drains (lockstep: one per step)


@dataclass(frozen=True)
class WorldOptions:
    """How the world process runs (everything else comes from the scenario)."""

    run: str
    realtime: bool = False
    start_timeout_s: float = 60.0
    min_agents: int | None = None  # default: every scenario agent must be alive to start


class WorldNode:
    """One run's world over an open Zenoh session."""

    def __init__(self, session: zenoh.Session, scenario: Scenario, opts: WorldOptions, stop: threading.Event):
        self.scenario, self.opts, self.stop = scenario, opts, stop
        self.agent_ids = scenario.agent_ids()
        self.wake = threading.Event()
        self.edges = EdgeCounters()
        self.cmd_inbox = SenderQueues(CMD_QUEUE_PER_SENDER, self.edges, self.agent_ids, self.wake)
        self.malformed = 0
        # a stop request (signal, parent gone) must end a wait on ``wake`` too
        threading.Thread(target=lambda: (stop.wait(), self.wake.set()), name="stop-wake", daemon=True).start()
        block = zenoh.CongestionControl.BLOCK
        self.sense_pubs = {a: session.declare_publisher(keys.sense(opts.run, a), congestion_control=block)
                           for a in self.agent_ids}
        self.truth_pub = session.declare_publisher(keys.truth(opts.run), congestion_control=block)
        self.edges_pub = session.declare_publisher(keys.edges(opts.run, core.WORLD_SENDER), congestion_control=block)
        self.cmd_sub = subscribe_edge(session, keys.all_cmds(opts.run), self.cmd_inbox, "cmd", codec.SIZE_CAPS["cmd"],
                                      key_sender)
        self.team = LivelinessWatcher(session, keys.all_alive(opts.run), event=self.wake, id_of=keys.agent_of)

    def alive(self) -> frozenset[str]:
        return self.team.alive()

    def _receive(self, state: WorldState) -> WorldState:
        """Decode what the Cmd inbox holds and hand it to the core's receive rule."""
        received = []
        queue_of = {}
        for kind, queue, key, payload in self.cmd_inbox.drain():
            try:
                msg = codec.decode(payload, expected_kind=kind)
            except codec.DecodeError as exc:
                self.malformed += 1
                self.edges.add(kind, queue, "malformed")
                log.warning("dropped malformed cmd on %s: %s", key, exc)
                continue
            assert isinstance(msg, Cmd)
            queue_of[id(msg)] = queue
            received.append((keys.agent_of(key), msg))  # the core's rule goes by the key
        state, refused = core.receive_cmds(state, received)
        for sender, msg in refused:
            self.edges.add("cmd", queue_of[id(msg)], "refused")
            log.warning("refused a cmd on the key of %r claiming sender %r", sender, msg.header.sender)
        return state

    def publish_edges(self) -> None:
        counts = self.edges.snapshot()
        self.edges_pub.put(pack_edges(core.WORLD_SENDER, counts))
        if counts:
            log.info("edges: dropped %d message(s): %s", self.edges.total(), counts)

    def wait_for_team(self) -> None:
        """Block until enough agents are alive (their subscriptions exist before their token)."""
        need = len(self.agent_ids) if self.opts.min_agents is None else self.opts.min_agents
        deadline = time.monotonic() + self.opts.start_timeout_s
        while len(self.alive() & set(self.agent_ids)) < need:
            if self.stop.is_set():
                raise SystemExit(0)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise RuntimeError(f"only {sorted(self.alive())} of {self.agent_ids} came alive "
                                   f"within {self.opts.start_timeout_s} s")
            self.wake.clear()
            if len(self.alive() & set(self.agent_ids)) < need:
                self.wake.wait(remaining)
        log.info("team alive: %s", sorted(self.alive() & set(self.agent_ids)))

    def _wait_cmds(self, state: WorldState) -> WorldState:
        """Lockstep: gather Cmds until no live roster agent is awaited or the wait stalls."""
        limit_s = self.scenario.comm.cmd_wait_s
        awaited = len(state.roster) + 1
        progress_t = time.monotonic()
        while True:
            self.wake.clear()
            state = self._receive(state)
            waiting = core.waiting_for(state, self.alive())
            if not waiting or self.stop.is_set():
                self.cmd_inbox.wake_when(None)
                return state
            now = time.monotonic()
            if len(waiting) < awaited:
                awaited, progress_t = len(waiting), now
            remaining = progress_t + limit_s - now
            if remaining <= 0:
                log.warning("step %d: no cmd from %s for %.1f s (stall limit comm.cmd_wait_s): zero input",
                            state.step, list(waiting), limit_s)
                self.cmd_inbox.wake_when(None)
                return state
            # one wake-up when every awaited Cmd is queued (or a token comes or goes, or stop)
            self.cmd_inbox.wake_when(waiting)
            self.wake.wait(remaining)

    def run_steps(self) -> int:
        sc = self.scenario
        streams = core.world_streams(sc)
        state = core.new_world(sc, streams.init, realtime=self.opts.realtime)
        self.wait_for_team()
        t0 = time.monotonic()
        for k in range(sc.steps):
            if self.stop.is_set():
                log.info("stopped at step %d", k)
                return 1
            if self.opts.realtime:
                self._sleep_until(t0 + k * sc.dt_s)
            state, senses = core.sense(state, self.alive(), streams.cameras, streams.proximity)
            for a in state.joined:
                log.warning("step %d: agent %s joined the roster (liveliness token)", k, a)
            for a, msg in senses.items():
                self.sense_pubs[a].put(codec.encode(msg))
            state = self._receive(state) if self.opts.realtime else self._wait_cmds(state)
            state, truth = core.advance(state, self.alive(), streams.truth)
            for a in truth.lost:
                log.warning("step %d: agent %s left the roster (liveliness token gone); its vehicle coasts", k, a)
            self.truth_pub.put(codec.encode(truth))
        self.publish_edges()
        wall = time.monotonic() - t0
        log.info("done: %d steps in %.2f s (%.1f steps/s), %d malformed cmds, refused %s, %d ignored",
                 sc.steps, wall, sc.steps / max(wall, 1e-9), self.malformed, dict(state.refused), state.ignored)
        return 0

    def _sleep_until(self, t: float) -> None:
        remaining = t - time.monotonic()
        if remaining > 0:
            self.stop.wait(remaining)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m world", allow_abbrev=False,
        description="swarmtrack world process: truth, cameras and the lockstep clock.",
        epilog="example: python -m world --scenario runs/r1/scenario.toml --run r1 "
               "--connect tcp/127.0.0.1:7447")
    p.add_argument("--scenario", required=True, type=Path, help="resolved scenario TOML")
    p.add_argument("--run", required=True, help="run id (key prefix swarmtrack/<run>/...)")
    p.add_argument("--realtime", action="store_true", help="wall-clock steps; wait for nobody")
    p.add_argument("--start-timeout", type=float, default=60.0, help="seconds to wait for the team")
    p.add_argument("--min-agents", type=int, default=None, help="start once this many agents are alive")
    p.add_argument("--log-level", default="INFO")
    add_mesh_arguments(p)
    add_lifecycle_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return node_exit_code("python -m world", lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, format="%(asctime)s world %(levelname)s %(message)s")
    scenario = load_scenario(args.scenario)
    keys.run_prefix(args.run)
    opts = WorldOptions(run=args.run, realtime=args.realtime, start_timeout_s=args.start_timeout,
                        min_agents=args.min_agents)
    stop = stop_event(args.exit_with_parent)
    with open_session(mesh_config_from_args(args)) as session:
        return WorldNode(session, scenario, opts, stop).run_steps()
