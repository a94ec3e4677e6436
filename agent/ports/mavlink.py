"""The MAVLink vehicle port: the agent flies a PX4 or ArduPilot vehicle through its autopilot.

Two parts. The pure helpers at the top (no pymavlink, no I/O) decide everything: frames,
type masks, the geofence, the link watchdog, the mode names. :class:`MavlinkVehicle` below
is the I/O around them: one thread that owns the pymavlink connection (UDP or serial),
receives the vehicle's HEARTBEAT and LOCAL_POSITION_NED (or GLOBAL_POSITION_INT), sends our
HEARTBEAT at 1 Hz and re-sends the agent's current setpoint at ``setpoint_hz``. pymavlink is
imported only when a :class:`MavlinkVehicle` is made (``MAVLINK20=1`` set first: MAVLink 2).

Frames (stated; tested in tests/test_mavlink.py)
------------------------------------------------
MAVLink's local frame is NED: x north, y east, z down, from the autopilot's local origin.
The scenario's frame (thesis) is x east, y north. With ``origin_m = (ox, oy)`` the scenario
coordinates of the NED origin::

    x = y_ned + ox      y = x_ned + oy      vx = vy_ned      vy = vx_ned

and back ``x_ned = y - oy, y_ned = x - ox``; an input ``(ux, uy)`` goes out as
``afx = uy`` (north), ``afy = ux`` (east), ``afz = 0``. Altitude is the pilot's: z is never
commanded (``vz = afz = 0``).

GLOBAL_POSITION_INT (``position = "global"``) is mapped to NED metres from ``home`` (lat, lon
in degrees, the point at ``origin_m``) by the equirectangular projection with the WGS-84
radii of curvature at the home latitude ``phi0`` (meridian ``M``, prime vertical ``N``)::

    north = (lat - lat0) M(phi0)      east = (lon - lon0) N(phi0) cos(phi0)

Its error against the exact local tangent plane (WGS-84 ECEF -> ENU) grows with the square
of the distance ``d`` from home, about ``d^2 |tan phi0| / (2 R)``: at latitudes up to 60
degrees at most 0.04 m within 500 m, 0.15 m within 1 km, 0.95 m within 2.5 km, 3.8 m within
5 km (tests/test_mavlink.py checks the first three); beyond a few km use LOCAL_POSITION_NED.

Setpoints
---------
SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED (1), either

- acceleration (``setpoint = "accel"``, the default): ``type_mask`` :data:`TYPE_MASK_ACCEL`
  = 3135 (position, velocity, yaw and yaw rate ignored; ``afx, afy, afz``), or
- velocity (``setpoint = "velocity"``): :data:`TYPE_MASK_VELOCITY` = 3527 (position,
  acceleration, yaw and yaw rate ignored; ``vx, vy, vz``).

Geofence (every setpoint, every time it is sent)
------------------------------------------------
The agent's input already passed the safety layer at its step's state (zones, border and
peers). Each time the I/O thread sends it (re-sent at ``setpoint_hz`` between steps, with the
vehicle's newest state), it passes ``agent.control.safety.filter_input`` again, against the region's
zones and border, at that newest state: the input sent is admissible, i.e. held for one step
``dt_s`` and followed by full braking it keeps ``safety.margin_m`` inside the region and out
of every zone. In velocity mode the velocity sent is that of the admissible polyline's next
state, ``v' = v + u dt`` (speed-bounded), so the braking segment from where the vehicle gets
with it is clear too (:func:`setpoint_of`; the property test in tests/test_mavlink.py
simulates both). What the guarantee does not cover: the autopilot's own tracking error, and
what the autopilot does with the last setpoint after we stop sending (its failsafe's).

Link watchdog (:func:`watch`)
-----------------------------
Setpoints are sent only while (a) the vehicle's state is fresher than ``timeout_s`` (no state:
no safe setpoint), (b) the mesh was heard within ``timeout_s + dt_s`` whenever something on it
is expected (a peer in the roster, or the onboard detector: it must publish a report every
frame, even an empty one; peers and the detector speak once per step, hence the ``dt_s``), and
(c) the agent's loop gave a command within ``timeout_s + dt_s``.
Otherwise they stop, so that the autopilot's own offboard-loss failsafe takes over (PX4
``COM_OF_LOSS_T``, ArduPilot's GUIDED timeout); the change is logged, and sending resumes by
itself when everything is fresh again. Heartbeats go on regardless. The agent never arms nor
changes the mode unless told (``--arm``, ``--set-mode``); it logs the mode it sees
(:func:`mode_name`: PX4 and ArduPilot copter).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from agent.control import safety
from common.motion import MotionLimits

log = logging.getLogger("swarmtrack.agent")

# SET_POSITION_TARGET_LOCAL_NED type masks: bit set = field ignored
# x 1, y 2, z 4, vx 8, vy 16, vz 32, afx 64, afy 128, afz 256, force 512, yaw 1024, yaw rate 2048
TYPE_MASK_ACCEL = 1 | 2 | 4 | 8 | 16 | 32 | 1024 | 2048          # 3135
TYPE_MASK_VELOCITY = 1 | 2 | 4 | 64 | 128 | 256 | 1024 | 2048    # 3527
MAV_FRAME_LOCAL_NED = 1
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_ACTIVE = 4
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_COMP_ID_ONBOARD_COMPUTER = 191

HEARTBEAT_PERIOD_S = 1.0
COMMAND_RETRY_S = 2.0        # --arm / --set-mode: resend the command this often until it shows
HISTORY_S = 10.0             # vehicle states kept for placing detections at their exposure time
SETPOINT_KINDS = ("accel", "velocity")
POSITION_SOURCES = ("local", "global")

# WGS-84
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
                  8: "RATTITUDE", 9: "SIMPLE", 10: "TERMINATION"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 7: "RTGS",
                      8: "FOLLOW_TARGET", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}
PX4_OFFBOARD = 6
ARDUCOPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
                    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
                    22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL"}
ARDUCOPTER_GUIDED = 4


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class MavlinkConfig:
    """How the agent talks to its autopilot (``python -m agent --vehicle mavlink ...``).

    Attributes
    ----------
    url : str
        pymavlink connection string: ``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``tcp:HOST:PORT``
        or a serial device (``/dev/ttyACM0``, with ``baud``).
    baud : int
    timeout_s : float
        Link watchdog (module docstring): > 0.
    setpoint : str
        ``"accel"`` (type mask 3135) or ``"velocity"`` (3527).
    setpoint_hz : float
        How often the current setpoint is (re-)sent, > 0 (PX4 wants > 2 Hz in OFFBOARD).
    origin_m : (float, float)
        Scenario coordinates of the NED origin (of ``home`` with ``position = "global"``).
    position : str
        ``"local"`` (LOCAL_POSITION_NED) or ``"global"`` (GLOBAL_POSITION_INT with ``home``).
    home_deg : (float, float) or None
        Latitude and longitude of home (degrees), for ``position = "global"``.
    arm, set_mode : bool
        Arm the vehicle / switch it to OFFBOARD (PX4) or GUIDED (ArduPilot): off by default.
    system_id, component_id : int
        Our MAVLink ids (default: system 1, component 191, an onboard computer of vehicle 1).
    """

    url: str
    baud: int = 57600
    timeout_s: float = 1.0
    setpoint: str = "accel"
    setpoint_hz: float = 10.0
    origin_m: tuple[float, float] = (0.0, 0.0)
    position: str = "local"
    home_deg: tuple[float, float] | None = None
    arm: bool = False
    set_mode: bool = False
    system_id: int = 1
    component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"mavlink {name} {getattr(self, name)!r}: {why}")

        if not isinstance(self.url, str) or not self.url:
            raise bad("url", "expected a pymavlink connection string such as udpout:127.0.0.1:14540")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise bad("timeout_s", "must be a number of seconds > 0")
        if not (math.isfinite(self.setpoint_hz) and self.setpoint_hz > 0):
            raise bad("setpoint_hz", "must be > 0")
        if self.setpoint not in SETPOINT_KINDS:
            raise bad("setpoint", f"expected one of {SETPOINT_KINDS}")
        if self.position not in POSITION_SOURCES:
            raise bad("position", f"expected one of {POSITION_SOURCES}")
        if not all(math.isfinite(float(c)) for c in self.origin_m) or len(self.origin_m) != 2:
            raise bad("origin_m", "expected two finite metres (x, y)")
        if self.position == "global":
            if self.home_deg is None:
                raise bad("home_deg", "position 'global' needs the home latitude and longitude")
            lat, lon = self.home_deg
            if not (-85.0 <= lat <= 85.0 and -180.0 <= lon <= 180.0):
                raise bad("home_deg", "latitude must be in [-85, 85], longitude in [-180, 180]")
        if not (0 < self.system_id < 256 and 0 <= self.component_id < 256):
            raise bad("system_id", "MAVLink ids: system 1-255, component 0-255")
        if self.baud <= 0:
            raise bad("baud", "must be > 0")


# --------------------------------------------------------------------------- pure helpers: frames


def ned_to_scenario(north_m: float, east_m: float, v_north_mps: float, v_east_mps: float,
                    origin_m=(0.0, 0.0)) -> np.ndarray:
    """Scenario state ``[x, y, vx, vy]`` (shape (4,)) of a NED position and velocity."""
    # x = y_ned + ox, y = x_ned + oy, vx = vy_ned, vy = vx_ned
    return np.array([east_m + origin_m[0], north_m + origin_m[1], v_east_mps, v_north_mps], dtype=float)


def scenario_to_ned(state, origin_m=(0.0, 0.0)) -> tuple[float, float, float, float]:
    """``(north, east, v_north, v_east)`` of a scenario state ``[x, y, vx, vy]``."""
    x, y, vx, vy = (float(c) for c in np.asarray(state, dtype=float).reshape(4))
    # x_ned = y - oy, y_ned = x - ox
    return y - origin_m[1], x - origin_m[0], vy, vx


def vector_to_ned(v_xy) -> tuple[float, float]:
    """``(north, east)`` of a scenario vector ``(x east, y north)`` (input or velocity)."""
    return float(v_xy[1]), float(v_xy[0])


def geodetic_to_ned(lat_deg: float, lon_deg: float, home_deg: tuple[float, float]) -> tuple[float, float]:
    """``(north_m, east_m)`` of a latitude/longitude from ``home_deg`` (equirectangular, WGS-84
    radii at the home latitude; the error bound is in the module docstring)."""
    lat0 = math.radians(home_deg[0])
    s2 = math.sin(lat0) ** 2
    # M = a (1 - e^2) / (1 - e^2 sin^2 phi0)^(3/2),  N = a / sqrt(1 - e^2 sin^2 phi0)
    meridian = WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5
    prime = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s2)
    dlon = (lon_deg - home_deg[1] + 180.0) % 360.0 - 180.0
    # north = dphi M, east = dlambda N cos phi0
    return math.radians(lat_deg - home_deg[0]) * meridian, math.radians(dlon) * prime * math.cos(lat0)


# --------------------------------------------------------------------------- pure helpers: setpoints


@dataclass(frozen=True, eq=False)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED to send.

    Attributes
    ----------
    type_mask : int
    velocity_ned : ndarray, shape (3,)
        ``vx, vy, vz`` (north, east, down), 0 in acceleration mode.
    accel_ned : ndarray, shape (3,)
        ``afx, afy, afz``, 0 in velocity mode.
    u_mps2 : ndarray, shape (2,)
        The scenario-frame input after the geofence.
    flags : int
        ``common.messages.SafetyFlags`` of the geofence (0: it left the input alone).
    """

    type_mask: int
    velocity_ned: np.ndarray
    accel_ned: np.ndarray
    u_mps2: np.ndarray
    flags: int = 0


