"""The MAVLink vehicle port (agent/ports/mavlink.py): frames, type masks, geofence, watchdog, modes,
and the agent process flying a small pymavlink autopilot of this test over UDP on 127.0.0.1."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from agent.ports import mavlink as mv  # noqa: E402
from common import codec, keys  # noqa: E402
from common.messages import DetectionReport, Header  # noqa: E402
from agent.control import safety  # noqa: E402
from common.config import dump_scenario, load_scenario  # noqa: E402
from common.motion import MotionLimits, WallMode  # noqa: E402
from common.session import MeshConfig, free_port, open_session  # noqa: E402

SMALL = Path(__file__).resolve().parent / "data" / "small.toml"
M = mavutil.mavlink


# --------------------------------------------------------------------------- frames


def test_ned_to_scenario_hand_cases():
    # 10 m north, 3 m east, moving north at 2 m/s: scenario x east = 3, y north = 10, vy = 2
    assert mv.ned_to_scenario(10.0, 3.0, 2.0, 0.0).tolist() == [3.0, 10.0, 0.0, 2.0]
    # with the NED origin at scenario (-500, 200)
    assert mv.ned_to_scenario(10.0, 3.0, 0.0, -1.5, (-500.0, 200.0)).tolist() == [-497.0, 210.0, -1.5, 0.0]
    assert mv.scenario_to_ned([-497.0, 210.0, -1.5, 0.0], (-500.0, 200.0)) == (10.0, 3.0, 0.0, -1.5)
    # an input east (+x) is afy; north (+y) is afx
    assert mv.vector_to_ned((4.0, -1.0)) == (-1.0, 4.0)


@given(st.lists(st.floats(-1e5, 1e5), min_size=6, max_size=6))
def test_frame_round_trip(v):
    north, east, vn, ve, ox, oy = v
    state = mv.ned_to_scenario(north, east, vn, ve, (ox, oy))
    back = mv.scenario_to_ned(state, (ox, oy))
    assert np.allclose(back, (north, east, vn, ve), rtol=0, atol=1e-9)


def _enu_exact(lat, lon, lat0, lon0):
    """East, north of (lat, lon) in the tangent plane at (lat0, lon0) (WGS-84 ECEF -> ENU)."""
    def ecef(la, lo):
        la, lo = math.radians(la), math.radians(lo)
        n = mv.WGS84_A_M / math.sqrt(1 - mv.WGS84_E2 * math.sin(la) ** 2)
        return np.array([n * math.cos(la) * math.cos(lo), n * math.cos(la) * math.sin(lo),
                         n * (1 - mv.WGS84_E2) * math.sin(la)])
    d = ecef(lat, lon) - ecef(lat0, lon0)
    la, lo = math.radians(lat0), math.radians(lon0)
    east = -math.sin(lo) * d[0] + math.cos(lo) * d[1]
    north = -math.sin(la) * math.cos(lo) * d[0] - math.sin(la) * math.sin(lo) * d[1] + math.cos(la) * d[2]
    return east, north


@pytest.mark.parametrize("radius_m, bound_m", [(500.0, 0.05), (1000.0, 0.2), (2500.0, 1.0)])
def test_equirectangular_error_bound_against_the_tangent_plane(radius_m, bound_m):
    worst = 0.0
    for lat0 in (0.0, 30.0, 47.4, 60.0, -60.0):
        for ang in np.linspace(0, 2 * math.pi, 16, endpoint=False):
            east_t, north_t = radius_m * math.cos(ang), radius_m * math.sin(ang)
            # a point at about that offset, then both mappings of it
            lat = lat0 + math.degrees(north_t / 6.371e6)
            lon = 8.5 + math.degrees(east_t / (6.371e6 * math.cos(math.radians(lat0))))
            n, e = mv.geodetic_to_ned(lat, lon, (lat0, 8.5))
            e_x, n_x = _enu_exact(lat, lon, lat0, 8.5)
            worst = max(worst, math.hypot(e - e_x, n - n_x))
    print(f"equirectangular error within {radius_m:.0f} m of home (|lat| <= 60): {worst:.3f} m")
    assert worst < bound_m


def test_home_is_the_origin():
    assert mv.geodetic_to_ned(47.4, 8.5, (47.4, 8.5)) == (0.0, 0.0)
    north, east = mv.geodetic_to_ned(47.4 + 1e-4, 8.5, (47.4, 8.5))
    assert 11.0 < north < 11.2 and east == 0.0  # 1e-4 degree of latitude is about 11.1 m


# --------------------------------------------------------------------------- type masks, modes


def test_type_masks_are_the_ignore_bits_of_what_is_not_sent():
    ign = {n: getattr(M, f"POSITION_TARGET_TYPEMASK_{n}_IGNORE") for n in
           ("X", "Y", "Z", "VX", "VY", "VZ", "AX", "AY", "AZ", "YAW", "YAW_RATE")}
    pos, vel, acc = ign["X"] | ign["Y"] | ign["Z"], ign["VX"] | ign["VY"] | ign["VZ"], ign["AX"] | ign["AY"] | ign["AZ"]
    yaw = ign["YAW"] | ign["YAW_RATE"]
    assert mv.TYPE_MASK_ACCEL == pos | vel | yaw == 3135
    assert mv.TYPE_MASK_VELOCITY == pos | acc | yaw == 3527
    assert not mv.TYPE_MASK_ACCEL & M.POSITION_TARGET_TYPEMASK_FORCE_SET
    assert mv.MAV_FRAME_LOCAL_NED == M.MAV_FRAME_LOCAL_NED
    assert mv.MAV_TYPE_ONBOARD_CONTROLLER == M.MAV_TYPE_ONBOARD_CONTROLLER


def test_modes_px4_and_ardupilot():
    px4, apm, custom = M.MAV_AUTOPILOT_PX4, M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert mv.mode_name(px4, custom, 6 << 16) == "OFFBOARD"
    assert mv.mode_name(px4, custom | 128, (4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert mv.mode_name(px4, custom, 3 << 16) == "POSCTL"
    assert mv.takes_setpoints(px4, custom, 6 << 16) and not mv.takes_setpoints(px4, custom, 3 << 16)
    assert mv.mode_name(apm, custom, 4) == "GUIDED" and mv.takes_setpoints(apm, custom, 4)
    assert mv.mode_name(apm, custom, 6) == "RTL" and not mv.takes_setpoints(apm, custom, 6)
    assert mv.mode_name(apm, 0, 4) == "base 0"
    # pymavlink's own tables agree
    assert mavutil.mode_mapping_acm[4] == "GUIDED"
    assert mv.set_mode_params(px4) == (1.0, 6.0, 0.0) and mv.set_mode_params(apm) == (1.0, 4.0, 0.0)


# --------------------------------------------------------------------------- watchdog


def test_watchdog_stops_on_any_silence_and_resumes():
    w = mv.Watchdog()
    assert not w.sending
    w = mv.watch(w, 10.0, 1.0, vehicle_s=9.5, mesh_s=9.8, mesh_expected=True, command_s=9.9, step_timeout_s=1.5)
    assert w.sending and w.silent == ()
    same = mv.watch(w, 10.2, 1.0, 9.6, 9.8, True, 9.9, 1.5)
    assert same is w
    w2 = mv.watch(w, 11.0, 1.0, vehicle_s=9.9, mesh_s=10.5, mesh_expected=True, command_s=10.5, step_timeout_s=1.5)
    assert not w2.sending and w2.silent == ("vehicle",)
    w3 = mv.watch(w2, 12.0, 1.0, 11.9, 10.5, True, 11.9, 1.5)
    assert w3.sending  # the mesh speaks once a step: 1.5 s of silence is within timeout + dt
    w3 = mv.watch(w2, 12.1, 1.0, 11.9, 10.5, True, 11.9, 1.5)
    assert w3.silent == ("mesh",)
    # nothing expected on the mesh (no peer, no detector): its silence does not matter
    assert mv.watch(w3, 12.1, 1.0, 11.9, 10.5, False, 11.9, 1.5).sending
    assert mv.watch(w3, 12.0, 1.0, 11.9, 11.9, True, 10.0, 1.5).silent == ("agent",)
    assert mv.watch(w3, 12.0, 1.0, None, None, True, None, 1.5).silent == ("vehicle", "mesh", "agent")


def test_bad_configuration_names_the_field():
    with pytest.raises(ValueError, match="timeout_s"):
        mv.MavlinkConfig(url="udpout:127.0.0.1:1", timeout_s=0.0)
    with pytest.raises(ValueError, match="home_deg"):
        mv.MavlinkConfig(url="udpout:127.0.0.1:1", position="global")
    with pytest.raises(ValueError, match="setpoint"):
        mv.MavlinkConfig(url="udpout:127.0.0.1:1", setpoint="jerk")


# --------------------------------------------------------------------------- geofence property


BOUNDS = (-600.0, 600.0, -400.0, 400.0)
DT_S = 1.0
LIMITS = MotionLimits(max_speed_mps=30.0, max_accel_mps2=5.0, walls=WallMode("stop"), bounds_m=BOUNDS)


def _braking_path(state, limits, dt_s, steps=40):
    """Positions of full braking from ``state`` (sub-sampled: 10 points per step)."""
    p, v = np.array(state[:2]), np.array(state[2:])
    out = []
    for _ in range(steps):
        u = safety.braking_input(np.concatenate([p, v]), limits, dt_s)
        for t in np.linspace(0.1, 1.0, 10) * dt_s:
            out.append(p + v * t + u * t * t / 2)
        p, v = p + v * dt_s + u * dt_s ** 2 / 2, v + u * dt_s
        if np.hypot(*v) < 1e-9:
            break
    return out


def _arc(state, u, dt_s):
    p, v = np.array(state[:2]), np.array(state[2:])
    return [p + v * t + u * t * t / 2 for t in np.linspace(0.0, 1.0, 11) * dt_s]


def _clear(points, geom, bounds):
    pts = np.array(points)
    x0, x1, y0, y1 = bounds
    inside = np.all((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1))
    from common.grid import points_in_polygon
    hit = any(points_in_polygon(pts[:, 0], pts[:, 1], z).any() for z in geom.zones)
    return inside and not hit


def _edge_distance(points, geom) -> float:
    """Least distance from ``points`` to any zone edge (inf without zones)."""
    if not len(geom.edge_a):
        return math.inf
    p = np.asarray(points, dtype=float)[:, None, :]
    a, ab = geom.edge_a[None], (geom.edge_b - geom.edge_a)[None]
    # the nearest point of each segment: the projection onto it, clipped to its ends
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-300), 0.0, 1.0)
    return float(np.hypot(*np.moveaxis(p - (a + t[..., None] * ab), -1, 0)).min())


zones_st = st.lists(st.tuples(st.floats(-500, 500), st.floats(-300, 300), st.floats(20, 200), st.floats(20, 200)),
                    min_size=0, max_size=3)


@settings(max_examples=1500, deadline=None)
@given(zones=zones_st, x=st.one_of(st.floats(-590, 590), st.floats(400, 590), st.floats(-590, -400)),
       y=st.one_of(st.floats(-390, 390), st.floats(200, 390)), speed=st.one_of(st.just(0.0), st.floats(0.01, 30)),
       heading=st.floats(0, 2 * math.pi), aim=st.sampled_from(("none", "border", "zone")), frac=st.floats(0, 1.2),
       jitter=st.floats(-0.5, 0.5), ux=st.floats(-5, 5), uy=st.floats(-5, 5), kind=st.sampled_from(mv.SETPOINT_KINDS))
def test_no_setpoint_sent_leads_outside_the_region_or_into_a_zone(zones, x, y, speed, heading, aim, frac, jitter, ux,
                                                                 uy, kind):
    """From any state whose own braking is clear (the invariant set the safety layer keeps),
    the setpoint sent -- held one step, then full braking -- stays in the region and out of
    every zone (acceleration: the arc under the sent input; velocity: the arc of the input that
    gives the sent velocity, which the autopilot tracks, then braking from that velocity)."""
    polys = [((cx - w / 2, cy - h / 2), (cx + w / 2, cy - h / 2), (cx + w / 2, cy + h / 2), (cx - w / 2, cy + h / 2))
             for cx, cy, w, h in zones]
    geom = safety.geometry(polys, BOUNDS)
    # the hard cases: flying and pushing at the east border or the first zone's west side,
    # from just beyond the braking distance to beyond where one step's full push could matter
    a = LIMITS.max_accel_mps2
    brake_m = speed ** 2 / (2 * a) + a * DT_S ** 2 / 8 + safety.margin_m(LIMITS, DT_S)
    gap = brake_m + frac * (speed * DT_S + a * DT_S ** 2 + ((speed + a * DT_S) ** 2 - speed ** 2) / (2 * a))
    if aim == "border":
        x, heading = 600.0 - gap, jitter
    elif aim == "zone" and zones:
        cx, cy, w, h = zones[0]
        x, y, heading = cx - w / 2 - gap, cy + h * jitter * 0.9, jitter
    if aim != "none":
        ux, uy = 5.0 * math.cos(heading), 5.0 * math.sin(heading)
    state = np.array([x, y, speed * math.cos(heading), speed * math.sin(heading)])
    margin = safety.margin_m(LIMITS, DT_S)
    start = _braking_path(state, LIMITS, DT_S)
    inner = (BOUNDS[0] + margin, BOUNDS[1] - margin, BOUNDS[2] + margin, BOUNDS[3] - margin)
    if not _clear([state[:2]] + start, geom, inner) or _edge_distance([state[:2]] + start, geom) < margin:
        event("outside the invariant set")
        return  # the layer's escape, not this property
    sp = mv.setpoint_of(np.array([ux, uy]), state, geom, LIMITS, DT_S, kind)
    if kind == "accel":
        assert sp.type_mask == 3135 and sp.accel_ned[2] == 0.0 and not sp.velocity_ned.any()
        u = np.array([sp.accel_ned[1], sp.accel_ned[0]])   # back to the scenario frame
    else:
        assert sp.type_mask == 3527 and sp.velocity_ned[2] == 0.0 and not sp.accel_ned.any()
        v_sent = np.array([sp.velocity_ned[1], sp.velocity_ned[0]])
        assert np.hypot(*v_sent) <= LIMITS.max_speed_mps + 1e-9
        u = (v_sent - state[2:]) / DT_S
    assert np.hypot(*u) <= LIMITS.max_accel_mps2 * (1 + 1e-9) or kind == "velocity"
    arc = _arc(state, u, DT_S)
    v1 = state[2:] + u * DT_S
    v1 *= min(1.0, LIMITS.max_speed_mps / max(np.hypot(*v1), 1e-300))  # the speed bound (3.10), as flown
    nxt = np.concatenate([arc[-1], v1])
    assert _clear(arc + _braking_path(nxt, LIMITS, DT_S), geom, BOUNDS), (sp.u_mps2, sp.flags)
    event(f"{aim}: geofence changed the input" if sp.flags else f"{aim}: input passed unchanged")


def test_the_geofence_leaves_open_space_alone_and_brakes_at_the_border():
    geom = safety.geometry([], BOUNDS)
    sp = mv.setpoint_of([1.0, 2.0], [0.0, 0.0, 5.0, 0.0], geom, LIMITS, DT_S)
    assert sp.flags == 0 and sp.accel_ned.tolist() == [2.0, 1.0, 0.0]
    # 30 m/s east, 120 m from the east border: full acceleration east would leave it
    sp = mv.setpoint_of([5.0, 0.0], [480.0, 0.0, 30.0, 0.0], geom, LIMITS, DT_S)
    assert sp.flags and sp.accel_ned[1] < 0.0


# --------------------------------------------------------------------------- the agent process


class Autopilot:
    """A point-mass autopilot of this test: PX4 heartbeat 1 Hz, LOCAL_POSITION_NED 10 Hz
    (unless ``quiet``), records every SET_POSITION_TARGET_LOCAL_NED and HEARTBEAT it gets."""

    def __init__(self, port: int, start_ned=(0.0, 0.0)):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
        self.pos = np.array(start_ned, dtype=float)
        self.vel = np.zeros(2)
        self.setpoints: list[tuple[float, object]] = []
        self.heartbeats: list[object] = []
        self.quiet = threading.Event()
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        next_hb = next_pos = time.monotonic()
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                                             M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16, M.MAV_STATE_ACTIVE)
                next_hb += 1.0
            if now >= next_pos:
                if not self.quiet.is_set():
                    self.conn.mav.local_position_ned_send(int(1000 * (now - self.t0)), self.pos[0], self.pos[1],
                                                          -20.0, self.vel[0], self.vel[1], 0.0)
                next_pos += 0.1
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is None:
                continue
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints.append((time.monotonic(), msg))
            elif msg.get_type() == "HEARTBEAT":
                self.heartbeats.append(msg)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)
        self.conn.close()


class Detector:
    """The onboard detector of this test: a DetectionReport on the agent's key every 0.1 s
    (empty unless ``extra`` payloads are queued), stamped with the autopilot's clock."""

    def __init__(self, session, run: str, ap: Autopilot):
        self.pub = session.declare_publisher(keys.detections(run, "uav_0"))
        self.ap, self.quiet, self.stop = ap, threading.Event(), threading.Event()
        self.extra: list[bytes] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def report(self, frame="camera", positions=(), variances=(), ids=(), sender="uav_0", t_s=None) -> bytes:
        t = time.monotonic() - self.ap.t0 if t_s is None else t_s
        pos = np.array(positions, dtype=float).reshape(-1, 2)
        return codec.encode(DetectionReport(Header(sender, 0, t), frame, pos, np.array(variances, dtype=float),
                                            np.array(ids, dtype=np.int64)))

    def _run(self):
        while not self.stop.wait(0.1):
            if not self.quiet.is_set():
                self.pub.put(self.report())
            while self.extra:
                self.pub.put(self.extra.pop(0))

    def close(self):
        self.stop.set()
        self.thread.join(timeout=2)
        self.pub.undeclare()


