"""One UAV's agent process: the imperative shell around ``agent.core``.

The node never sees ground truth. Per step k (lockstep):

1. wait for the world's ``Sense`` of step k (own state, footprint, detections, roster);
2. wait, bounded by ``comm.share_wait_s``, for the ``Share`` of step k-1 of every peer
   that was in the roster at k-1 and k and whose message the link fault model lets through
   (the decision is a pure function of (seed, sender, receiver, step), so the node knows
   which ones it will drop and does not wait for them);
3. run the pure core step, publish ``Share`` of step k, then ``Cmd`` of step k.

In realtime mode nobody waits: each new ``Sense`` triggers a step with whatever shares
arrived. Zenoh callbacks only decode-free enqueue into bounded inboxes; decoding,
validation and counting happen on the main thread, once per step, so a malformed
message is dropped and counted and never reaches the core.

The node stops on SIGTERM/SIGINT, with ``--exit-with-parent`` when its starter ends, and
by itself ``--linger-s`` (default ``FINAL_LINGER_S``) after the run's final step (it
answers map queries until then), so that a process started by hand does not outlive its
run.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time
from pathlib import Path

import zenoh

from common import codec, keys
from common.config import Scenario, exit_code_of, load_scenario
from common.faults import LinkFaults, apply_change, delivered
from common.lifecycle import add_lifecycle_arguments, stop_event
from common.mapquery import query_map
from common.messages import (Cmd, FaultChange, Header, LinkStats, MapSnapshot, MissionWeights, Sense,
                             Share)
from common.session import Inbox, MeshConfig, add_mesh_arguments, mesh_config_from_args, open_session
from agent.core import (AgentCore, check_sense, core_step, cost_terms_of, new_core, with_recovered_map,
                        with_weights)

log = logging.getLogger("swarmtrack.agent")

FINAL_LINGER_S = 30.0       # default: after the run's last step, serve map queries this long, then exit
SHARE_RING_CAPACITY = 8192  # peers' shares held between two drains (a step drains them all)
SHARE_POLL_S = 0.0005       # poll interval while waiting for a late share
PEER_MAP_TIMEOUT_S = 0.5    # one map query to a peer when joining late


@dataclasses.dataclass
class _Counters:
    delivered: int = 0
    dropped: int = 0
    malformed: int = 0
    late: int = 0

    def frozen(self) -> LinkStats:
        return LinkStats(self.delivered, self.dropped, self.malformed, self.late)


class AgentNode:
    """The agent's mesh endpoints and its per-step loop."""

    def __init__(self, session: zenoh.Session, scenario: Scenario, agent_id: str, run: str,
                 realtime: bool, stop: threading.Event, linger_s: float = FINAL_LINGER_S):
        self.session, self.scenario, self.me, self.run = session, scenario, agent_id, run
        self.realtime, self.stop, self.linger_s = realtime, stop, linger_s
        self.core: AgentCore = new_core(agent_id, scenario)
        self.faults = LinkFaults(loss=scenario.comm.loss, links=dict(scenario.comm.links))
        self.links: dict[str, _Counters] = {}
        self.total = _Counters()
        self.pending: dict[tuple[int, str], Share] = {}
        self.consumed_step = -1  # shares of steps <= this are late
        self.snapshot: MapSnapshot | None = None
        self.wake = threading.Event()
        self.sense_inbox = Inbox(maxlen=64)
        # shares go to a Rust-side ring buffer drained by the main thread: no Python callback
        # runs for each of the N-1 shares of a step (measured: fewer context switches when N
        # processes share 2 cores)
        share_ring = zenoh.handlers.RingChannel(SHARE_RING_CAPACITY)
        self.control_inbox = Inbox(maxlen=256)
        # the scenario's scheduled link changes take the path of an operator's (swarmtrack inject)
        self.pending_control: list = [
            FaultChange(header=Header("scenario", c.step, c.step * scenario.dt_s), loss=c.loss, links=dict(c.links))
            for c in scenario.comm.changes]
        self.core_step_done = -1
        block = zenoh.CongestionControl.BLOCK
        self.share_pub = session.declare_publisher(keys.share(run, agent_id), congestion_control=block)
        self.cmd_pub = session.declare_publisher(keys.cmd(run, agent_id), congestion_control=block)
        # own shares would only loop back locally
        self.share_sub = session.declare_subscriber(keys.all_shares(run), share_ring,
                                                    allowed_origin=zenoh.Locality.REMOTE)
        self.subs = [
            self.share_sub,
            session.declare_subscriber(keys.sense(run, agent_id), self._enqueue(self.sense_inbox)),
            session.declare_subscriber(keys.mission_weights(run), self._enqueue(self.control_inbox)),
            session.declare_subscriber(keys.faults(run), self._enqueue(self.control_inbox)),
        ]
        self.queryable = session.declare_queryable(keys.map_query(run, agent_id), self._on_map_query)
        # declared last: whoever sees the token can rely on our subscriptions existing
        self.token = session.liveliness().declare_token(keys.alive(run, agent_id))

    def _enqueue(self, inbox: Inbox):
        def callback(sample: zenoh.Sample) -> None:
            inbox.put(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())
            self.wake.set()
        return callback

    def _on_map_query(self, query: zenoh.Query) -> None:
        snap = self.snapshot
        if snap is None:
            query.reply_err(b"no map yet")
            return
        if "terms" in str(query.parameters):
            snap = dataclasses.replace(snap, cost_terms=cost_terms_of(self.core))
        query.reply(keys.map_query(self.run, self.me), codec.encode(snap))

    # ------------------------------------------------------------------ receive path

    def _link(self, sender: str) -> _Counters:
        return self.links.setdefault(sender, _Counters())

    def _count(self, sender: str, what: str) -> None:
        setattr(self._link(sender), what, getattr(self._link(sender), what) + 1)
        setattr(self.total, what, getattr(self.total, what) + 1)

    def _drain_shares(self) -> None:
        """Decode and stash; the fault model decides and counts when a step consumes them,
        so the counters do not depend on how early a message happened to arrive."""
        while (sample := self.share_sub.handler.try_recv()) is not None:
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            sender = keys.agent_of(key) or "?"
            if sender == self.me:
                continue
            try:
                msg = codec.decode(payload, expected_kind="share")
            except codec.DecodeError as exc:
                self._count(sender, "malformed")
                log.debug("malformed share on %s: %s", key, exc)
                continue
            if msg.header.sender != sender:
                self._count(sender, "malformed")
                continue
            if msg.header.step <= self.consumed_step and not self.realtime:
                self._count(sender, "late")
                continue
            self.pending[(msg.header.step, sender)] = msg

    def _consume(self, up_to_step: int) -> list[Share]:
        """Pending shares of ``up_to_step`` (lockstep) or all of them (realtime) that the
        link fault model delivers, sorted by (step, sender); older ones count as late."""
        out = []
        for key in sorted(self.pending):
            step, sender = key
            if step > up_to_step:
                continue
            msg = self.pending.pop(key)
            if step < up_to_step and not self.realtime:
                self._count(sender, "late")
            elif delivered(self.faults, self.scenario.seed, sender, self.me, step):
                self._count(sender, "delivered")
                out.append(msg)
            else:
                self._count(sender, "dropped")
        if not self.realtime:
            self.consumed_step = up_to_step
        return out

    def _drain_control(self) -> None:
        for key, payload, _ in self.control_inbox.drain():
            try:
                msg = codec.decode(payload)
            except codec.DecodeError:
                self._count("operator", "malformed")
                continue
            if isinstance(msg, (MissionWeights, FaultChange)):
                self.pending_control.append(msg)
            else:
                self._count("operator", "malformed")

    def _apply_control(self, step: int) -> None:
        """Changes take effect at the step their header names (deterministic in lockstep)."""
        keep = []
        for msg in sorted(self.pending_control, key=lambda m: (m.header.step, m.header.sender)):
            if msg.header.step > step and not self.realtime:
                keep.append(msg)
                continue
            try:
                if isinstance(msg, MissionWeights):
                    self.core = with_weights(self.core, msg.weights)
                    log.info("step %d: new weights %s", step, msg.weights)
                else:
                    self.faults = apply_change(self.faults, msg)
                    log.info("step %d: fault model now %s", step, self.faults)
            except ValueError as exc:
                # well-formed on the wire but not applicable (an unknown weight, say): dropped
                self._count("operator", "malformed")
                log.warning("step %d: %s from %s not applied: %s", step, type(msg).__name__, msg.header.sender,
                            exc)
        self.pending_control = keep

    def _next_sense(self) -> Sense | None:
        """Newest valid Sense in the inbox (older ones are skipped in realtime)."""
        newest = None
        for key, payload, _ in self.sense_inbox.drain():
            try:
                msg = codec.decode(payload, expected_kind="sense")
            except codec.DecodeError:
                self._count("world", "malformed")
                continue
            if msg.agent != self.me or msg.header.sender != "world":
                self._count("world", "malformed")
                continue
            if msg.header.step <= self.core_step_done:
                continue
            try:
                # well-formed on the wire but not a sensing the core can take: dropped here, so
                # that it can neither crash the step nor hide the real Sense of the step
                check_sense(self.core, msg)
            except ValueError as exc:
                self._count("world", "malformed")
                log.warning("dropped a Sense of step %s: %s", msg.header.step, exc)
                continue
            if newest is None or msg.header.step > newest.header.step:
                newest = msg
        return newest

    # ------------------------------------------------------------------ loop

    def loop(self) -> int:
        prev_roster: tuple[str, ...] = ()
        held: Sense | None = None
        clock, cpu_clock = time.perf_counter, time.thread_time
        spent = dict.fromkeys(("idle", "wait", "receive", "core", "publish"), 0.0)
        cpu_spent = dict.fromkeys(spent, 0.0)
        steps = 0
        done_by = None  # after the final step: when to exit unless told earlier
        while not self.stop.is_set():
            ti, ci = clock(), cpu_clock()
            sense = held or self._next_sense()
            held = None
            if sense is None:
                if done_by is not None and time.monotonic() > done_by:
                    log.info("run over (final step done %.1f s ago): exiting", self.linger_s)
                    break
                self.wake.wait(0.2)
                self.wake.clear()
                self._drain_shares()
                self._drain_control()
                spent["idle"] += clock() - ti
                cpu_spent["idle"] += cpu_clock() - ci
                continue
            k = sense.header.step
            t0, c0 = clock(), cpu_clock()
            peers = self._expected_peers(k, prev_roster, sense.roster)
            if self.core.step < 0 and k > 0:
                self._recover_map(k, sense.roster)
            elif not self.realtime and k > 0:
                self._wait_shares(k - 1, peers)
            t1, c1 = clock(), cpu_clock()
            self._drain_shares()
            self._drain_control()
            self._apply_control(k)
            shares = self._consume(k if self.realtime else k - 1)
            t2, c2 = clock(), cpu_clock()
            self.core, out = core_step(self.core, sense, shares)
            t3, c3 = clock(), cpu_clock()
            header = Header(self.me, k, sense.header.t_s)
            share = Share(header=header, region=out.region, state=sense.state, waypoint_m=out.waypoint_m,
                          footprint=out.footprint, detections=out.detections, tracks=out.tracks,
                          map_step=out.map_step, map_digest=out.map_digest, map_summary=out.map_summary,
                          mission_achievement=out.mission_achievement, stats=self.total.frozen())
            self.share_pub.put(codec.encode(share))
            self.cmd_pub.put(codec.encode(Cmd(header=header, u_mps2=out.u_mps2, waypoint_m=out.waypoint_m)))
            km = self.core.knowledge
            self.snapshot = MapSnapshot(header=header, region=km.region, map_step=km.step, digest=out.map_digest,
                                        knowledge=km.values, waypoint_m=out.waypoint_m,
                                        link_stats={s: c.frozen() for s, c in sorted(self.links.items())})
            self.core_step_done = k
            prev_roster = sense.roster
            if sense.final:
                done_by = time.monotonic() + self.linger_s
            t4, c4 = clock(), cpu_clock()
            for name, dt, dc in (("wait", t1 - t0, c1 - c0), ("receive", t2 - t1, c2 - c1), ("core", t3 - t2, c3 - c2),
                                 ("publish", t4 - t3, c4 - c3)):
                spent[name] += dt
                cpu_spent[name] += dc
            steps += 1
        if steps:
            log.info("%d steps; ms per step (wall/cpu): %s; links %s", steps,
                     ", ".join(f"{n} {1e3 * spent[n] / steps:.3f}/{1e3 * cpu_spent[n] / steps:.3f}" for n in spent),
                     self.total.frozen())
        return 0

    def _expected_peers(self, k: int, prev: tuple[str, ...], now: tuple[str, ...]) -> set[str]:
        both = set(prev) & set(now)
        both.discard(self.me)
        return {p for p in both if delivered(self.faults, self.scenario.seed, p, self.me, k - 1)}

    def _wait_shares(self, step: int, peers: set[str]) -> None:
        deadline = time.monotonic() + self.scenario.comm.share_wait_s
        while not self.stop.is_set():
            self._drain_shares()
            have = {s for (st, s) in self.pending if st == step}
            if peers <= have:
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                log.warning("step %d: no share from %s within %.1f s", step + 1, sorted(peers - have),
                            self.scenario.comm.share_wait_s)
                return
            # shares land in a ring without waking us: poll (in lockstep they are almost always
            # there already: each was published before its sender's cmd of the last step)
            self.stop.wait(min(remaining, SHARE_POLL_S))

    def _recover_map(self, k: int, roster: tuple[str, ...]) -> None:
        """Joining at step ``k > 0`` (late start, restart): adopt a peer's map of step ``k - 1``.

        In lockstep a peer's snapshot reaches step ``k - 1`` when it has done step ``k``, and
        it cannot go further before our ``Cmd`` of step ``k``: poll (bounded by
        ``comm.share_wait_s``) until one does. In realtime take the first map offered.
        """
        peers = sorted(p for p in roster if p != self.me)
        deadline = time.monotonic() + self.scenario.comm.share_wait_s
        while peers and not self.stop.is_set() and time.monotonic() < deadline:
            for p in peers:
                snap, malformed = query_map(self.session, self.run, p, PEER_MAP_TIMEOUT_S)
                for _ in range(malformed):
                    self._count(p, "malformed")
                if snap is None or not (self.realtime or snap.map_step == k - 1):
                    continue
                try:
                    self.core = with_recovered_map(self.core, snap.region, snap.knowledge, snap.map_step)
                except ValueError as exc:
                    self._count(p, "malformed")
                    log.warning("step %d: map of %s not usable: %s", k, p, exc)
                    continue
                log.info("step %d: joined late: recovered the knowledge map of step %d from %s (digest %s)",
                         k, snap.map_step, p, snap.digest)
                return
            self.stop.wait(0.02)
        log.warning("step %d: joined late and found no peer map of step %d: starting from an empty map", k, k - 1)

    def close(self) -> None:
        self.token.undeclare()
        for sub in self.subs:
            sub.undeclare()
        self.queryable.undeclare()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m agent",
        description="swarmtrack agent process: one UAV's knowledge map, target filters and controller.",
        epilog="example: python -m agent --id uav_3 --run r1 --scenario runs/r1/scenario.toml "
               "--connect tcp/127.0.0.1:7447")
    p.add_argument("--id", required=True, dest="agent_id", help="agent id, e.g. uav_3")
    p.add_argument("--run", required=True, help="run id (key prefix swarmtrack/<run>/...)")
    p.add_argument("--scenario", required=True, type=Path, help="resolved scenario TOML")
    p.add_argument("--realtime", action="store_true", help="step on each Sense; wait for nobody")
    p.add_argument("--loss", type=float, default=None, help="override the scenario's comm.loss")
    p.add_argument("--linger-s", type=float, default=FINAL_LINGER_S,
                   help="after the run's final step, answer map queries this long, then exit")
    p.add_argument("--log-level", default="INFO")
    add_mesh_arguments(p)
    add_lifecycle_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of("python -m agent", lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level,
                        format=f"%(asctime)s {args.agent_id} %(levelname)s %(message)s")
    scenario = load_scenario(args.scenario)
    if args.loss is not None:
        scenario = scenario.with_overrides(loss=args.loss)
    keys.alive(args.run, args.agent_id)  # validates both ids before anything opens
    if not args.linger_s >= 0:
        raise SystemExit(f"--linger-s must be a number of seconds >= 0 (got {args.linger_s!r})")
    if args.agent_id not in scenario.agent_ids():
        raise SystemExit(f"agent id {args.agent_id!r} is not in the scenario's team {scenario.agent_ids()}")
    stop = stop_event(args.exit_with_parent)
    mesh: MeshConfig = mesh_config_from_args(args)
    with open_session(mesh) as session:
        node = AgentNode(session, scenario, args.agent_id, args.run, args.realtime, stop, linger_s=args.linger_s)
        try:
            return node.loop()
        finally:
            node.close()
