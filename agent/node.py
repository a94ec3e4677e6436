"""One UAV's agent process: the imperative shell around ``agent.step``.

The node never sees ground truth. It only drains its inboxes, decodes (``common.codec``: what
decode returns is trusted), folds what arrives into the pure agent state and calls the pure
step (``agent.step``: the receive rules of ``agent.receive`` and the core of ``agent.core``,
the function the in-process twin calls too), and publishes; every decision about what a
message means for this agent is a receive rule (``agent.receive`` documents the counters).
Per step k:

1. take the world's ``Sense`` of step k (own state, footprint, detections, roster);
2. lockstep: wait while ``agent.step.waiting_for`` names a peer (in the rosters of k-1 and
   k, and delivered by the link fault model -- a pure function of (seed, sender, receiver,
   step), so the node knows which shares it will drop and does not wait for them) whose
   ``Share`` of step k-1 has not arrived (the wait rule below); a late joiner instead adopts
   a peer's map (``agent.step.offer_map``);
3. ``agent.step.step`` with the Sense and the shares drained last; publish its ``Share`` of
   step k, then its ``Cmd``, and log its log lines.

Wait rule (lockstep)
--------------------
An agent waits for the share of step k-1 of every expected peer FOR AS LONG AS THAT PEER'S
PROCESS IS ALIVE (its liveliness token under ``keys.all_alive(run)``, watched by a
``common.session.LivelinessWatcher``), bounded only by ``comm.share_wait_s``, a stall limit
after which it gives up and logs. A peer whose token has gone away (seen alive, then not) is
not waited for; its missing share counts as late. With every process alive the shares an
agent steps with are therefore the same in every run at any N, and so are the maps. The wait
blocks: shares arrive through a callback subscriber that appends each payload to a bounded
queue of its sender; the main loop sleeps on one event, set once every awaited peer has a
share queued (``SenderQueues.wake_when``), when a liveliness token comes or goes, or when the
node is asked to stop -- one wake-up per step instead of one per share, and no polling. The
shares are then decoded together, on the main thread.

Edges: every subscription checks a payload's size against its kind's cap
(``codec.SIZE_CAPS``) from its length before it is copied, and queues it in one bounded
queue per (kind, sender) (``common.session.SenderQueues``): shares by their key's sender
when the header claims it too, Senses and operator changes by the header's claimed sender
(the world, the operator), and one queue for anything else (``common.edges.key_sender``,
``claimed_sender``), so one sender's flood -- or garbage on its key -- cannot evict another's
message. What is dropped there (oversized, evicted), fails decoding (malformed)
or a receive rule refuses (refused) is counted per kind and sender (``common.edges``) and
published on ``keys.edges(run, me)`` after the final step (and at exit if it changed since),
for the run's summary. The link counters of ``agent.receive`` count as they always did.

In realtime mode nobody waits: each new ``Sense`` triggers a step with whatever shares
arrived. Zenoh callbacks only enqueue bytes; decoding and the receive rules run on the main
thread, so a malformed message is dropped and counted and never reaches the core.

Onboard (``--vehicle mavlink``, ``agent.ports.vehicle``): no world; the node is realtime, and each
step's Sense is built from the vehicle port (``agent.ports.mavlink``) and the detector port
(``agent.ports.vehicle.DetectorSensor``) when its wall-clock time begins; the core, the receive
rules and the shares are the same; the input goes to the vehicle (geofenced again each time
it is sent) and, for the recorder, in a ``Cmd``.

The node stops on SIGTERM/SIGINT, with ``--exit-with-parent`` when its starter ends, and
by itself ``--linger-s`` (default ``FINAL_LINGER_S``) after the run's final step (it
answers map queries until then), so that a process started by hand does not outlive its
run.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import resource
import threading
import time
from pathlib import Path

import zenoh

from agent import receive, step
from agent.knowledge import decay_imports
from agent.ports.mavlink import POSITION_SOURCES, SETPOINT_KINDS, MavlinkConfig
from agent.ports.vehicle import REPORT_QUEUE, SENSORS, VEHICLES, DetectorSensor, OnboardConfig, OnboardPorts, StampedQueues
from agent.core import cost_terms_of, new_core, new_workspace
from agent.step import AgentState, Inbox
from common import codec, keys
from common.config import Scenario, load_scenario, parse_scenario
from common.edges import EdgeCounters, claimed_sender, key_agent, key_sender, pack_edges
from common.lifecycle import add_lifecycle_arguments, stop_event
from common.mapquery import query_map
from common.messages import MapSnapshot, Sense
from common.session import (LivelinessWatcher, MeshConfig, MeshConfigError, SenderQueues, add_mesh_arguments,
                            mesh_config_from_args, node_exit_code, open_session, subscribe_edge, zenoh_config)

log = logging.getLogger("swarmtrack.agent")

FINAL_LINGER_S = 30.0       # default: after the run's final step, serve map queries this long, then exit
SHARE_QUEUE_PER_SENDER = 64  # payloads of one sender held between two drains (a step drains them all)
QUEUE_PER_SENDER = 64        # Senses, and operator changes of one kind, of one claimed sender
PEER_MAP_TIMEOUT_S = 0.5    # one map query to a peer when joining late
CONTROL_KINDS = ("mission_weights", "fault_change")




def _sleeps() -> int | None:
    """How often the calling thread has slept so far (voluntary context switches: waits for
    an event, and for the GIL while a callback thread holds it; None where unknown), for the log."""
    try:
        return resource.getrusage(resource.RUSAGE_THREAD).ru_nvcsw
    except (AttributeError, OSError):
        return None


class _Phases:
    """Wall and CPU time of the loop's phases, and the main thread's sleeps, for the end-of-run log."""

    NAMES = ("idle", "wait", "receive", "core", "publish")

    def __init__(self):
        self.wall_s = dict.fromkeys(self.NAMES, 0.0)
        self.cpu_s = dict.fromkeys(self.NAMES, 0.0)
        self.steps = 0
        self.switches = [None, None]  # the main thread's sleeps (wake-ups) at the first and the last step
        self.t, self.c = time.perf_counter(), time.thread_time()

    def mark(self, name: str | None) -> None:
        """The time since the last mark was spent in phase ``name`` (None: in none)."""
        t, c = time.perf_counter(), time.thread_time()
        if name is not None:
            self.wall_s[name] += t - self.t
            self.cpu_s[name] += c - self.c
        self.t, self.c = t, c

    def stepped(self) -> None:
        self.switches[self.steps == 0] = _sleeps()
        self.steps += 1

    def log_totals(self, rs: receive.ReceiveState) -> None:
        n = self.steps
        log.info("%d steps; ms per step (wall/cpu): %s; links %s", n,
                 ", ".join(f"{p} {1e3 * self.wall_s[p] / n:.3f}/{1e3 * self.cpu_s[p] / n:.3f}" for p in self.NAMES),
                 rs.total)
        if rs.delayed_total:
            log.info("%d share(s) delayed by the link model", rs.delayed_total)
        if n > 1 and None not in self.switches:
            log.info("main thread slept %.1f times per step (voluntary context switches: waits for "
                     "messages and for the GIL)", (self.switches[0] - self.switches[1]) / (n - 1))


class AgentNode:
    """The agent's mesh endpoints and its per-step loop."""

    def __init__(self, session: zenoh.Session, scenario: Scenario, agent_id: str, run: str,
                 realtime: bool, stop: threading.Event, linger_s: float = FINAL_LINGER_S,
                 onboard: OnboardConfig | None = None):
        self.session, self.scenario, self.me, self.run = session, scenario, agent_id, run
        realtime = realtime or onboard is not None  # no world: nobody to wait for
        self.realtime, self.stop, self.linger_s = realtime, stop, linger_s
        # replaced whole by the main loop: the map queryable's thread reads one reference
        self.state: AgentState = step.new_state(agent_id, scenario, realtime)
        self.workspace = new_workspace(self.state.core)
        self.wake = threading.Event()
        self.edges = EdgeCounters()
        self.edges_sent: dict | None = None
        self.sense_inbox = SenderQueues(QUEUE_PER_SENDER, self.edges, (receive.WORLD,), self.wake)
        self.control_inbox = SenderQueues(QUEUE_PER_SENDER, self.edges, (receive.OPERATOR,), self.wake)
        share_queues = SenderQueues if onboard is None else StampedQueues
        self.shares = share_queues(SHARE_QUEUE_PER_SENDER, self.edges, self.state.receive.team)
        self.started_s = time.monotonic()
        block = zenoh.CongestionControl.BLOCK
        self.share_pub = session.declare_publisher(keys.share(run, agent_id), congestion_control=block)
        self.cmd_pub = session.declare_publisher(keys.cmd(run, agent_id), congestion_control=block)
        self.edges_pub = session.declare_publisher(keys.edges(run, agent_id), congestion_control=block)
        control_kind = {keys.mission_weights(run): "mission_weights", keys.faults(run): "fault_change"}
        # a peer's token going away ends a wait for its share: same event as the shares
        self.alive = LivelinessWatcher(session, keys.all_alive(run), event=self.shares.event)
        # a stop request (signal, parent gone) must end either wait too (no timed polling)
        threading.Thread(target=self._wake_on_stop, name="stop-wake", daemon=True).start()
        caps = codec.SIZE_CAPS
        if onboard is None:
            sensing = subscribe_edge(session, keys.sense(run, agent_id), self.sense_inbox, "sense", caps["sense"],
                                     claimed_sender)
        else:
            # the detector's reports instead of the world's Senses
            self.reports = StampedQueues(REPORT_QUEUE, self.edges, (agent_id,), self.wake)
            sensing = subscribe_edge(session, keys.detections(run, agent_id), self.reports, "detections",
                                     caps["detections"], claimed_sender)
        self.subs = [
            # own shares would only loop back locally
            subscribe_edge(session, keys.all_shares(run), self.shares, "share", caps["share"], key_sender,
                           allowed_origin=zenoh.Locality.REMOTE),
            sensing,
            *(subscribe_edge(session, key, self.control_inbox, kind, caps[kind], claimed_sender)
              for key, kind in control_kind.items()),
        ]
        self.ports = None if onboard is None else self._onboard_ports(onboard)
        if self.ports is not None:
            self.ports.start()
        self.queryable = session.declare_queryable(keys.map_query(run, agent_id), self._on_map_query)
        # declared last: whoever sees the token can rely on our subscriptions existing
        self.token = session.liveliness().declare_token(keys.alive(run, agent_id))

    def _wake_on_stop(self) -> None:
        self.stop.wait()
        self.wake.set()
        self.shares.event.set()

    def _onboard_ports(self, onboard: OnboardConfig) -> OnboardPorts:
        from agent.ports.mavlink import MavlinkVehicle  # pymavlink: only in this mode

        p = self.state.core.params
        vehicle = MavlinkVehicle(onboard.mavlink, self.state.core.safety, p.limits, p.dt_s, mesh=self._mesh_status)
        sensor = DetectorSensor(self.me, p.camera, self.edges, self.reports)
        return OnboardPorts(self.me, p.dt_s, self.scenario.steps - 1, self.state.receive.team, vehicle, sensor,
                            onboard.start_unix_s)

    def _mesh_status(self) -> tuple[float | None, bool]:
        """When the mesh was last heard (a peer's share, a detector report), and whether
        anything on it is expected: the MAVLink watchdog's (called from its thread)."""
        heard = [t for t in (self.shares.last_s, self.reports.last_s) if t is not None]
        return (max(heard) if heard else None), self.ports.mesh_expected

    def publish_edges(self) -> None:
        """Publish the edge counters (``common.edges``) unless they are the ones sent last."""
        counts = self.edges.snapshot()
        if counts != self.edges_sent:
            self.edges_pub.put(pack_edges(self.me, counts))
            self.edges_sent = counts
            if counts:
                log.info("edges: dropped %d message(s): %s", self.edges.total(), counts)

    def snapshot(self) -> MapSnapshot | None:
        """The knowledge map of the last step done (None before the first)."""
        return step.map_snapshot(self.state)

    def _on_map_query(self, query: zenoh.Query) -> None:
        state = self.state  # one reference: the main loop replaces it whole
        snap = step.map_snapshot(state)
        if snap is None:
            query.reply_err(b"no map yet")
            return
        if "terms" in str(query.parameters):
            snap = dataclasses.replace(snap, cost_terms=cost_terms_of(state.core))
        query.reply(keys.map_query(self.run, self.me), codec.encode(snap))

    # ------------------------------------------------------------------ receive path: decode, then the rules

    def _decoded(self, items: list) -> list:
        """The message of each drained ``(kind, sender, key, payload)``, or None (counted
        malformed for ``(kind, sender)``); the items of one kind decoded together
        (``codec.decode_many``: one batch of checks for a step's shares)."""
        by_kind: dict[str, list[int]] = {}
        for i, item in enumerate(items):
            by_kind.setdefault(item[0], []).append(i)
        msgs: list = [None] * len(items)
        for kind, at in by_kind.items():
            for i, msg in zip(at, codec.decode_many([items[i][3] for i in at], expected_kind=kind)):
                if isinstance(msg, codec.DecodeError):
                    self.edges.add(kind, items[i][1], "malformed")
                    log.debug("malformed %s from %s: %s", kind, items[i][1], msg)
                else:
                    msgs[i] = msg
        return msgs

    def _arrivals(self) -> tuple:
        """The drained shares, decoded: ``(key sender, Share or None, payload size)`` each."""
        items = self.shares.drain()
        if not items:
            return ()
        arrivals = []
        rs = self.state.receive
        for (kind, queue, key, payload), msg in zip(items, self._decoded(items)):
            sender = key_agent(key) or queue  # the rules (and link counters) go by the key
            # our own never come back (remote only): one on our key is someone else's
            if msg is not None and (sender == self.me or receive.share_refused(rs, sender, msg)):
                self.edges.add(kind, queue, "refused")
            arrivals.append((sender, msg, len(payload)))  # the size: the bandwidth model
        return tuple(arrivals)

    def _drain_shares(self) -> None:
        before = self.state.receive.stale
        self.state = step.stash(self.state, self._arrivals(), time.monotonic())
        after = self.state.receive.stale
        if after is not before:  # replays and duplicates: counted at the edge, where outside traffic is
            for sender, n in after.items():
                self.edges.add("share", sender, "stale", n - before.get(sender, 0))

    def _decode_inbox(self, items: list, applies) -> list:
        """Decode a drained inbox of one sender kind; a decoded message ``applies`` refuses is
        counted at the edge as refused (the receive rule counts it in the link stats too)."""
        msgs = self._decoded(items)
        for (kind, sender, _, _), msg in zip(items, msgs):
            if msg is not None and not applies(self.state.receive, msg):
                self.edges.add(kind, sender, "refused")
        return msgs

    def _log_dropped(self, sender: str, before, what: str) -> None:
        after = self.state.receive.links.get(sender)
        if after is not None and after != before:
            log.warning("step %d: dropped %d %s", self.state.receive.step,
                        after.malformed - (before.malformed if before else 0), what)

    def _drain_control(self) -> None:
        items = self.control_inbox.drain()
        if items:
            before = self.state.receive.links.get(receive.OPERATOR)
            self.state = step.stash_control(self.state, self._decode_inbox(items, receive.control_applies))
            self._log_dropped(receive.OPERATOR, before, "operator message(s): malformed, or for a step already begun")

    def _next_sense(self) -> Sense | None:
        if self.ports is not None:
            return self.ports.next_sense(self.state.receive, self.alive.alive())
        items = self.sense_inbox.drain()
        if not items:
            return None
        before = self.state.receive.links.get(receive.WORLD)
        self.state, sense = step.take_sense(self.state, self._decode_inbox(items, receive.sense_applies))
        self._log_dropped(receive.WORLD, before, "Sense message(s): malformed, or not for this agent after its step")
        return sense

    def _gone(self) -> frozenset[str]:
        """The peers whose process was seen alive and is not any more (a peer never seen is
        waited for: the world's roster says it is alive, our watcher may not know yet)."""
        return self.alive.gone()

    def _wait_shares(self, sense: Sense) -> None:
        """The wait rule (module docstring): until no expected peer that is alive lacks its
        share (``agent.step.waiting_for``)."""
        stall_s = self.scenario.comm.share_wait_s
        deadline = time.monotonic() + stall_s
        ev = self.shares.event
        while not self.stop.is_set():
            ev.clear()
            self._drain_shares()
            waiting = step.waiting_for(self.state, sense, self._gone())
            if not waiting:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                log.warning("step %d: no share from %s within the stall limit of %.1f s", sense.header.step,
                            sorted(waiting), stall_s)
                break
            # arrivals since the drain count: nothing is missed between the drain and the wait
            self.shares.wake_when(waiting)
            ev.wait(remaining)
        self.shares.wake_when(None)

    # ------------------------------------------------------------------ loop

    def loop(self) -> int:
        """Until stopped or the run is over: drain, decode, step (``agent.step.step``), publish."""
        phases = _Phases()
        done_by = None  # after the final step: when to exit unless told earlier
        while not self.stop.is_set():
            phases.mark(None)
            self._drain_control()
            sense = self._next_sense()
            if sense is None:
                if done_by is not None and time.monotonic() > done_by:
                    log.info("run over (final step done %.1f s ago): exiting", self.linger_s)
                    break
                self._idle(done_by)
                phases.mark("idle")
                continue
            self._step(sense, phases)
            if sense.final:  # only an accepted Sense: from the world, at the run's last step
                done_by = time.monotonic() + self.linger_s
                self.publish_edges()
            phases.mark("publish")
            phases.stepped()
        if phases.steps:
            self.publish_edges()
            phases.log_totals(self.state.receive)
        return 0

    def _idle(self, done_by: float | None) -> None:
        """Sleep until a Sense, an operator change or a stop request (onboard: the next step's
        time; after the final step: the linger's end at the latest); keep the shares that came."""
        if self.ports is not None:
            timeout_s = self.ports.wait_s(self.state.receive.step)
        else:
            timeout_s = None if done_by is None else max(0.0, done_by - time.monotonic())
        self.wake.wait(timeout_s)
        self.wake.clear()
        self._drain_shares()

    def _step(self, sense: Sense, phases: "_Phases") -> None:
        """The step on ``sense``: wait (lockstep) or adopt a peer's map (late join), step, publish."""
        k = sense.header.step
        phases.mark(None)
        if step.joins_late(self.state, sense):
            self._recover_map(k, sense.roster)
        elif not self.realtime and k > 0:
            self._wait_shares(sense)
        phases.mark("wait")
        inbox = Inbox(sense=sense, shares=self._arrivals(), now_s=time.monotonic())
        phases.mark("receive")
        self.state, out = step.step(self.state, inbox, self.workspace)
        for line in out.log:
            log.info("%s", line)
        phases.mark("core")
        self.share_pub.put(codec.encode(out.share))
        self.cmd_pub.put(codec.encode(out.cmd))
        if self.ports is not None:
            self.ports.command(out.cmd.u_mps2, k)
            if not phases.steps:
                log.info("step %d: first step, %.2f s after the node started", k, time.monotonic() - self.started_s)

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
                snap, malformed = query_map(self.session, self.run, p, PEER_MAP_TIMEOUT_S, counters=self.edges)
                self.state = step.count_malformed(self.state, p, malformed)
                if snap is None:
                    continue
                self.state, verdict = step.offer_map(self.state, p, snap, k)
                if verdict == "unusable":
                    self.edges.add("map", p, "refused")
                    log.warning("step %d: map of %s not usable (region %r, shape %s)", k, p, snap.region,
                                snap.knowledge.shape)
                    continue
                if verdict != "adopted":
                    continue
                log.info("step %d: joined late: recovered the knowledge map of step %d from %s (digest %s)",
                         k, snap.map_step, p, snap.digest)
                return
            self.stop.wait(0.02)
        log.warning("step %d: joined late and found no peer map of step %d: starting from an empty map", k, k - 1)

    def close(self) -> None:
        if self.ports is not None:
            self.ports.close()
        self.token.undeclare()
        for sub in self.subs:
            sub.undeclare()
        self.alive.close()
        self.queryable.undeclare()


