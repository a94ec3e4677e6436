"""``swarmtrack sim-vehicle``: a stand-in vehicle for the agent's MAVLink port (the test double).

No PX4 or ArduPilot SITL can be had on these machines, so this process plays one: a point-mass
"autopilot" that speaks MAVLink 2 (pymavlink) on a UDP port, with its own targets and a
simulated onboard detector that publishes on the mesh.

MAVLink (system 1, component 1)
-------------------------------
- ``HEARTBEAT`` at 1 Hz as PX4 (default: autopilot ``MAV_AUTOPILOT_PX4``, custom mode OFFBOARD,
  main mode 6 << 16) or ArduPilot (``--autopilot ardupilot``: ``MAV_AUTOPILOT_ARDUPILOTMEGA``,
  copter custom mode GUIDED = 4); type quadrotor; armed unless ``--require-arm``. With each
  heartbeat, ``NAMED_VALUE_INT`` ``sp_applied`` and ``sp_ignored`` (the setpoint counters).
- ``LOCAL_POSITION_NED`` at 10 Hz, stamped with the vehicle clock (``time_boot_ms``: the
  simulated time since the process started, advanced in ticks of :data:`TICK_S`).
- ``SET_POSITION_TARGET_LOCAL_NED`` in ``MAV_FRAME_LOCAL_NED`` with type mask
  :data:`MASK_ACCELERATION` (3135), :data:`MASK_VELOCITY` (3527) or :data:`MASK_POSITION`
  (3576) is applied (in OFFBOARD/GUIDED mode, and armed); any other mask or frame, or a setpoint
  while not in that mode or disarmed, is ignored and counted by reason. A setpoint holds until
  a newer one comes; :data:`SETPOINT_TIMEOUT_S` (0.5 s, ``--setpoint-timeout-s``) after the last
  one the vehicle brakes to a stop (velocity 0 at full deceleration), as an autopilot's
  offboard-loss failsafe would.
- ``COMMAND_LONG`` is acknowledged (``COMMAND_ACK``): ``MAV_CMD_COMPONENT_ARM_DISARM`` and
  ``MAV_CMD_DO_SET_MODE`` (param2: the custom mode; PX4's main mode number) are accepted,
  anything else is unsupported. ``SET_MODE`` changes the custom mode too.

Frames: NED is x north, y east, z down; the scenario's x is east and y north. So a scenario
state ``[x, y, vx, vy]`` is sent as NED ``(x=y, y=x, vx=vy, vy=vx)``, ``z = -altitude``, and a
NED setpoint ``(x_n, y_e)`` means the scenario point ``(y_e, x_n)`` (:func:`ned_of`,
:func:`scenario_of`). The agent's MAVLink adapter uses the same mapping.

Point mass: each tick the setpoint becomes an acceleration (:func:`commanded_accel`:
acceleration as given; velocity reached as fast as the acceleration bound allows; position
approached on a braking-distance speed profile), applied by ``common.motion.step`` with the
agent's limits of the scenario (``world.truth.agent_limits``: speed, acceleration, walls of
its region). It starts at rest where the world would have started that agent.

Targets and camera: the world's pure core (``world.core``) on a world of this one vehicle,
from the scenario's seed with the world's own streams (``world.core.world_streams``), so
every stand-in of a run has the same targets at the same step. Step ``k`` happens at the
wall-clock time ``epoch_s + k * dt_s`` (``--epoch-s``, given by the launcher to all stand-ins
of a run; default: the start of this process): the vehicle's current state is sensed by the
scenario's camera (``world.camera`` through the core: detection probability, false alarms,
identities as the scenario says), then the targets advance. A stand-in that starts late
steps the missed steps silently (same targets, nothing published).

Mesh (``common.session``): per step a ``DetectionReport`` for the agent on
``keys.detections(run, id)`` (sender the agent's id, step ``k``, ``t_s`` the vehicle clock
at exposure, frame ``map`` or ``--frame camera``), and for the recorder a ``Truth`` of step
``k`` on ``keys.truth(run)`` from sender ``sim_<id>`` (:data:`SIM_PREFIX`): this vehicle's
state, the targets present, its footprint, roster ``(id,)``, ``silent`` ``(id,)`` when the
vehicle was braking for want of setpoints, and its detections' truth. The recorder's reading
(``experiments.run.recorder.load_records``) merges the stand-ins' Truths of one step into one.
Once its agent's first MAVLink message came (the link is up; a heartbeat goes back at once),
it declares the liveliness token ``keys.alive(run, "sim_<id>")``: the launcher waits for it.

It stops on SIGTERM/SIGINT (``common.lifecycle``), with ``--exit-with-parent`` when its
starter ends, and by itself ``--linger-s`` after the scenario's last step.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from common import codec, keys
from common.config import Scenario, load_scenario
from common.lifecycle import add_lifecycle_arguments, stop_event
from common.messages import Header
from common.motion import MotionLimits, clamp_input, step as motion_step
from common.session import add_mesh_arguments, declare_publisher, mesh_config_from_args, node_exit_code, open_session
from experiments.run.recorder import STAND_IN_PREFIX
from world import camera as world_camera
from world import core as world_core
from world.truth import agent_limits

log = logging.getLogger("swarmtrack.sim_vehicle")

TICK_S = 0.02                 # physics tick of the point mass (the vehicle clock advances by it)
TELEMETRY_PERIOD_S = 0.1      # LOCAL_POSITION_NED at 10 Hz
HEARTBEAT_PERIOD_S = 1.0
SETPOINT_TIMEOUT_S = 0.5      # no setpoint for this long: brake
POSITION_TAU_S = 1.0          # position mode: close the last metres at distance / tau
MAX_CATCH_UP_TICKS = 50       # ticks run at once after a stall (1 s); beyond, the clock jumps
DEFAULT_ALTITUDE_M = 20.0
FINAL_LINGER_S = 10.0
SIM_PREFIX = STAND_IN_PREFIX   # a stand-in's Truth sender: sim_<agent id>

# SET_POSITION_TARGET_LOCAL_NED type masks (bits set = ignored fields; yaw and yaw rate ignored)
MASK_ACCELERATION = 3135      # afx, afy, afz used
MASK_VELOCITY = 3527          # vx, vy, vz used
MASK_POSITION = 3576          # x, y, z used
MODE_OF_MASK = {MASK_ACCELERATION: "acceleration", MASK_VELOCITY: "velocity", MASK_POSITION: "position"}

MAV_FRAME_LOCAL_NED = 1
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128


@dataclass(frozen=True)
class Autopilot:
    """What the heartbeat says and which custom mode follows setpoints."""

    name: str
    mav_autopilot: int        # MAV_AUTOPILOT_*
    offboard_mode: int        # the custom mode in which setpoints are followed


AUTOPILOTS = {
    "px4": Autopilot("px4", 12, 6 << 16),      # MAV_AUTOPILOT_PX4, main mode OFFBOARD
    "ardupilot": Autopilot("ardupilot", 3, 4),  # MAV_AUTOPILOT_ARDUPILOTMEGA, copter GUIDED
}


@dataclass(frozen=True)
class Setpoint:
    """One accepted setpoint, in the scenario's axes.

    Attributes
    ----------
    mode : "acceleration", "velocity" or "position"
    value : tuple of 2 floats
        m/s^2, m/s or m (scenario x = east, y = north).
    received_s : float
        Vehicle clock at arrival.
    """

    mode: str
    value: tuple[float, float]
    received_s: float


# --------------------------------------------------------------------------- pure parts


def ned_of(state) -> tuple[float, float, float, float]:
    """NED ``(x north, y east, vx north, vy east)`` of a scenario state ``[x, y, vx, vy]`` (shape (4,))."""
    x, y, vx, vy = (float(v) for v in state)
    return y, x, vy, vx


def scenario_of(north: float, east: float) -> tuple[float, float]:
    """The scenario ``(x, y)`` of a NED horizontal pair (position, velocity or acceleration)."""
    return float(east), float(north)


def setpoint_of(type_mask: int, frame: int, msg_fields: dict, received_s: float) -> tuple[Setpoint | None, str]:
    """The setpoint a ``SET_POSITION_TARGET_LOCAL_NED`` carries, or ``(None, reason)``.

    ``msg_fields``: its ``x, y, vx, vy, afx, afy`` (NED). Reasons: ``mask`` (not one of the three
    type masks), ``frame`` (not ``MAV_FRAME_LOCAL_NED``), ``not_finite``.
    """
    mode = MODE_OF_MASK.get(int(type_mask))
    if mode is None:
        return None, "mask"
    if int(frame) != MAV_FRAME_LOCAL_NED:
        return None, "frame"
    north, east = {"acceleration": ("afx", "afy"), "velocity": ("vx", "vy"), "position": ("x", "y")}[mode]
    value = scenario_of(msg_fields[north], msg_fields[east])
    if not all(math.isfinite(v) for v in value):
        return None, "not_finite"
    return Setpoint(mode, value, float(received_s)), ""


def commanded_accel(state: np.ndarray, setpoint: Setpoint | None, limits: MotionLimits, tick_s: float) -> np.ndarray:
    """The point mass's acceleration for one tick (shape (2,), clamped to ``limits.max_accel_mps2``).

    ``setpoint`` None: brake (velocity 0). Velocity: the setpoint's velocity as fast as the bound
    allows (``u = (v_sp - v) / tick``, clamped). Position: a velocity toward the point of at most
    ``min(max_speed, sqrt(a_max d), d / POSITION_TAU_S)`` at distance ``d`` (stops without
    overshoot at the bound), reached likewise.
    """
    s = np.asarray(state, dtype=float)
    a_max = limits.max_accel_mps2
    if setpoint is not None and setpoint.mode == "acceleration":
        return clamp_input(np.array(setpoint.value, dtype=float), a_max)
    if setpoint is None:
        v_des = np.zeros(2)
    elif setpoint.mode == "velocity":
        v_des = np.array(setpoint.value, dtype=float)
    else:
        d = np.array(setpoint.value, dtype=float) - s[:2]
        dist = float(np.hypot(d[0], d[1]))
        # v = min(v_max, sqrt(a_max d), d / tau) toward the point: half the braking-distance speed
        speed = min(limits.max_speed_mps, math.sqrt(a_max * dist), dist / POSITION_TAU_S)
        v_des = d * (speed / dist) if dist > 0 else np.zeros(2)
    # u = (v_des - v) / tick, clamped to |u| <= a_max
    return clamp_input((v_des - s[2:]) / tick_s, a_max)


def vehicle_tick(state: np.ndarray, setpoint: Setpoint | None, limits: MotionLimits, tick_s: float) -> np.ndarray:
    """The point mass one tick later (shape (4,)): eq. 3.10 with the agent's limits."""
    return motion_step(state, commanded_accel(state, setpoint, limits, tick_s), tick_s, limits)