def _scenario_file(tmp: Path, dt_s=0.5, steps=400) -> Path:
    sc = load_scenario(SMALL).with_overrides(agents=1, steps=steps)
    sc = dataclasses.replace(sc, dt_s=dt_s)
    path = tmp / "scenario.toml"
    dump_scenario(sc, path)
    return path


def start_agent(tmp, zport, mport, *extra, run):
    """An agent process (``uav_0`` of a one-agent scenario) flying a vehicle over MAVLink at
    ``mport`` and meshing through the router at ``zport``; ``(run, process)``, its output piped."""
    cmd = [sys.executable, "-m", "agent", "--id", "uav_0", "--run", run, "--scenario", str(_scenario_file(tmp)),
           "--connect", f"tcp/127.0.0.1:{zport}", "--vehicle", "mavlink", "--mavlink", f"udpout:127.0.0.1:{mport}",
           "--linger-s", "0", *extra]
    return run, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})


def wait_until(pred, timeout_s):
    """Whether ``pred()`` came true within ``timeout_s`` (polled)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def end_agent(proc) -> str:
    """SIGTERM ``proc`` (SIGKILL if it outlives the wait); its output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return out


@pytest.mark.processes
def test_the_agent_flies_the_autopilot_with_acceleration_setpoints_and_stops_on_link_loss(tmp_path):
    zport, mport = free_port(), free_port()
    run = f"mav-{uuid.uuid4().hex[:6]}"
    with open_session(MeshConfig(mode="router", listen=(f"tcp/127.0.0.1:{zport}",))) as router:
        ap = Autopilot(mport)
        det = Detector(router, run, ap)
        t_start = time.monotonic()
        _, proc = start_agent(tmp_path, zport, mport, "--mavlink-timeout-s", "1.0", "--setpoint-hz", "10", run=run)
        try:
            assert wait_until(lambda: len(ap.setpoints) >= 1 or proc.poll() is not None, 60), "no setpoint"
            first_s = ap.setpoints[0][0] - t_start
            assert wait_until(lambda: len(ap.setpoints) >= 30 or proc.poll() is not None, 30)
            assert proc.poll() is None
            got = [m for _, m in ap.setpoints]
            assert {m.type_mask for m in got} == {3135}
            assert {m.coordinate_frame for m in got} == {M.MAV_FRAME_LOCAL_NED}
            assert all(m.afz == 0.0 and math.hypot(m.afx, m.afy) <= 5.0 + 1e-6 for m in got)
            ts = [t for t, _ in ap.setpoints[-21:]]
            rate = 20 / (ts[-1] - ts[0])
            # the agent's heartbeats: an onboard controller
            assert ap.heartbeats and all(h.type == M.MAV_TYPE_ONBOARD_CONTROLLER for h in ap.heartbeats)
            # link loss: no vehicle state -> setpoints stop within the timeout
            ap.quiet.set()
            lost_at = time.monotonic()
            # until a second passes with no setpoint (10 periods), bounded: never if they go on
            wait_until(lambda: time.monotonic() - ap.setpoints[-1][0] >= 1.0, 10)
            late = [t for t, _ in ap.setpoints if t > lost_at + 1.0 + 0.5]
            assert not late, f"{len(late)} setpoints after the link was lost for more than the timeout"
            n_before = len(ap.setpoints)
            ap.quiet.clear()
            back_at = time.monotonic()
            assert wait_until(lambda: len(ap.setpoints) > n_before + 5, 10), "setpoints did not resume"
            resumed_s = next(t for t, _ in ap.setpoints[n_before:]) - back_at
            # the mesh goes silent (the detector, the only thing expected on it): the same
            det.quiet.set()
            lost_at = time.monotonic()
            wait_until(lambda: time.monotonic() - ap.setpoints[-1][0] >= 1.0, 10)
            assert not [t for t, _ in ap.setpoints if t > lost_at + 1.0 + 0.5 + 0.5]  # timeout + dt + slack
            n_before = len(ap.setpoints)
            det.quiet.clear()
            assert wait_until(lambda: len(ap.setpoints) > n_before + 5, 10), "setpoints did not resume"
            assert proc.poll() is None
        finally:
            out = end_agent(proc)
            det.close()
            ap.close()
    print(f"first setpoint {first_s:.2f} s after the agent process started; setpoint rate {rate:.1f} Hz "
          f"(asked 10); resumed {resumed_s:.2f} s after the link came back")
    assert "setpoints stop: vehicle" in out and "setpoints stop: mesh" in out, out[-3000:]
    assert out.count("setpoints resume") >= 2, out[-3000:]
    assert re.search(r"vehicle mode OFFBOARD", out), out[-3000:]
    assert proc.returncode == 0, out[-3000:]