def step_imports(scenario: Scenario) -> tuple[str, ...]:
    """The modules this scenario's agent steps import on first use: the blur's
    (``agent.knowledge.decay_imports``: scipy.fft for wide kernels, scipy.ndimage for middle
    ones, nothing for the thesis's narrow one) and, without camera identities, the assignment's
    (scipy.optimize). Only those are preloaded: every module the fork server imports is
    resident in each agent forked from it (docs/benchmarks.md has what preloading all three
    costs)."""
    names = {m for r in scenario.regions for m in decay_imports(r.to_grid(), scenario.knowledge)}
    if not scenario.agents.camera.identities:
        names.add("scipy.optimize")
    return tuple(sorted(names))


def warm_up(scenario_path: str | Path) -> None:
    """Build what every agent of this scenario builds alike when it starts -- the core's
    per-process caches (``agent.core.new_core``: e.g. the controller's repulsion fit, tens of
    milliseconds) and the modules its steps import on first use (:func:`step_imports`) -- so
    that agents forked afterwards (``experiments.run.forkserver``) share them instead of each
    building them again. Opens no session and starts no thread."""
    import importlib

    scenario = load_scenario(Path(scenario_path))
    for name in step_imports(scenario):
        importlib.import_module(name)
    new_workspace(new_core(scenario.agent_ids()[0], scenario))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m agent",
        description="swarmtrack agent process: one UAV's knowledge map, target filters and controller.",
        epilog="example: python -m agent --id uav_3 --run r1 --scenario runs/r1/scenario.toml "
               "--connect tcp/127.0.0.1:7447; python -m agent --print-systemd-unit [options] prints a "
               "systemd unit that runs the agent with those options",
        allow_abbrev=False)
    p.add_argument("--id", required=True, dest="agent_id", help="agent id, e.g. uav_3")
    p.add_argument("--run", required=True, help="run id (key prefix swarmtrack/<run>/...)")
    p.add_argument("--scenario", required=True, type=Path, help="resolved scenario TOML")
    p.add_argument("--realtime", action="store_true", help="step on each Sense; wait for nobody")
    p.add_argument("--loss", type=float, default=None, help="override the scenario's comm.loss")
    p.add_argument("--linger-s", type=float, default=FINAL_LINGER_S,
                   help="after the run's final step, answer map queries this long, then exit")
    p.add_argument("--log-level", default="INFO")
    g = p.add_argument_group("onboard: a vehicle through its autopilot (agent.ports.vehicle, agent.ports.mavlink)")
    g.add_argument("--vehicle", choices=VEHICLES, default="world",
                   help="vehicle port: the simulated world over the mesh (default) or MAVLink (realtime, no world)")
    g.add_argument("--sensor", choices=SENSORS, default=None,
                   help="sensor port: the world's Sense (with --vehicle world) or the onboard detector's "
                        "DetectionReports on swarmtrack/<run>/agent/<id>/detections (default with --vehicle mavlink)")
    g.add_argument("--mavlink", default=None, metavar="URL",
                   help="pymavlink connection: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial "
                        "device such as /dev/ttyACM0")
    g.add_argument("--mavlink-baud", type=int, default=57600, help="serial baud rate")
    g.add_argument("--mavlink-timeout-s", type=float, default=1.0,
                   help="stop sending setpoints when the vehicle's state, the mesh or the agent's loop is "
                        "silent this long (the autopilot's failsafe takes over); resume when fresh")
    g.add_argument("--setpoint", choices=SETPOINT_KINDS, default="accel",
                   help="SET_POSITION_TARGET_LOCAL_NED as acceleration (type mask 3135) or velocity (3527)")
    g.add_argument("--setpoint-hz", type=float, default=10.0, help="rate at which the setpoint is (re)sent")
    g.add_argument("--origin-m", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"),
                   help="scenario coordinates of the NED origin (x east, y north)")
    g.add_argument("--position", choices=POSITION_SOURCES, default="local",
                   help="own state from LOCAL_POSITION_NED or from GLOBAL_POSITION_INT and --home-deg")
    g.add_argument("--home-deg", type=float, nargs=2, default=None, metavar=("LAT", "LON"),
                   help="home (at --origin-m) for --position global, in degrees")
    g.add_argument("--arm", action="store_true", help="arm the vehicle (off: the pilot's decision)")
    g.add_argument("--set-mode", action="store_true",
                   help="switch the vehicle to OFFBOARD (PX4) / GUIDED (ArduPilot) (off: the pilot's decision)")
    g.add_argument("--mavlink-system-id", type=int, default=1, help="our MAVLink system id")
    g.add_argument("--mavlink-component-id", type=int, default=191, help="our MAVLink component id")
    g.add_argument("--epoch-s", type=float, default=None,
                   help="wall-clock time of step 0 (give a team and its stand-ins the same; default: now)")
    add_mesh_arguments(p)
    add_lifecycle_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return node_exit_code("python -m agent", lambda: _main(args))


