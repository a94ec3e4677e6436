"""The stand-in vehicle (``swarmtrack sim-vehicle``) against a pymavlink client of this test.

One stand-in process (PX4 heartbeat) serves the tests of this module in order; a second one
(ArduPilot, ``--require-arm``) the arming test. Rates and times are read from the vehicle's
own clock (``time_boot_ms``), never from the test's; every motion figure is the point mass's
prediction (``experiments.fleet.sim_vehicle``: eq. 3.10 with the agent's limits, ticks of 20 ms).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from common import codec, keys  # noqa: E402
from common.config import load_scenario  # noqa: E402
from common.messages import DetectionReport, Truth  # noqa: E402
from common.session import MeshConfig, free_port, open_session  # noqa: E402
from experiments.fleet import sim_vehicle as sv  # noqa: E402
from world import core as world_core  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "data" / "small.toml"
A_MAX = 5.0        # the scenario's agents.max_accel_mps2 (default)
V_MAX = 30.0       # uav_0's max_speed_mps
TOL = 1e-3         # MAVLink carries float32: m/s and m/s^2 agree to about 1e-6 relative


def _scenario(tmp_path: Path) -> Path:
    """small.toml with dt 0.5 s and uav_0 starting at the region's centre (far from any wall)."""
    text = SMALL.read_text().replace("dt_s = 1.0", "dt_s = 0.5").replace(
        "[agents]\ncount = 3\n",
        '[agents]\ncount = 3\nstart = "list"\nstart_positions_m = [[0.0, 0.0], [-300.0, -200.0], [-300.0, 200.0]]\n')
    path = tmp_path / "sv.toml"
    path.write_text(text)
    return path


def _udp_port() -> int:
    from experiments.run.launcher import free_udp_port

    return free_udp_port()


class Client:
    """The test's side of the link: a pymavlink ``udpout`` connection (it speaks first)."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.lpn: list = []       # LOCAL_POSITION_NED, in arrival order
        self.heartbeats: list = []
        self.named: dict[str, int] = {}
        self.acks: list = []

    def pump(self, seconds: float, send=None, every_s: float = 0.05) -> None:
        """Receive for ``seconds`` (wall); call ``send(conn)`` every ``every_s`` and send our heartbeat."""
        end = time.monotonic() + seconds
        next_send = 0.0
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= next_send:
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # GCS, invalid autopilot
                if send is not None:
                    send(self.conn)
                next_send = now + every_s
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            while msg is not None:
                kind = msg.get_type()
                if kind == "LOCAL_POSITION_NED":
                    self.lpn.append(msg)
                elif kind == "HEARTBEAT":
                    self.heartbeats.append(msg)
                elif kind == "NAMED_VALUE_INT":
                    self.named[msg.name] = msg.value
                elif kind == "COMMAND_ACK":
                    self.acks.append(msg)
                msg = self.conn.recv_match(blocking=False)

    def pump_until(self, done, timeout_s: float, send=None, what: str = "the condition") -> None:
        """Receive (and ``send``) in 0.1 s slices until ``done()``; fails after ``timeout_s``:
        a slow-starting or starved stand-in gets time, a broken one still fails."""
        end = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > end:
                raise AssertionError(f"{what} not met within {timeout_s} s")
            self.pump(0.1, send)

    def state(self) -> np.ndarray:
        """The last reported state in the scenario frame (x east, y north)."""
        m = self.lpn[-1]
        return np.array([m.y, m.x, m.vy, m.vx])

    def until_at_rest(self, timeout_s: float = 15.0) -> None:
        """Send nothing until the vehicle reports velocity 0 (it brakes by itself)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.pump(0.3)
            if self.lpn and abs(self.lpn[-1].vx) + abs(self.lpn[-1].vy) == 0.0:
                return
        raise AssertionError(f"vehicle not at rest after {timeout_s} s: {self.lpn[-1] if self.lpn else None}")

    def close(self) -> None:
        self.conn.close()


def _setpoint(mask: int, frame: int = 1, pos=(0.0, 0.0), vel=(0.0, 0.0), acc=(0.0, 0.0)):
    def send(conn) -> None:
        conn.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, pos[0], pos[1], -20.0, vel[0], vel[1], 0.0,
                                                    acc[0], acc[1], 0.0, 0.0, 0.0)
    return send


