"""The world process: ground truth, cameras, the clock in lockstep mode.

Imperative shell around ``world.truth`` and ``world.camera``. Per step k (lockstep):

1. publish each roster agent's ``Sense`` (own state, footprint, detections, roster);
2. wait (bounded by ``comm.cmd_wait_s``) for every roster agent's ``Cmd`` of step k;
   a silent agent gets a zero input and is logged;
3. publish ``Truth`` of step k for the recorder, then advance the truth to k+1.

In realtime mode step k starts at ``t0 + k * dt_s`` by the wall clock and the world
uses whatever command arrived last from each agent (held), waiting for nobody.

The roster is the set of scenario agents whose liveliness token is alive. A vehicle whose
agent process goes (crash, kill) stays in the world and coasts with zero input, outside
the roster; when a process with its id comes back (a restart), the vehicle rejoins the
roster at the next step and the new process steers it from its own, empty, knowledge.
Callbacks only enqueue; all logic runs on the main thread.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from common import codec, keys
from common.config import Scenario, exit_code_of, load_scenario
from common.lifecycle import add_lifecycle_arguments, stop_event
from common.messages import Cmd, Header, Sense, Truth
from common.rng import stream
from common.session import Inbox, MeshConfig, add_mesh_arguments, mesh_config_from_args, open_session
from world.camera import sense as camera_sense
from world.truth import TruthState, advance_truth, init_truth

log = logging.getLogger("swarmtrack.world")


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
        self.session, self.scenario, self.opts, self.stop = session, scenario, opts, stop
        self.run = opts.run
        self.agent_ids = scenario.agent_ids()
        self.cmd_inbox = Inbox(maxlen=4096)
        self.alive_inbox = Inbox(maxlen=4096)
        self.alive: set[str] = set()
        self.latest_cmd: dict[str, np.ndarray] = {}
        self.malformed = 0
        self.wake = threading.Event()
        block = zenoh.CongestionControl.BLOCK
        self.sense_pubs = {a: session.declare_publisher(keys.sense(self.run, a), congestion_control=block)
                           for a in self.agent_ids}
        self.truth_pub = session.declare_publisher(keys.truth(self.run), congestion_control=block)
        self.cmd_sub = session.declare_subscriber(keys.all_cmds(self.run), self._on_cmd)
        self.alive_sub = session.liveliness().declare_subscriber(
            keys.all_alive(self.run), self._on_alive, history=True)

    # callbacks: enqueue only
    def _on_cmd(self, sample: zenoh.Sample) -> None:
        self.cmd_inbox.put(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())
        self.wake.set()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        kind = b"+" if sample.kind == zenoh.SampleKind.PUT else b"-"
        self.alive_inbox.put(str(sample.key_expr), kind, time.monotonic())
        self.wake.set()

    def _drain_alive(self) -> tuple[list[str], list[str]]:
        joined, left = [], []
        for key, kind, _ in self.alive_inbox.drain():
            agent = keys.agent_of(key)
            if agent not in self.agent_ids:
                continue
            if kind == b"+" and agent not in self.alive:
                self.alive.add(agent)
                joined.append(agent)
            elif kind == b"-" and agent in self.alive:
                self.alive.discard(agent)
                left.append(agent)
        return joined, left

    def _drain_cmds(self, step: int, got: dict[str, np.ndarray]) -> None:
        for key, payload, _ in self.cmd_inbox.drain():
            try:
                msg = codec.decode(payload, expected_kind="cmd")
            except codec.DecodeError as exc:
                self.malformed += 1
                log.warning("dropped malformed cmd on %s: %s", key, exc)
                continue
            sender = keys.agent_of(key)
            if sender != msg.header.sender or sender not in self.agent_ids:
                self.malformed += 1
                log.warning("dropped cmd on %s claiming sender %r", key, msg.header.sender)
                continue
            assert isinstance(msg, Cmd)
            self.latest_cmd[sender] = msg.u_mps2
            if msg.header.step == step:
                got[sender] = msg.u_mps2

    def wait_for_team(self) -> None:
        """Block until enough agents are alive (their subscriptions exist before their token)."""
        need = len(self.agent_ids) if self.opts.min_agents is None else self.opts.min_agents
        deadline = time.monotonic() + self.opts.start_timeout_s
        while len(self.alive) < need:
            if self.stop.is_set():
                raise SystemExit(0)
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {sorted(self.alive)} of {self.agent_ids} came alive "
                                   f"within {self.opts.start_timeout_s} s")
            self.wake.wait(0.05)
            self.wake.clear()
            self._drain_alive()
        log.info("team alive: %s", sorted(self.alive))

    def run_steps(self) -> int:
        sc = self.scenario
        rng_truth = stream(sc.seed, "world", "truth")
        rng_init = stream(sc.seed, "world", "init")
        truth: TruthState = init_truth(sc, rng_init)
        cam_rngs = {a: stream(sc.seed, "world", "camera", a) for a in self.agent_ids}
        camera = sc.agents.camera
        self.wait_for_team()
        t0 = time.monotonic()
        for k in range(sc.steps):
            if self.stop.is_set():
                log.info("stopped at step %d", k)
                return 1
            if self.opts.realtime:
                self._sleep_until(t0 + k * sc.dt_s)
            joined, left = self._drain_alive()
            for a in joined:
                if k > 0:
                    log.warning("step %d: agent %s joined the roster (liveliness token)", k, a)
            roster = tuple(sorted(a for a in self.alive if a in truth.agents))
            t_s = k * sc.dt_s
            footprints = []
            for a in roster:
                state = truth.agents[a]
                fp, dets = camera_sense(a, k, state, camera, truth.targets, cam_rngs[a])
                footprints.append(fp)
                msg = Sense(header=Header("world", k, t_s), agent=a, state=state.copy(), footprint=fp,
                            detections=dets, roster=roster, final=(k == sc.steps - 1))
                self.sense_pubs[a].put(codec.encode(msg))
            got: dict[str, np.ndarray] = {}
            if self.opts.realtime:
                self._drain_cmds(k, got)
                inputs = {a: self.latest_cmd.get(a, np.zeros(2)) for a in roster}
                silent = tuple(a for a in roster if a not in self.latest_cmd)
            else:
                silent, more_left = self._wait_cmds(k, roster, got)
                left = left + more_left
                inputs = {a: got.get(a, np.zeros(2)) for a in roster}
            if silent and not self.opts.realtime:
                log.warning("step %d: no cmd from %s in %.1f s, zero input", k, list(silent), sc.comm.cmd_wait_s)
            # every vehicle, in the roster or coasting without its agent process
            truth_msg = Truth(header=Header("world", k, t_s),
                              agent_states={a: s.copy() for a, s in truth.agents.items()},
                              target_states={i: s.copy() for i, s in truth.targets.items()},
                              footprints=tuple(footprints), roster=roster, silent=tuple(silent),
                              lost=tuple(sorted(left)))
            self.truth_pub.put(codec.encode(truth_msg))
            for a in left:
                log.warning("step %d: agent %s left the roster (liveliness token gone)", k, a)
                # its vehicle coasts (zero input) until a process with its id comes back
                inputs.pop(a, None)
                self.latest_cmd.pop(a, None)
            truth = advance_truth(truth, inputs, sc, rng_truth)
        wall = time.monotonic() - t0
        log.info("done: %d steps in %.2f s (%.1f steps/s), %d malformed cmds", sc.steps, wall,
                 sc.steps / max(wall, 1e-9), self.malformed)
        return 0

    def _wait_cmds(self, step: int, roster: tuple[str, ...], got: dict[str, np.ndarray]
                   ) -> tuple[tuple[str, ...], list[str]]:
        deadline = time.monotonic() + self.scenario.comm.cmd_wait_s
        left: list[str] = []
        waiting = set(roster)
        while True:
            self._drain_cmds(step, got)
            _, gone = self._drain_alive()
            left.extend(gone)
            waiting -= set(gone)
            if waiting <= set(got) or self.stop.is_set():
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            self.wake.wait(min(remaining, 0.1))
            self.wake.clear()
        silent = tuple(sorted(a for a in waiting if a not in got))
        return silent, left

    def _sleep_until(self, t: float) -> None:
        while not self.stop.is_set():
            remaining = t - time.monotonic()
            if remaining <= 0:
                return
            self.stop.wait(min(remaining, 0.05))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m world",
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
    return exit_code_of("python -m world", lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, format="%(asctime)s world %(levelname)s %(message)s")
    scenario = load_scenario(args.scenario)
    keys.run_prefix(args.run)
    mesh: MeshConfig = mesh_config_from_args(args)
    opts = WorldOptions(run=args.run, realtime=args.realtime, start_timeout_s=args.start_timeout,
                        min_agents=args.min_agents)
    stop = stop_event(args.exit_with_parent)
    with open_session(mesh) as session:
        node = WorldNode(session, scenario, opts, stop)
        return node.run_steps()