def geofenced_input(u_mps2, state, geom: safety.SafetyGeometry, limits: MotionLimits, dt_s: float
                    ) -> safety.SafeInput:
    """``u_mps2`` (2,) at the vehicle's ``state`` (4,), through the safety layer's zone and
    border admissibility (no peers: the agent's step dealt with them)."""
    u = np.asarray(u_mps2, dtype=float).reshape(2)
    a = limits.max_accel_mps2
    norm = math.hypot(u[0], u[1])
    if norm > a:
        u = u * (a / norm)
    return safety.filter_input(u, np.asarray(state, dtype=float).reshape(4), "", (), geom, limits, dt_s, 0.0)


def setpoint_of(u_mps2, state, geom: safety.SafetyGeometry, limits: MotionLimits, dt_s: float,
                kind: str = "accel") -> Setpoint:
    """The setpoint that flies ``u_mps2`` from ``state``, geofenced (module docstring)."""
    safe = geofenced_input(u_mps2, state, geom, limits, dt_s)
    u = np.asarray(safe.u_mps2, dtype=float)
    north, east = vector_to_ned(u)
    if kind == "accel":
        return Setpoint(TYPE_MASK_ACCEL, np.zeros(3), np.array([north, east, 0.0]), u, safe.flags)
    if kind != "velocity":
        raise ValueError(f"setpoint kind {kind!r}: expected one of {SETPOINT_KINDS}")
    v = np.asarray(state, dtype=float)[2:4]
    # v' = v + u dt, then the speed bound (3.10)
    vn = v + u * dt_s
    speed = math.hypot(vn[0], vn[1])
    if speed > limits.max_speed_mps:
        vn = vn * (limits.max_speed_mps / speed)
    n, e = vector_to_ned(vn)
    return Setpoint(TYPE_MASK_VELOCITY, np.array([n, e, 0.0]), np.zeros(3), u, safe.flags)