def onboard_config(args: argparse.Namespace) -> OnboardConfig | None:
    """The onboard ports the options ask for (None: the world), or SystemExit naming the option."""
    sensor = args.sensor or ("world" if args.vehicle == "world" else "detector")
    if args.vehicle == "world":
        if sensor != "world":
            raise SystemExit("--sensor detector needs a vehicle port: add --vehicle mavlink --mavlink URL")
        if args.mavlink is not None:
            raise SystemExit("--mavlink is for --vehicle mavlink (the default vehicle is the simulated world)")
        return None
    if sensor != "detector":
        raise SystemExit("--vehicle mavlink has no world: its sensor is the onboard detector (--sensor detector)")
    if args.mavlink is None or args.mavlink.startswith("<"):
        raise SystemExit("--vehicle mavlink needs --mavlink URL (e.g. udpout:127.0.0.1:14540 or /dev/ttyACM0)")
    try:
        cfg = MavlinkConfig(url=args.mavlink, baud=args.mavlink_baud, timeout_s=args.mavlink_timeout_s,
                            setpoint=args.setpoint, setpoint_hz=args.setpoint_hz, origin_m=tuple(args.origin_m),
                            position=args.position, home_deg=tuple(args.home_deg) if args.home_deg else None,
                            arm=args.arm, set_mode=args.set_mode, system_id=args.mavlink_system_id,
                            component_id=args.mavlink_component_id)
        return OnboardConfig(mavlink=cfg, sensor=sensor, start_unix_s=args.epoch_s)
    except ValueError as exc:
        raise SystemExit(f"python -m agent: {exc}") from None