# --------------------------------------------------------------------------- the process


@dataclass
class Counters:
    """What the stand-in did (logged at exit; the setpoint totals also go out over MAVLink)."""

    applied: dict[str, int]
    ignored: dict[str, int]
    commands: int = 0
    telemetry: int = 0
    heartbeats: int = 0
    steps_published: int = 0
    steps_skipped: int = 0

    @classmethod
    def new(cls) -> "Counters":
        return cls(applied=dict.fromkeys(MODE_OF_MASK.values(), 0), ignored={})


class SimVehicle:
    """One stand-in vehicle: a MAVLink connection, the point mass, the world core of its targets,
    and (when ``session`` is given) its publishers."""

    def __init__(self, mav, scenario: Scenario, agent_id: str, *, run: str, session, autopilot: Autopilot,
                 require_arm: bool, epoch_s: float, setpoint_timeout_s: float = SETPOINT_TIMEOUT_S,
                 frame: str = "map", altitude_m: float = DEFAULT_ALTITUDE_M, stop: threading.Event | None = None):
        self.mav, self.sc, self.me, self.run_id = mav, scenario, agent_id, run
        self.autopilot, self.require_arm = autopilot, require_arm
        self.epoch_s, self.setpoint_timeout_s = epoch_s, setpoint_timeout_s
        self.frame, self.altitude_m = frame, altitude_m
        self.stop = stop or threading.Event()
        self.limits = agent_limits(scenario, agent_id)
        self.streams = world_core.world_streams(scenario)
        self.world = world_core.new_world(scenario, self.streams.init, realtime=True)
        self.state = np.array(self.world.truth.agents[agent_id], dtype=float)
        self.armed = not require_arm
        self.custom_mode = autopilot.offboard_mode
        self.setpoint: Setpoint | None = None
        self.counters = Counters.new()
        self.clock_s = 0.0            # vehicle clock (simulated seconds since start)
        self.next_step = 0
        self.sim_id = f"{SIM_PREFIX}{agent_id}"
        keys.validate_id(self.sim_id, "stand-in id")
        self.truth_pub = self.report_pub = None
        self.session, self.token = session, None
        self.linked = False           # the agent heard from (MAVLink link up)
        if session is not None:
            self.truth_pub = declare_publisher(session, keys.truth(run))
            self.report_pub = declare_publisher(session, keys.detections(run, agent_id))

    # ---------------------------------------------------------------- MAVLink in

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg)
        elif kind == "COMMAND_LONG":
            self._on_command(msg)
        elif kind == "SET_MODE":
            self.custom_mode = int(msg.custom_mode)
            log.info("mode set to custom mode %d (SET_MODE)", self.custom_mode)

    def _ignore(self, reason: str) -> None:
        self.counters.ignored[reason] = self.counters.ignored.get(reason, 0) + 1
        total = sum(self.counters.ignored.values())
        if total & (total - 1) == 0:  # 1, 2, 4, ...: say it, without flooding the log
            log.warning("setpoint ignored (%s); ignored so far: %s", reason, self.counters.ignored)

    def _on_setpoint(self, msg) -> None:
        fields = {name: float(getattr(msg, name)) for name in ("x", "y", "vx", "vy", "afx", "afy")}
        sp, reason = setpoint_of(msg.type_mask, msg.coordinate_frame, fields, self.clock_s)
        if sp is None:
            self._ignore(f"{reason}_{msg.type_mask}" if reason == "mask" else reason)
            return
        if not self.armed:
            self._ignore("disarmed")
            return
        if self.custom_mode != self.autopilot.offboard_mode:
            self._ignore("mode")
            return
        self.setpoint = sp
        self.counters.applied[sp.mode] += 1

    def _on_command(self, msg) -> None:
        self.counters.commands += 1
        cmd = int(msg.command)
        result = 0  # MAV_RESULT_ACCEPTED
        if cmd == MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = float(msg.param1) >= 0.5
            if not self.armed:
                self.setpoint = None
            log.info("%s (COMMAND_LONG)", "armed" if self.armed else "disarmed")
        elif cmd == MAV_CMD_DO_SET_MODE:
            main = int(msg.param2)
            self.custom_mode = main << 16 if self.autopilot.name == "px4" else main
            log.info("mode set to custom mode %d (DO_SET_MODE)", self.custom_mode)
        else:
            result = 3  # MAV_RESULT_UNSUPPORTED
        self.mav.mav.command_ack_send(cmd, result)

    def drain(self) -> None:
        while True:
            msg = self.mav.recv_match(blocking=False)
            if msg is None:
                return
            if msg.get_type() != "BAD_DATA":
                if not self.linked:
                    self._on_link()
                self._handle(msg)

    def _on_link(self) -> None:
        """The agent's first message: we now know where to send (``udpin`` learns the address
        from it). A heartbeat at once (the agent takes states only from a vehicle whose heartbeat
        it saw: no waiting for the 1 Hz one), and our liveliness token ``alive(run, sim_<id>)``:
        the launcher starts the run once every stand-in has its link (peers' rosters take only
        team ids, so the token is no peer to them)."""
        self.linked = True
        log.info("MAVLink link up (the agent is heard)")
        self.send_heartbeat()
        if self.session is not None:
            self.token = self.session.liveliness().declare_token(keys.alive(self.run_id, self.sim_id))

    # ---------------------------------------------------------------- MAVLink out

    def _boot_ms(self) -> int:
        return int(round(self.clock_s * 1000.0)) & 0xFFFFFFFF

    def send_heartbeat(self) -> None:
        m = self.mav.mav
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= MAV_MODE_FLAG_SAFETY_ARMED
        # type MAV_TYPE_QUADROTOR (2), system status MAV_STATE_ACTIVE (4) / STANDBY (3)
        m.heartbeat_send(2, self.autopilot.mav_autopilot, base, self.custom_mode, 4 if self.armed else 3)
        m.named_value_int_send(self._boot_ms(), b"sp_applied", sum(self.counters.applied.values()))
        m.named_value_int_send(self._boot_ms(), b"sp_ignored", sum(self.counters.ignored.values()))
        self.counters.heartbeats += 1

    def send_telemetry(self) -> None:
        north, east, vn, ve = ned_of(self.state)
        self.mav.mav.local_position_ned_send(self._boot_ms(), north, east, -self.altitude_m, vn, ve, 0.0)
        self.counters.telemetry += 1

    # ---------------------------------------------------------------- physics and steps

    def braking(self) -> bool:
        sp = self.setpoint
        return sp is None or self.clock_s - sp.received_s > self.setpoint_timeout_s

    def tick(self) -> None:
        """One physics tick of the point mass (the vehicle clock advances by :data:`TICK_S`)."""
        self.state = vehicle_tick(self.state, None if self.braking() else self.setpoint, self.limits, TICK_S)
        self.clock_s += TICK_S

    def step(self, publish: bool) -> None:
        """Step ``self.next_step``: sense with the camera, close the world step, publish."""
        k = self.next_step
        ws = replace(self.world, truth=replace(self.world.truth, agents={self.me: self.state.copy()}))
        ws, senses = world_core.sense(ws, (self.me,), self.streams.cameras)
        sense = senses[self.me]
        ws, truth = world_core.advance(ws, (self.me,), self.streams.truth)
        self.world = ws
        self.next_step = k + 1
        if not publish:
            self.counters.steps_skipped += 1
            return
        report = world_camera.detection_report(self.me, k, self.clock_s, sense.footprint, sense.detections,
                                               frame=self.frame)
        truth = replace(truth, header=Header(self.sim_id, k, k * self.sc.dt_s),
                        silent=(self.me,) if self.braking() else ())
        if self.report_pub is not None:
            self.report_pub.put(codec.encode(report))
            self.truth_pub.put(codec.encode(truth))
        self.counters.steps_published += 1

    def run(self, linger_s: float = FINAL_LINGER_S) -> int:
        """The realtime loop until stopped, or ``linger_s`` after the scenario's last step."""
        dt_s, steps = self.sc.dt_s, self.sc.steps
        t_start = time.monotonic()
        next_telemetry = next_heartbeat = 0.0
        done_at = None
        while not self.stop.is_set():
            self.drain()
            behind = int((time.monotonic() - t_start - self.clock_s) / TICK_S)
            if behind > MAX_CATCH_UP_TICKS:  # a stall: the clock jumps (the vehicle coasted unseen)
                log.warning("vehicle clock %.1f s behind: skipping ahead", behind * TICK_S)
                self.clock_s += (behind - MAX_CATCH_UP_TICKS) * TICK_S
                behind = MAX_CATCH_UP_TICKS
            for _ in range(max(0, behind)):
                self.tick()
                if self.clock_s >= next_heartbeat:
                    self.send_heartbeat()
                    next_heartbeat += HEARTBEAT_PERIOD_S
                if self.clock_s >= next_telemetry:
                    self.send_telemetry()
                    next_telemetry += TELEMETRY_PERIOD_S
            now = time.time()
            while self.next_step < steps and now >= self.epoch_s + self.next_step * dt_s:
                late = now >= self.epoch_s + (self.next_step + 1) * dt_s
                self.step(publish=not late)
                if self.next_step == steps:
                    done_at = time.monotonic()
                    log.info("last step %d done", steps - 1)
            if done_at is not None and time.monotonic() - done_at > linger_s:
                log.info("run over (last step done %.1f s ago): exiting", linger_s)
                break
            self.stop.wait(max(0.0, t_start + self.clock_s + TICK_S - time.monotonic()))
        c = self.counters
        log.info("%d steps published, %d skipped (started late); setpoints applied %s, ignored %s; %d commands; "
                 "%d LOCAL_POSITION_NED, %d heartbeats", c.steps_published, c.steps_skipped, c.applied, c.ignored,
                 c.commands, c.telemetry, c.heartbeats)
        return 0