@pytest.mark.processes
def test_velocity_setpoints_carry_the_velocity_mask(tmp_path):
    zport, mport = free_port(), free_port()
    run = f"mav-{uuid.uuid4().hex[:6]}"
    with open_session(MeshConfig(mode="router", listen=(f"tcp/127.0.0.1:{zport}",))) as router:
        ap = Autopilot(mport)
        det = Detector(router, run, ap)
        _, proc = start_agent(tmp_path, zport, mport, "--setpoint", "velocity", "--origin-m", "100", "-50", run=run)
        try:
            assert wait_until(lambda: len(ap.setpoints) >= 10 or proc.poll() is not None, 60), "no setpoint"
            got = [m for _, m in ap.setpoints]
            assert {m.type_mask for m in got} == {3527}
            assert all(m.vz == 0.0 and math.hypot(m.vx, m.vy) <= 30.0 + 1e-6 for m in got)
        finally:
            out = end_agent(proc)
            det.close()
            ap.close()
    assert proc.returncode == 0, out[-3000:]


@pytest.mark.processes
def test_no_arm_and_no_mode_change_unless_asked(tmp_path):
    """Every message the agent sent the autopilot in a run: heartbeats and setpoints only."""
    zport, mport = free_port(), free_port()
    run = f"mav-{uuid.uuid4().hex[:6]}"
    with open_session(MeshConfig(mode="router", listen=(f"tcp/127.0.0.1:{zport}",))) as router:
        ap = Autopilot(mport)
        det = Detector(router, run, ap)
        seen: list[str] = []
        orig = ap.conn.recv_match

        def spy(*a, **k):
            m = orig(*a, **k)
            if m is not None:
                seen.append(m.get_type())
            return m
        ap.conn.recv_match = spy
        _, proc = start_agent(tmp_path, zport, mport, run=run)
        try:
            assert wait_until(lambda: len(ap.setpoints) >= 25 or proc.poll() is not None, 60)
        finally:
            end_agent(proc)
            det.close()
            ap.close()
    assert set(seen) <= {"HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"}, set(seen)
    assert "COMMAND_LONG" not in seen
