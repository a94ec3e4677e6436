"""The agent's sensor port over the mesh (agent/ports/vehicle.py, agent.receive's detector rules):
camera-frame to map frame, out-of-frame and malformed reports dropped and counted, and the
agent process counting what its detector sent it."""

from __future__ import annotations

import re
import time
import uuid

import numpy as np
import pytest

from agent import receive
from agent.ports.vehicle import (DetectorSensor, OnboardConfig, OnboardPorts, PlacedReport, footprint_at, map_positions,
                           merge_detections, place_report)
from agent.ports.mavlink import MavlinkConfig
from common import codec, keys
from common.config import CameraConfig, load_scenario
from common.edges import EdgeCounters
from common.messages import DetectionReport, Header
from common.session import MeshConfig, SenderQueues, free_port, open_session

import test_mavlink as tm

CAMERA = CameraConfig(half_width_m=(100.0, 75.0), sigma_disc_m=2.0, sigma_lens=0.02)


def report(frame, positions, variances, ids, sender="uav_0", step=0, t_s=1.0):
    return DetectionReport(Header(sender, step, t_s), frame, np.array(positions, dtype=float).reshape(-1, 2),
                           np.array(variances, dtype=float), np.array(ids, dtype=np.int64))


def test_camera_frame_is_an_offset_from_the_vehicle_in_scenario_axes():
    r = report("camera", [[10.0, -5.0], [0.0, 0.0]], [4.0, 4.0], [1, 2])
    assert map_positions(r, (300.0, 200.0)).tolist() == [[310.0, 195.0], [300.0, 200.0]]
    m = report("map", [[10.0, -5.0]], [4.0], [1])
    assert map_positions(m, (300.0, 200.0)).tolist() == [[10.0, -5.0]]


def test_out_of_frame_detections_are_dropped_and_counted():
    # footprint at (0, 0), half widths 100 x 75, sigma 2 m: the edge plus 3 sigma is in frame
    r = report("map", [[50.0, 0.0], [106.0, 0.0], [106.1, 0.0], [0.0, -80.9], [0.0, 500.0]], [4.0] * 5,
               [0, 1, 2, 3, 4])
    placed, out = place_report(r, np.array([0.0, 0.0, 3.0, 0.0]), CAMERA)
    assert out == 2 and placed.target_ids.tolist() == [0, 1, 3]
    # the same in the camera frame with the vehicle elsewhere
    rc = report("camera", [[50.0, 0.0], [106.1, 0.0]], [4.0, 4.0], [0, 2])
    placed, out = place_report(rc, np.array([1000.0, -20.0, 0.0, 0.0]), CAMERA)
    assert out == 1 and placed.positions_m.tolist() == [[1050.0, -20.0]]


def test_the_step_takes_each_targets_newest_and_the_newest_reports_unknowns():
    a = PlacedReport(1.0, 7, np.array([[1.0, 1.0], [2.0, 2.0], [9.0, 9.0]]), np.array([4.0, 4.0, 5.0]),
                     np.array([3, -1, 5]))
    b = PlacedReport(1.1, 8, np.array([[1.5, 1.5], [4.0, 4.0]]), np.array([4.0, 6.0]), np.array([3, -1]))
    dets, superseded = merge_detections([b, a], "uav_0", 12)
    assert [(d.target_id, d.position_m, d.variance_m2) for d in dets] == [
        (3, (1.5, 1.5), 4.0), (5, (9.0, 9.0), 5.0), (-1, (4.0, 4.0), 6.0)]
    assert [d.index for d in dets] == [0, 1, 2] and {(d.sender, d.step) for d in dets} == {("uav_0", 12)}
    assert superseded == 2
    assert len({d.key for d in dets}) == 3


class FakeVehicle:
    def __init__(self, state, t_s=1.0):
        self.state, self.t_s, self.commands = np.array(state, dtype=float), t_s, []

    def start(self):
        pass

    def latest(self):
        return None if self.state is None else type("VS", (), {"state": self.state, "t_s": self.t_s})()

    def pose_at(self, t_s):
        return self.state if abs(t_s - self.t_s) <= 1.0 else None

    def command(self, u, step):
        self.commands.append((np.array(u), step))

    def close(self):
        pass


def test_detector_sensor_counts_malformed_refused_unplaced_and_out_of_frame():
    sc = load_scenario(tm.SMALL).with_overrides(agents=2)
    rs = receive.new_state("uav_0", sc, realtime=True)
    edges = EdgeCounters()
    q = SenderQueues(64, edges, ("uav_0",))
    sensor = DetectorSensor("uav_0", CAMERA, edges, q)
    key = "swarmtrack/r/agent/uav_0/detections"
    good = report("camera", [[10.0, 0.0], [400.0, 0.0]], [4.0, 4.0], [0, 1])
    for payload, sender in ((codec.encode(good), "uav_0"), (b"\x93garbage", "?"),
                            (codec.encode(report("map", [[0, 0]], [4.0], [2], sender="uav_1")), "?"),
                            (codec.encode(report("map", [[0, 0]], [4.0], [2], t_s=50.0)), "uav_0")):
        q.put("detections", sender, key, payload)
    dets = sensor.collect(rs, 3, FakeVehicle([100.0, 50.0, 0.0, 0.0]).pose_at)
    assert [(d.target_id, d.position_m) for d in dets] == [(0, (110.0, 50.0))]
    s = sensor.stats
    assert (s.reports, s.malformed, s.refused, s.unplaced, s.detections, s.out_of_frame) == (1, 1, 1, 1, 1, 1)
    assert edges.get("detections", "?", "malformed") == 1
    assert edges.get("detections", "uav_0", "refused") == 2  # unplaced + out of frame
    assert edges.get("detections", "?", "refused") == 1