# --------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarmtrack sim-vehicle", allow_abbrev=False,
        description="A stand-in vehicle: a point-mass autopilot speaking MAVLink 2 on UDP, with its own "
                    "targets and a simulated detector publishing the agent's DetectionReports on the mesh.",
        epilog="example: swarmtrack sim-vehicle --id uav_0 --mavlink udpin:127.0.0.1:14540 --scenario "
               "runs/r1/scenario.toml --run r1 --connect tcp/127.0.0.1:7447   (then: python -m agent --id uav_0 "
               "--vehicle mavlink --mavlink udpout:127.0.0.1:14540 ...)")
    p.add_argument("--id", required=True, dest="agent_id", help="the agent this vehicle carries, e.g. uav_0")
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="pymavlink connection, e.g. udpin:127.0.0.1:14540 (the agent connects with udpout:)")
    p.add_argument("--scenario", required=True, type=Path, help="scenario TOML (the run folder's scenario.toml)")
    p.add_argument("--run", required=True, help="run id (key prefix swarmtrack/<run>/...)")
    p.add_argument("--autopilot", choices=sorted(AUTOPILOTS), default="px4", help="what the heartbeat says (px4)")
    p.add_argument("--require-arm", action="store_true",
                   help="start disarmed and follow setpoints only once armed (COMMAND_LONG 400)")
    p.add_argument("--epoch-s", type=float, default=None,
                   help="wall-clock time (Unix seconds) of step 0, the same for every stand-in of a run "
                        "(default: now)")
    p.add_argument("--setpoint-timeout-s", type=float, default=SETPOINT_TIMEOUT_S,
                   help=f"brake when no setpoint came for this long (default {SETPOINT_TIMEOUT_S})")
    p.add_argument("--frame", choices=("map", "camera"), default="map",
                   help="frame of the published detections (default map)")
    p.add_argument("--altitude-m", type=float, default=DEFAULT_ALTITUDE_M, help="reported altitude (z = -alt)")
    p.add_argument("--linger-s", type=float, default=FINAL_LINGER_S,
                   help="after the scenario's last step, keep flying this long, then exit")
    p.add_argument("--log-level", default="INFO")
    add_mesh_arguments(p)
    add_lifecycle_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return node_exit_code("swarmtrack sim-vehicle", lambda: _main(args))