def _start(tmp_path: Path, run: str, endpoint: str, *extra: str) -> tuple[subprocess.Popen, int, Path]:
    port = _udp_port()
    log = tmp_path / f"{run}.log"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-m", "experiments", "sim-vehicle", "--id", "uav_0", "--mavlink",
                                 f"udpin:127.0.0.1:{port}", "--scenario", str(_scenario(tmp_path)), "--run", run,
                                 "--connect", endpoint, *extra], stdout=f, stderr=subprocess.STDOUT, env=env,
                                cwd=ROOT)
    return proc, port, log


def _stop(proc: subprocess.Popen, log: Path) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        rc = proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"stand-in did not end on SIGTERM; log:\n{log.read_text()}")
    assert rc == 0, f"stand-in exited {rc}; log:\n{log.read_text()}"


@pytest.fixture(scope="module")
def mesh():
    """A router on a free loopback port and what the stand-ins publish on it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    got: dict[str, list] = {"truth": [], "detections": []}
    with open_session(MeshConfig(mode="router", listen=(endpoint,))) as session:
        def on(kind):
            return lambda sample: got[kind].append(codec.decode(sample.payload.to_bytes()))
        subs = [session.declare_subscriber(keys.truth("sv"), on("truth")),
                session.declare_subscriber(keys.detections("sv", "uav_0"), on("detections"))]
        yield endpoint, got, session
        for s in subs:
            s.undeclare()


@pytest.fixture(scope="module")
def px4(mesh, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sv")
    proc, port, log = _start(tmp, "sv", mesh[0])
    client = Client(port)
    try:
        try:
            client.pump_until(lambda: client.lpn, 30.0, what="a LOCAL_POSITION_NED")
        except AssertionError as e:
            raise AssertionError(f"{e}; log:\n{log.read_text()}") from None
        yield client, proc, log
    finally:
        client.close()
        _stop(proc, log)


def test_frames_and_type_masks_are_the_stated_ones():
    assert sv.ned_of([1.0, 2.0, 3.0, 4.0]) == (2.0, 1.0, 4.0, 3.0)   # x east, y north -> NED
    assert sv.scenario_of(north=2.0, east=1.0) == (1.0, 2.0)
    # bits set = ignored: 3135 uses afx..afz, 3527 vx..vz, 3576 x..z (yaw, yaw rate ignored)
    assert sv.MASK_ACCELERATION == 0b110000111111 and sv.MASK_VELOCITY == 0b110111000111
    assert sv.MASK_POSITION == 0b110111111000
    sp, why = sv.setpoint_of(1234, 1, dict(x=0, y=0, vx=0, vy=0, afx=0, afy=0), 0.0)
    assert sp is None and why == "mask"
    sp, why = sv.setpoint_of(sv.MASK_VELOCITY, 8, dict(x=0, y=0, vx=1, vy=0, afx=0, afy=0), 0.0)
    assert sp is None and why == "frame"


def test_heartbeat_as_px4_and_local_position_at_10_hz(px4):
    client, _, _ = px4
    client.pump(2.5)
    hb = client.heartbeats[-1]
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == 6 << 16 and hb.base_mode & 128  # OFFBOARD, armed (no --require-arm)
    stamps = np.array([m.time_boot_ms for m in client.lpn])
    gaps = np.diff(stamps)
    assert np.all(gaps > 0)
    assert np.median(gaps) == pytest.approx(100, abs=1)   # 10 Hz on the vehicle clock
    span_s = (stamps[-1] - stamps[0]) / 1000
    assert (len(stamps) - 1) / span_s == pytest.approx(10, rel=0.1)
    assert len(client.heartbeats) >= int(span_s) - 1   # 1 Hz (heartbeats carry no stamp)
    assert client.lpn[-1].z == pytest.approx(-sv.DEFAULT_ALTITUDE_M)
    x, y = client.state()[:2]
    assert (x, y) == pytest.approx((0.0, 0.0))   # the scenario's start, at rest


def _rates(lpn: list) -> tuple[np.ndarray, np.ndarray]:
    """Accelerations between consecutive samples (scenario axes, shape (n, 2)) and their times."""
    t = np.array([m.time_boot_ms for m in lpn]) / 1000
    v = np.array([[m.vy, m.vx] for m in lpn])
    return np.diff(v, axis=0) / np.diff(t)[:, None], t[1:]


def test_acceleration_setpoints_accelerate_as_the_point_mass(px4):
    client, _, _ = px4
    client.until_at_rest()
    before = len(client.lpn)
    # NED afx = 1 (north), afy = 0.5 (east): scenario u = (0.5, 1.0)
    client.pump_until(lambda: len(client.lpn) >= before + 20, 20.0, _setpoint(sv.MASK_ACCELERATION, acc=(1.0, 0.5)))
    inside = client.lpn[before + 5:-1]  # well after the first setpoint and before the last
    acc, _ = _rates(inside)
    assert len(acc) >= 8
    np.testing.assert_allclose(acc, np.tile([0.5, 1.0], (len(acc), 1)), atol=TOL * 20)


def test_velocity_setpoints_then_braking_after_half_a_second(px4):
    client, _, _ = px4
    client.until_at_rest()
    # NED vx = 3 (north), vy = -2 (east): reached in |v| / a_max = 0.72 s
    client.pump_until(lambda: np.allclose(client.state()[2:], [-2.0, 3.0], atol=TOL, rtol=0.0), 20.0,
                      _setpoint(sv.MASK_VELOCITY, vel=(3.0, -2.0)), what="the asked velocity")
    v = client.state()[2:]
    np.testing.assert_allclose(v, [-2.0, 3.0], atol=TOL)
    t_last_seen = client.lpn[-1].time_boot_ms / 1000   # the last setpoint went out after this sample
    n = len(client.lpn)
    client.until_at_rest()
    after = client.lpn[n:]
    moving = [m for m in after if abs(m.vx - 3.0) < TOL and abs(m.vy + 2.0) < TOL]
    braking = [m for m in after if abs(m.vx - 3.0) >= TOL or abs(m.vy + 2.0) >= TOL]
    assert moving and braking
    t_brake = braking[0].time_boot_ms / 1000
    # the setpoint holds SETPOINT_TIMEOUT_S after the last one arrived (sent within one send
    # period, 0.05 s, of that sample), then the point mass brakes at full deceleration
    assert sv.SETPOINT_TIMEOUT_S - 0.1 <= t_brake - t_last_seen <= sv.SETPOINT_TIMEOUT_S + 0.25
    acc, _ = _rates([moving[-1], *braking])
    assert np.all(np.hypot(acc[:, 0], acc[:, 1]) <= A_MAX * (1 + 1e-3))
    assert abs(after[-1].vx) + abs(after[-1].vy) == 0.0   # 3.6 m/s at 5 m/s^2: stopped in 0.72 s


def test_position_setpoints_reach_the_point_without_overshoot(px4):
    client, _, _ = px4
    client.until_at_rest()
    x0, y0 = client.state()[:2]
    goal = (x0 - 4.0, y0 + 6.0)             # scenario (x east, y north)
    before = len(client.lpn)
    client.pump_until(lambda: (np.hypot(*(client.state()[:2] - goal)) < 0.05 and np.hypot(*client.state()[2:]) < 0.05),
                      30.0, _setpoint(sv.MASK_POSITION, pos=(goal[1], goal[0])), what="the goal")  # NED (north, east)
    s = client.state()
    assert s[:2] == pytest.approx(goal, abs=0.05)
    assert np.hypot(*s[2:]) < 0.05
    path = np.array([[m.y, m.x] for m in client.lpn[before:]])
    dist = np.hypot(path[:, 0] - goal[0], path[:, 1] - goal[1])
    assert np.all(np.diff(dist) <= 1e-3)     # always closer (no overshoot)
    speeds = np.array([math.hypot(m.vx, m.vy) for m in client.lpn[before:]])
    assert speeds.max() <= V_MAX


def test_unknown_masks_and_frames_are_ignored_and_counted(px4):
    client, _, _ = px4
    client.until_at_rest()
    client.named.clear()
    client.pump_until(lambda: "sp_ignored" in client.named, 10.0, what="a heartbeat's counters")
    ignored0, applied0 = client.named["sp_ignored"], client.named["sp_applied"]
    x0 = client.state()
    sent = [0]

    def bad(conn) -> None:
        _setpoint(1234, vel=(3.0, 3.0))(conn)                        # no such mask
        _setpoint(sv.MASK_VELOCITY, frame=8, vel=(3.0, 3.0))(conn)    # MAV_FRAME_BODY_NED
        sent[0] += 2

    client.pump(1.0, bad)
    client.pump_until(lambda: client.named["sp_ignored"] - ignored0 >= sent[0], 10.0, what="every bad setpoint counted")
    client.pump(1.2)                          # and no more than were sent
    assert client.named["sp_ignored"] - ignored0 == sent[0]
    assert client.named["sp_applied"] == applied0
    np.testing.assert_array_equal(client.state(), x0)   # did not move


def test_detection_reports_and_truths_follow_the_worlds_targets(px4, mesh, tmp_path):
    client, _, _ = px4
    _, got, _ = mesh
    client.pump_until(lambda: min(len(got["detections"]), len(got["truth"])) >= 5, 15.0, what="5 reports and truths")
    reports = [m for m in got["detections"] if isinstance(m, DetectionReport)]
    truths = [m for m in got["truth"] if isinstance(m, Truth)]
    assert len(reports) >= 5 and len(truths) >= 5
    steps = [r.header.step for r in reports]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    assert all(r.header.sender == "uav_0" and r.frame == "map" for r in reports)
    assert all(t.header.sender == "sim_uav_0" and set(t.agent_states) == {"uav_0"} and t.roster == ("uav_0",)
               for t in truths)
    # the targets of step k are the world's of the same seed (the world core, k steps on)
    sc = load_scenario(_scenario(tmp_path))
    streams = world_core.world_streams(sc)
    ws = world_core.new_world(sc, streams.init, realtime=True)
    by_step = {t.header.step: t for t in truths}
    for k in range(max(by_step) + 1):
        ws, _ = world_core.sense(ws, (), streams.cameras)
        ws, truth = world_core.advance(ws, (), streams.truth)
        if k in by_step:
            assert set(by_step[k].target_states) == set(truth.target_states)
            for tid, s in truth.target_states.items():
                np.testing.assert_array_equal(by_step[k].target_states[tid], s)


@pytest.mark.processes
def test_ardupilot_heartbeat_and_require_arm(mesh, tmp_path):
    reports: list = []
    sub = mesh[2].declare_subscriber(keys.detections("sv_ardu", "uav_0"),
                                     lambda sample: reports.append(codec.decode(sample.payload.to_bytes())))
    proc, port, log = _start(tmp_path, "sv_ardu", mesh[0], "--autopilot", "ardupilot", "--require-arm",
                             "--frame", "camera")
    client = Client(port)
    try:
        try:
            client.pump_until(lambda: client.heartbeats and client.lpn and "sp_ignored" in client.named, 30.0,
                              what="a heartbeat, a position and the counters")
        except AssertionError as e:
            raise AssertionError(f"{e}; log:\n{log.read_text()}") from None
        hb = client.heartbeats[-1]
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 4  # GUIDED
        assert not hb.base_mode & 128                                                          # disarmed
        x0 = client.state()
        client.pump(1.0, _setpoint(sv.MASK_VELOCITY, vel=(2.0, 0.0)))
        np.testing.assert_array_equal(client.state(), x0)     # disarmed: setpoints ignored
        client.pump_until(lambda: client.named["sp_ignored"] > 0, 10.0, what="the ignored setpoints counted")
        assert client.named["sp_ignored"] > 0 and client.named["sp_applied"] == 0
        client.conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        client.conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10)
        client.pump_until(lambda: len(client.acks) >= 2 and client.heartbeats[-1].base_mode & 128, 10.0,
                          what="both acks and an armed heartbeat")
        results = {a.command: a.result for a in client.acks}
        assert results[mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM] == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert results[mavutil.mavlink.MAV_CMD_NAV_TAKEOFF] == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
        assert client.heartbeats[-1].base_mode & 128
        client.pump_until(lambda: np.allclose(client.state()[2:], [0.0, 2.0], atol=TOL, rtol=0.0), 15.0,
                          _setpoint(sv.MASK_VELOCITY, vel=(2.0, 0.0)), what="the asked velocity")
        np.testing.assert_allclose(client.state()[2:], [0.0, 2.0], atol=TOL)  # north 2 m/s: scenario vy
        # --frame camera: offsets from the footprint's centre, inside the half widths
        sc = load_scenario(_scenario(tmp_path))
        assert reports and all(r.frame == "camera" for r in reports)
        offsets = np.vstack([r.positions_m for r in reports] + [np.zeros((0, 2))])
        assert np.all(np.abs(offsets) <= np.asarray(sc.agents.camera.half_width_m) + 5 * 3.0)
    finally:
        sub.undeclare()
        client.close()
        _stop(proc, log)


def test_position_mode_closes_in_without_overshoot_from_anywhere():
    sc = load_scenario(SMALL)
    limits = sv.agent_limits(sc, "uav_0")
    rng = np.random.default_rng(3)
    for _ in range(20):
        state = np.array([*rng.uniform(-200, 200, 2), 0.0, 0.0])
        goal = tuple(rng.uniform(-200, 200, 2))
        sp = sv.Setpoint("position", goal, 0.0)
        dist = []
        for _ in range(int(60 / sv.TICK_S)):
            state = sv.vehicle_tick(state, sp, limits, sv.TICK_S)
            dist.append(math.hypot(state[0] - goal[0], state[1] - goal[1]))
        assert np.all(np.diff(dist) <= 1e-9) and dist[-1] < 0.01
        assert math.hypot(state[2], state[3]) < 0.01


def test_velocity_mode_is_reached_at_the_acceleration_bound():
    sc = load_scenario(SMALL)
    limits = sv.agent_limits(sc, "uav_0")
    state = np.zeros(4)
    sp = sv.Setpoint("velocity", (6.0, -8.0), 0.0)          # |v| = 10 m/s: 2 s at 5 m/s^2
    speeds = []
    for _ in range(int(3 / sv.TICK_S)):
        nxt = sv.vehicle_tick(state, sp, limits, sv.TICK_S)
        assert math.hypot(*(nxt[2:] - state[2:])) <= A_MAX * sv.TICK_S * (1 + 1e-9)
        state = nxt
        speeds.append(math.hypot(state[2], state[3]))
    np.testing.assert_allclose(state[2:], [6.0, -8.0], atol=1e-9)
    reached = next(i for i, v in enumerate(speeds) if v > 10.0 - 1e-9) + 1   # ticks
    assert reached * sv.TICK_S == pytest.approx(2.0, abs=sv.TICK_S)
    assert sv.commanded_accel(state, None, limits, sv.TICK_S) == pytest.approx([-3.0, 4.0])  # brake at a_max


def test_the_stand_ins_truths_of_a_step_are_read_as_one():
    from common.messages import Footprint, Header
    from experiments.run.recorder import Record, merge_stand_in_truths

    def truth(sender: str, step: int, agent: str, silent: bool = False) -> Truth:
        fp = Footprint(agent, step, (1.0, 2.0), (10.0, 5.0), 1.0, 0.01)
        return Truth(header=Header(sender, step, step * 0.5), agent_states={agent: np.full(4, float(step))},
                     target_states={0: np.arange(4.0)}, footprints=(fp,), roster=(agent,),
                     silent=(agent,) if silent else (), lost=(), detection_truth={agent: (0, -1)})

    world = Record(0.0, "w", truth("world", 0, "uav_9"), 7)
    records = [Record(0.1, "t", truth("sim_uav_1", 0, "uav_1", silent=True), 10), world,
               Record(0.2, "t", truth("sim_uav_0", 0, "uav_0"), 11),
               Record(0.3, "t", truth("sim_uav_0", 1, "uav_0"), 12),
               Record(0.4, "s", "other", 1)]
    merged = merge_stand_in_truths(records)
    assert [r.t_recv_s for r in merged] == [0.0, 0.2, 0.3, 0.4]   # each group where its last record was
    assert merged[0] is world and merged[3] is records[4]
    step0 = merged[1].message
    assert step0.header.sender == "sim" and step0.header.step == 0 and merged[1].n_bytes == 21
    assert list(step0.agent_states) == ["uav_0", "uav_1"] and step0.roster == ("uav_0", "uav_1")
    assert step0.silent == ("uav_1",) and [f.sender for f in step0.footprints] == ["uav_0", "uav_1"]
    assert step0.detection_truth == {"uav_0": (0, -1), "uav_1": (0, -1)}
    np.testing.assert_array_equal(step0.target_states[0], np.arange(4.0))
    assert merged[2].message.roster == ("uav_0",)