# --------------------------------------------------------------------------- pure helpers: watchdog


@dataclass(frozen=True)
class Watchdog:
    """Whether setpoints go out, and why not (the module docstring's rule).

    Attributes
    ----------
    sending : bool
    silent : tuple of str
        What is stale: any of ``"vehicle"``, ``"mesh"``, ``"agent"`` (empty while sending).
    """

    sending: bool = False
    silent: tuple = ("vehicle", "agent")


def watch(dog: Watchdog, now_s: float, timeout_s: float, vehicle_s: float | None, mesh_s: float | None,
          mesh_expected: bool, command_s: float | None, step_timeout_s: float) -> Watchdog:
    """The watchdog at ``now_s`` (one clock for every time): ``vehicle_s`` the newest vehicle
    state's arrival (stale after ``timeout_s``), ``mesh_s`` the newest mesh message's and
    ``command_s`` the agent's newest command's (stale after ``step_timeout_s``; None: never)."""
    silent = []
    if vehicle_s is None or now_s - vehicle_s > timeout_s:
        silent.append("vehicle")
    if mesh_expected and (mesh_s is None or now_s - mesh_s > step_timeout_s):
        silent.append("mesh")
    if command_s is None or now_s - command_s > step_timeout_s:
        silent.append("agent")
    new = Watchdog(sending=not silent, silent=tuple(silent))
    return dog if new == dog else new