def test_onboard_ports_build_the_sense_a_world_would_send():
    sc = load_scenario(tm.SMALL).with_overrides(agents=3)
    rs = receive.new_state("uav_1", sc, realtime=True)
    edges = EdgeCounters()
    q = SenderQueues(64, edges, ("uav_1",))
    q.put("detections", "uav_1", "k", codec.encode(report("map", [[5.0, 5.0]], [4.0], [1], sender="uav_1")))
    clock = [1000.0]
    veh = FakeVehicle([0.0, 0.0, 1.0, 2.0])
    ports = OnboardPorts("uav_1", 0.5, 9, frozenset(sc.agent_ids()), veh, DetectorSensor("uav_1", CAMERA, edges, q),
                         start_unix_s=999.0, wall=lambda: clock[0])
    sense = ports.next_sense(rs, frozenset({"uav_2", "uav_1", "stranger"}))
    assert sense.header.step == 2 and sense.header.sender == receive.WORLD and sense.agent == "uav_1"
    assert sense.roster == ("uav_1", "uav_2") and not sense.final
    assert sense.footprint == footprint_at("uav_1", 2, (0.0, 0.0), CAMERA)
    assert [d.target_id for d in sense.detections] == [1] and sense.state.tolist() == [0.0, 0.0, 1.0, 2.0]
    assert codec.decode(codec.encode(sense), expected_kind="sense").header.step == 2
    # the step done: nothing until the next one begins; past the run's end: the last step, final
    rs2 = receive.begin_step(rs, sense)[0]
    assert ports.next_sense(rs2, frozenset()) is None and 0 < ports.wait_s(2) <= 0.2
    clock[0] = 1100.0
    last = ports.next_sense(rs2, frozenset())
    assert last.header.step == 9 and last.final
    # no fresh vehicle state: no step
    veh.state = None
    assert ports.next_sense(rs2, frozenset()) is None


def test_the_sensor_must_be_the_detector_with_a_vehicle():
    with pytest.raises(ValueError, match="detector"):
        OnboardConfig(mavlink=MavlinkConfig(url="udpout:127.0.0.1:1"), sensor="world")


@pytest.mark.processes
def test_the_agent_process_drops_and_counts_what_its_detector_sends(tmp_path):
    """Over the mesh: good, out-of-frame, malformed, wrong-sender and oversized reports."""
    zport, mport = free_port(), free_port()
    run = f"det-{uuid.uuid4().hex[:6]}"
    with open_session(MeshConfig(mode="router", listen=(f"tcp/127.0.0.1:{zport}",))) as router:
        ap = tm.Autopilot(mport, start_ned=(20.0, -30.0))   # scenario (-30, 20)
        det = tm.Detector(router, run, ap)
        _, proc = tm.start_agent(tmp_path, zport, mport, run=run)
        shares: list[float] = []
        share_sub = router.declare_subscriber(keys.share(run, "uav_0"), lambda _: shares.append(time.monotonic()))
        try:
            assert tm.wait_until(lambda: len(ap.setpoints) >= 3 or proc.poll() is not None, 60), "no setpoint"
            det.extra += [det.report("camera", [[10.0, 0.0], [500.0, 0.0]], [4.0, 4.0], [0, 1]),   # 1 out
                          det.report("map", [[-30.0, 20.0], [-30.0, 900.0]], [4.0, 4.0], [-1, -1]),  # 1 out
                          b"\x00\x01not msgpack", b"\x00" * 100_000,
                          det.report("map", [[-30.0, 20.0]], [4.0], [3], sender="uav_7")]
            assert tm.wait_until(lambda: not det.extra, 5)
            # a step reads the reports that came before it began: two whole steps after the last
            # one was put have taken every report in, however slow the machine
            sent = len(shares)
            assert tm.wait_until(lambda: len(shares) >= sent + 3 or proc.poll() is not None, 60), "the agent stopped"
        finally:
            out = tm.end_agent(proc)
            share_sub.undeclare()
            det.close()
            ap.close()
    m = re.search(r"detector: reports (\d+), malformed (\d+), refused (\d+), unplaced (\d+), detections (\d+), "
                  r"out of frame (\d+)", out)
    assert m, out[-3000:]
    reports, malformed, refused, unplaced, detections, out_of_frame = map(int, m.groups())
    assert (malformed, refused, out_of_frame) == (1, 1, 2), out[-3000:]
    assert detections >= 1 and reports >= 10  # an unknown one may be superseded by a newer, empty frame
    assert proc.returncode == 0