def check_options(args: argparse.Namespace, files: bool = True
                  ) -> tuple[Scenario | None, OnboardConfig | None, MeshConfig]:
    """Everything ``python -m agent`` checks before it opens anything: the scenario (its team,
    ``--loss``), the ids, ``--linger-s``, ``--tls-name``, the onboard ports and the mesh (the
    endpoints, TLS's ``tls/`` endpoints and files, a client's router, the ``--zenoh-config`` file).

    With ``files=False`` only what the options alone decide, for a command line that will run
    elsewhere (``agent.ports.service``: a unit for a vehicle): no file is read, so the scenario's own
    checks and a ``--zenoh-config`` file's settings are left for the start; the scenario is
    then None. Raises SystemExit, ScenarioError, MeshConfigError or ValueError naming the option.
    """
    scenario = None
    if files:
        scenario = load_scenario(args.scenario)
        if args.loss is not None:
            scenario = scenario.with_overrides(loss=args.loss)
    elif args.loss is not None:
        parse_scenario({}).with_overrides(loss=args.loss)
    try:
        keys.alive(args.run, args.agent_id)  # validates both ids before anything opens
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    if not args.linger_s >= 0:
        raise SystemExit(f"--linger-s must be a number of seconds >= 0 (got {args.linger_s!r})")
    if scenario is not None and args.agent_id not in scenario.agent_ids():
        raise SystemExit(f"agent id {args.agent_id!r} is not in the scenario's team {scenario.agent_ids()}")
    # the access rules know an agent by its certificate's name: it must be its id
    if args.tls_dir is not None and args.tls_name is None:
        args.tls_name = args.agent_id
    if args.tls_name is not None and args.tls_name != args.agent_id:
        raise MeshConfigError(f"--tls-name {args.tls_name!r} is not this agent's id {args.agent_id!r}: the router "
                              "would drop everything it sends (give the agent its own certificate, or leave "
                              "--tls-name out: it defaults to --id)")
    onboard = onboard_config(args)
    if files:
        mesh = mesh_config_from_args(args)
        zenoh_config(mesh)
    else:  # the options alone: the files are the vehicle's
        mesh = mesh_config_from_args(argparse.Namespace(**{**vars(args), "zenoh_config": None}))
        if args.zenoh_config is None:
            zenoh_config(dataclasses.replace(mesh, tls=None))
    return scenario, onboard, mesh


def _main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level,
                        format=f"%(asctime)s {args.agent_id} %(levelname)s %(message)s")
    scenario, onboard, mesh = check_options(args)
    stop = stop_event(args.exit_with_parent)
    with open_session(mesh) as session:
        node = AgentNode(session, scenario, args.agent_id, args.run, args.realtime, stop, linger_s=args.linger_s,
                         onboard=onboard)
        try:
            return node.loop()
        finally:
            node.close()