# --------------------------------------------------------------------------- pure helpers: modes


def mode_name(autopilot: int, base_mode: int, custom_mode: int) -> str:
    """The flight mode a HEARTBEAT reports, e.g. ``"OFFBOARD"``, ``"AUTO.LOITER"``, ``"GUIDED"``
    (PX4 and ArduPilot copter; anything else ``"custom <n>"``)."""
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"base {base_mode}"
    if autopilot == MAV_AUTOPILOT_PX4:
        # PX4: custom_mode = main_mode << 16 | sub_mode << 24
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"main {main}")
        if main == 4 and sub:
            name += "." + PX4_AUTO_SUB_MODES.get(sub, str(sub))
        return name
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUCOPTER_MODES.get(custom_mode, f"custom {custom_mode}")
    return f"custom {custom_mode}"


def takes_setpoints(autopilot: int, base_mode: int, custom_mode: int) -> bool:
    """Whether the mode follows external setpoints: PX4 OFFBOARD, ArduPilot GUIDED."""
    name = mode_name(autopilot, base_mode, custom_mode)
    return name == "OFFBOARD" if autopilot == MAV_AUTOPILOT_PX4 else name == "GUIDED"


def set_mode_params(autopilot: int) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE's params 1-3 for OFFBOARD (PX4) or GUIDED (ArduPilot)."""
    if autopilot == MAV_AUTOPILOT_PX4:
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(PX4_OFFBOARD), 0.0
    return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUCOPTER_GUIDED), 0.0


# --------------------------------------------------------------------------- the I/O


@dataclass(frozen=True, eq=False)
class VehicleState:
    """The vehicle's newest state in the scenario frame.

    Attributes
    ----------
    state : ndarray, shape (4,)
    t_s : float
        The vehicle's clock (``time_boot_ms / 1000``).
    received_s : float
        Our monotonic clock when it arrived.
    """

    state: np.ndarray
    t_s: float
    received_s: float


@dataclass(frozen=True)
class VehicleStats:
    """What the MAVLink port did (logged at the end)."""

    setpoints: int = 0
    geofenced: int = 0
    heartbeats_sent: int = 0
    heartbeats_seen: int = 0
    states: int = 0
    stops: int = 0