def _main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=args.log_level, format=f"%(asctime)s sim_{args.agent_id} %(levelname)s %(message)s")
    scenario = load_scenario(args.scenario)
    keys.detections(args.run, args.agent_id)  # validates both ids before anything opens
    if args.agent_id not in scenario.agent_ids():
        raise SystemExit(f"--id {args.agent_id!r} is not in the scenario's team {scenario.agent_ids()}")
    for name in ("setpoint_timeout_s", "linger_s"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            raise SystemExit(f"--{name.replace('_', '-')} must be a number of seconds >= 0 (got {value!r})")
    stop = stop_event(args.exit_with_parent)
    os.environ.setdefault("MAVLINK20", "1")  # before pymavlink.mavutil is imported: MAVLink 2
    from pymavlink import mavutil

    mav = mavutil.mavlink_connection(args.mavlink, source_system=1, source_component=1)
    try:
        with open_session(mesh_config_from_args(args)) as session:
            vehicle = SimVehicle(mav, scenario, args.agent_id, run=args.run, session=session,
                                 autopilot=AUTOPILOTS[args.autopilot], require_arm=args.require_arm,
                                 epoch_s=time.time() if args.epoch_s is None else args.epoch_s,
                                 setpoint_timeout_s=args.setpoint_timeout_s, frame=args.frame,
                                 altitude_m=args.altitude_m, stop=stop)
            log.info("MAVLink on %s as %s; step 0 at %.3f (dt %.3f s, %d steps)", args.mavlink, args.autopilot,
                     vehicle.epoch_s, scenario.dt_s, scenario.steps)
            return vehicle.run(linger_s=args.linger_s)
    finally:
        mav.close()


if __name__ == "__main__":
    raise SystemExit(main())