class MavlinkVehicle:
    """The vehicle port over MAVLink (see the module docstring). Thread-safe: the agent's loop
    calls :meth:`latest`, :meth:`pose_at` and :meth:`command`; one thread does all the I/O."""

    def __init__(self, cfg: MavlinkConfig, geom: safety.SafetyGeometry, limits: MotionLimits, dt_s: float,
                 mesh: Callable[[], tuple[float | None, bool]] = lambda: (None, False),
                 clock: Callable[[], float] = time.monotonic):
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.cfg, self.geom, self.limits, self.dt_s = cfg, geom, limits, dt_s
        self.mesh, self.clock = mesh, clock
        self.conn = mavutil.mavlink_connection(cfg.url, baud=cfg.baud, source_system=cfg.system_id,
                                               source_component=cfg.component_id)
        self._lock = threading.Lock()
        self._latest: VehicleState | None = None
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self._command: tuple[np.ndarray, int, float] | None = None
        self.stats = VehicleStats()
        self.dog = Watchdog()
        self.target: tuple[int, int] | None = None
        self.autopilot: int | None = None
        self.mode: str | None = None
        self.armed: bool | None = None
        self._following = False
        self._t0 = clock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink", daemon=True)

    def start(self) -> None:
        """Start the I/O thread (heartbeats at once)."""
        self._thread.start()

    # -- what the agent's loop calls

    def latest(self) -> VehicleState | None:
        """The newest vehicle state, or None when none is fresher than ``timeout_s``."""
        with self._lock:
            vs = self._latest
        if vs is None or self.clock() - vs.received_s > self.cfg.timeout_s:
            return None
        return vs

    def pose_at(self, t_s: float) -> np.ndarray | None:
        """The vehicle's state (4,) at its clock's ``t_s``, interpolated between the states
        kept; None when ``t_s`` is more than ``timeout_s`` outside them."""
        with self._lock:
            hist = list(self._history)
        return pose_in(hist, t_s, self.cfg.timeout_s)

    def command(self, u_mps2, step: int) -> None:
        """The agent's input of ``step`` (2,): sent from now on, geofenced each time."""
        with self._lock:
            self._command = (np.array(u_mps2, dtype=float).reshape(2), int(step), self.clock())

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass
        s = self.stats
        log.info("mavlink: %d setpoints sent (%d changed by the geofence), %d vehicle states, %d heartbeats "
                 "seen / %d sent, %d stop(s) for silence", s.setpoints, s.geofenced, s.states, s.heartbeats_seen,
                 s.heartbeats_sent, s.stops)

    # -- the I/O thread

    def _run(self) -> None:
        period = 1.0 / self.cfg.setpoint_hz
        next_hb = next_sp = self.clock()
        next_cmd = 0.0
        while not self._stop.is_set():
            now = self.clock()
            try:
                if now >= next_hb:
                    self._heartbeat()
                    next_hb = now + HEARTBEAT_PERIOD_S
                if now >= next_sp:
                    self._setpoint(now)
                    next_sp = max(next_sp + period, now)
                if now >= next_cmd and self.target is not None:
                    self._arm_and_mode(now)
                    next_cmd = now + COMMAND_RETRY_S
                msg = self.conn.recv_match(blocking=True, timeout=max(0.0, min(next_hb, next_sp) - self.clock()))
                while msg is not None:
                    self._on_message(msg)
                    msg = self.conn.recv_match(blocking=False)
            except OSError as exc:  # a serial port unplugged, a UDP peer refusing: keep trying
                log.debug("mavlink I/O: %s", exc)
                self._stop.wait(0.05)
            except Exception:  # never let the thread die silently: no setpoint goes out meanwhile
                log.exception("mavlink I/O thread")
                self._stop.wait(0.1)

    def _heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
        self.stats = replace(self.stats, heartbeats_sent=self.stats.heartbeats_sent + 1)

    def _boot_ms(self) -> int:
        return int(1000.0 * (self.clock() - self._t0)) & 0xFFFFFFFF

    def _setpoint(self, now: float) -> None:
        with self._lock:
            vs, cmd = self._latest, self._command
        mesh_s, expected = self.mesh()
        dog = watch(self.dog, now, self.cfg.timeout_s, vs.received_s if vs else None, mesh_s, expected,
                    cmd[2] if cmd else None, self.cfg.timeout_s + self.dt_s)
        if dog is not self.dog:
            if dog.sending:
                log.info("setpoints %s (vehicle, mesh and agent fresh)", "resume" if self.stats.stops else "start")
            elif self.dog.sending:
                self.stats = replace(self.stats, stops=self.stats.stops + 1)
                log.warning("setpoints stop: %s silent for more than %.2f s: the autopilot's failsafe takes over",
                            " and ".join(dog.silent), self.cfg.timeout_s)
            self.dog = dog
        if not dog.sending or self.target is None:
            return
        sp = setpoint_of(cmd[0], vs.state, self.geom, self.limits, self.dt_s, self.cfg.setpoint)
        (vx, vy, vz), (ax, ay, az) = sp.velocity_ned.tolist(), sp.accel_ned.tolist()
        self.conn.mav.set_position_target_local_ned_send(self._boot_ms(), self.target[0], self.target[1],
                                                         MAV_FRAME_LOCAL_NED, sp.type_mask, 0.0, 0.0, 0.0,
                                                         vx, vy, vz, ax, ay, az, 0.0, 0.0)
        self.stats = replace(self.stats, setpoints=self.stats.setpoints + 1,
                             geofenced=self.stats.geofenced + (1 if sp.flags else 0))

    def _arm_and_mode(self, now: float) -> None:
        sysid, compid = self.target
        if self.cfg.arm and self.armed is False:
            log.info("--arm: asking the vehicle to arm")
            self.conn.mav.command_long_send(sysid, compid, MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        if self.cfg.set_mode and not self._following and self.stats.setpoints > 0:
            p1, p2, p3 = set_mode_params(self.autopilot)
            log.info("--set-mode: asking the vehicle for %s", "OFFBOARD" if self.autopilot == MAV_AUTOPILOT_PX4
                     else "GUIDED")
            self.conn.mav.command_long_send(sysid, compid, MAV_CMD_DO_SET_MODE, 0, p1, p2, p3, 0, 0, 0, 0)

    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER):
                return
            if self.target is None:
                self.target = src
                log.info("vehicle: system %d component %d (autopilot %d, type %d)", *src, msg.autopilot, msg.type)
            if src != self.target:
                return
            self.stats = replace(self.stats, heartbeats_seen=self.stats.heartbeats_seen + 1)
            self.autopilot = msg.autopilot
            mode = mode_name(msg.autopilot, msg.base_mode, msg.custom_mode)
            armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            following = takes_setpoints(msg.autopilot, msg.base_mode, msg.custom_mode)
            if (mode, armed) != (self.mode, self.armed):
                log.info("vehicle mode %s, %s%s", mode, "armed" if armed else "disarmed",
                         "" if following else " (setpoints are only followed in OFFBOARD/GUIDED)")
            self.mode, self.armed, self._following = mode, armed, following
            return
        if self.target is None or src[0] != self.target[0]:
            return  # a state only from the vehicle whose heartbeat we saw
        o = self.cfg.origin_m
        if kind == "LOCAL_POSITION_NED" and self.cfg.position == "local":
            state = ned_to_scenario(msg.x, msg.y, msg.vx, msg.vy, o)
        elif kind == "GLOBAL_POSITION_INT" and self.cfg.position == "global":
            north, east = geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, self.cfg.home_deg)
            state = ned_to_scenario(north, east, msg.vx * 0.01, msg.vy * 0.01, o)
        else:
            return
        if not np.all(np.isfinite(state)):
            return
        t_s = msg.time_boot_ms / 1000.0
        vs = VehicleState(state, t_s, self.clock())
        with self._lock:
            if self._history and self._history[-1][0] > t_s:
                self._history.clear()  # the vehicle's clock went back: it rebooted
            self._latest = vs
            self._history.append((t_s, state))
            while t_s - self._history[0][0] > HISTORY_S:
                self._history.popleft()
        self.stats = replace(self.stats, states=self.stats.states + 1)


def pose_in(history: list[tuple[float, np.ndarray]], t_s: float, slack_s: float) -> np.ndarray | None:
    """The state (4,) at ``t_s`` linearly interpolated in ``history`` (``(t_s, state)`` sorted
    by time); the end state within ``slack_s`` outside it; else None."""
    if not history:
        return None
    times = [t for t, _ in history]
    if t_s <= times[0]:
        return history[0][1] if times[0] - t_s <= slack_s else None
    if t_s >= times[-1]:
        return history[-1][1] if t_s - times[-1] <= slack_s else None
    i = int(np.searchsorted(times, t_s))
    (ta, sa), (tb, sb) = history[i - 1], history[i]
    w = (t_s - ta) / (tb - ta) if tb > ta else 1.0
    return sa + w * (sb - sa)
