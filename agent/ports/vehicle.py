"""The agent's two ports, and the onboard adapters that feed the unchanged core.

The core (``agent.core.core_step``) takes a :class:`~common.messages.Sense` per step: own
state, footprint, detections, roster. Two ports provide it:

- the *vehicle port*: own state in (with the vehicle's time), setpoint out;
- the *sensor port*: camera footprint and detections in.

Adapters (``python -m agent --vehicle ... --sensor ...``):

- ``world`` (the default): the simulated world over the mesh is both ports at once: its
  ``Sense`` comes in, the ``Cmd`` goes out (``agent.node``; today's path, untouched).
- ``mavlink``: the vehicle port over MAVLink (``agent.ports.mavlink.MavlinkVehicle``).
- ``detector``: the sensor port over the mesh: an onboard detector publishes
  :class:`~common.messages.DetectionReport` s on ``common.keys.detections(run, id)``
  (:class:`DetectorSensor`).

:class:`OnboardPorts` puts a vehicle and a sensor port together: in vehicle mode the agent
runs in realtime with no world, and each step ``k`` begins at the wall-clock time
``start_unix_s + k dt_s`` (``--epoch-s``: give every agent of a team and its stand-ins
the same, so that their step numbers agree; default the agent's own start). At each step the
node's realtime loop asks :meth:`OnboardPorts.next_sense` for the Sense a world would have
sent -- the newest vehicle state, the footprint of the scenario's camera centred below it,
the detections that arrived since the last step, the roster (this agent and the team's
peers whose liveliness tokens are present) -- steps the core exactly as in world mode, sends
the input to the vehicle port (:meth:`OnboardPorts.command`) and publishes its ``Share`` and
``Cmd`` (peers and the recorder then work as today). No fresh vehicle state (older than the
link timeout): no step (logged); the steps missed are skipped, as a realtime agent skips
Senses.

The detector's reports (receive rules in ``agent.receive``)
-----------------------------------------------------------
A report that fails decoding is *malformed*; one whose header names another agent is
*refused*; one whose exposure time (``header.t_s``, the vehicle's clock) cannot be placed on
the vehicle's recent track (more than the link timeout outside it) is *unplaced*. A
camera-frame position is the offset from the camera centre in scenario axes: the map
position is the offset plus the vehicle's position at the exposure time. A detection outside
the footprint at that pose (beyond ``agent.receive.OUT_OF_FRAME_SIGMAS`` of its noise) is
*out of frame*. All of these are dropped and counted (:class:`DetectorStats`, logged at the
end; at the edge as ``detections`` malformed / refused). Of the reports since the last step,
each identified target keeps its newest detection, and unidentified ones (target id -1) come
from the newest report only (the others are *superseded*, not counted as faults).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, fields, replace
from typing import Callable

import numpy as np

from agent import receive
from agent.ports.mavlink import MavlinkConfig
from common import codec
from common.config import CameraConfig
from common.edges import EdgeCounters
from common.messages import Detection, DetectionReport, Footprint, Header, Sense
from common.session import SenderQueues

log = logging.getLogger("swarmtrack.agent")

VEHICLES = ("world", "mavlink")
SENSORS = ("world", "detector")
REPORT_QUEUE = 64            # detector reports held between two steps (a 10 Hz detector, dt up to 6 s)
_HAS_INDEX = "index" in {f.name for f in fields(Detection)}


@dataclass(frozen=True)
class OnboardConfig:
    """The onboard ports of ``python -m agent --vehicle mavlink``.

    Attributes
    ----------
    mavlink : MavlinkConfig
    sensor : str
        ``"detector"``.
    start_unix_s : float or None
        Wall-clock time of step 0 (None: when the agent starts).
    """

    mavlink: MavlinkConfig
    sensor: str = "detector"
    start_unix_s: float | None = None

    def __post_init__(self) -> None:
        if self.sensor != "detector":
            raise ValueError(f"sensor {self.sensor!r}: with a vehicle port the sensor is the onboard 'detector'")
        if self.start_unix_s is not None and not math.isfinite(self.start_unix_s):
            raise ValueError(f"start_unix_s {self.start_unix_s!r}: expected a finite UNIX time")


class StampedQueues(SenderQueues):
    """:class:`common.session.SenderQueues` that remembers when anything last arrived
    (``last_s``, ``time.monotonic``): the link watchdog's view of the mesh."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.last_s: float | None = None

    def put(self, kind: str, sender: str | None, key: str, payload: bytes) -> None:
        super().put(kind, sender, key, payload)
        self.last_s = time.monotonic()


# --------------------------------------------------------------------------- pure helpers


def footprint_at(agent_id: str, step: int, center_m, camera: CameraConfig) -> Footprint:
    """The scenario camera's footprint centred at ``center_m`` (the vehicle's position)."""
    return Footprint(sender=agent_id, step=int(step), center_m=(float(center_m[0]), float(center_m[1])),
                     half_width_m=(float(camera.half_width_m[0]), float(camera.half_width_m[1])),
                     sigma_disc_m=float(camera.sigma_disc_m), sigma_lens=float(camera.sigma_lens))


def map_positions(report: DetectionReport, center_m) -> np.ndarray:
    """A report's positions in the map frame, shape (m, 2): camera-frame offsets plus the
    camera centre (the vehicle's position at exposure), map-frame ones as they are."""
    pos = np.asarray(report.positions_m, dtype=float).reshape(-1, 2)
    if report.frame == "camera":
        return pos + np.asarray(center_m, dtype=float).reshape(1, 2)
    return pos


@dataclass(frozen=True, eq=False)
class PlacedReport:
    """A report's detections that are in frame, in the map frame.

    Attributes
    ----------
    t_s : float
    frame_step : int
        The detector's frame counter.
    positions_m : ndarray, shape (m, 2)
    variances_m2 : ndarray, shape (m,)
    target_ids : ndarray, shape (m,), int64
    """

    t_s: float
    frame_step: int
    positions_m: np.ndarray
    variances_m2: np.ndarray
    target_ids: np.ndarray


def place_report(report: DetectionReport, pose, camera: CameraConfig) -> tuple[PlacedReport, int]:
    """``report`` placed at the vehicle's ``pose`` (4,) of its exposure: the in-frame
    detections and how many were out of frame."""
    center = np.asarray(pose, dtype=float)[:2]
    pos = map_positions(report, center)
    var = np.asarray(report.variances_m2, dtype=float).reshape(-1)
    ids = np.asarray(report.target_ids, dtype=np.int64).reshape(-1)
    keep = receive.in_frame(pos, var, center, camera.half_width_m)
    return (PlacedReport(float(report.header.t_s), int(report.header.step), pos[keep], var[keep], ids[keep]),
            int(np.count_nonzero(~keep)))


def merge_detections(placed: list[PlacedReport], agent_id: str, step: int) -> tuple[tuple[Detection, ...], int]:
    """The step's detections from the reports since the last step, and how many were superseded.

    Identified targets: each one's newest detection, sorted by target id; then the
    unidentified ones of the newest report, in its order. ``index`` is the position in that list.
    """
    ordered = sorted(placed, key=lambda r: (r.t_s, r.frame_step))
    newest: dict[int, tuple[tuple[float, float], float]] = {}
    unknown: list[tuple[tuple[float, float], float]] = []
    total = 0
    for r in ordered:
        total += len(r.target_ids)
        unknown = []
        for (x, y), var, tid in zip(r.positions_m.tolist(), r.variances_m2.tolist(), r.target_ids.tolist()):
            if tid >= 0:
                newest[tid] = ((x, y), var)
            else:
                unknown.append(((x, y), var))
    items = [(tid, *newest[tid]) for tid in sorted(newest)] + [(-1, pos, var) for pos, var in unknown]
    dets = []
    for i, (tid, pos, var) in enumerate(items):
        extra = {"index": i} if _HAS_INDEX else {}
        dets.append(Detection(sender=agent_id, step=int(step), target_id=int(tid), position_m=pos, variance_m2=var,
                              **extra))
    return tuple(dets), total - len(dets)


# --------------------------------------------------------------------------- the detector


@dataclass(frozen=True)
class DetectorStats:
    """What the detector port took and dropped (cumulative; see the module docstring)."""

    reports: int = 0
    malformed: int = 0
    refused: int = 0
    unplaced: int = 0
    detections: int = 0
    out_of_frame: int = 0
    superseded: int = 0

    def line(self) -> str:
        return ", ".join(f"{f.name.replace('_', ' ')} {getattr(self, f.name)}" for f in fields(self))


KIND = "detections"


class DetectorSensor:
    """The sensor port over the mesh: drains the detector's reports once per step."""

    def __init__(self, agent_id: str, camera: CameraConfig, edges: EdgeCounters, queue: SenderQueues):
        self.me, self.camera, self.edges, self.queue = agent_id, camera, edges, queue
        self.stats = DetectorStats()

    def collect(self, rs: receive.ReceiveState, step: int, pose_at: Callable[[float], np.ndarray | None]
                ) -> tuple[Detection, ...]:
        """The detections of ``step`` (every report queued since the last call, counted)."""
        s = self.stats
        placed = []
        for kind, sender, _, payload in self.queue.drain():
            try:
                report = codec.decode(payload, expected_kind=KIND)
            except codec.DecodeError as exc:
                self.edges.add(kind, sender, "malformed")
                s = replace(s, malformed=s.malformed + 1)
                log.debug("malformed detector report: %s", exc)
                continue
            if not receive.report_applies(rs, report):
                self.edges.add(kind, sender, "refused")
                s = replace(s, refused=s.refused + 1)
                continue
            pose = pose_at(float(report.header.t_s))
            if pose is None:
                self.edges.add(kind, sender, "refused")
                s = replace(s, unplaced=s.unplaced + 1)
                continue
            p, out = place_report(report, pose, self.camera)
            self.edges.add(kind, sender, "refused", out)
            s = replace(s, reports=s.reports + 1, out_of_frame=s.out_of_frame + out)
            placed.append(p)
        dets, superseded = merge_detections(placed, self.me, step)
        self.stats = replace(s, detections=s.detections + len(dets), superseded=s.superseded + superseded)
        return dets


# --------------------------------------------------------------------------- vehicle + sensor -> Sense


class OnboardPorts:
    """A vehicle port and the detector as the source of the node's Senses (module docstring).

    Parameters
    ----------
    vehicle : object with ``start()``, ``latest()``, ``pose_at(t_s)``, ``command(u, step)``, ``close()``
        (:class:`agent.ports.mavlink.MavlinkVehicle`).
    sensor : DetectorSensor
    """

    def __init__(self, agent_id: str, dt_s: float, last_step: int, team: frozenset, vehicle, sensor: DetectorSensor,
                 start_unix_s: float | None = None, wall: Callable[[], float] = time.time):
        self.me, self.dt_s, self.last_step, self.team = agent_id, dt_s, last_step, team
        self.vehicle, self.sensor, self.wall = vehicle, sensor, wall
        self.start_unix_s = wall() if start_unix_s is None else float(start_unix_s)
        self.mesh_expected = True
        self._waiting_logged = False

    def step_now(self) -> int:
        """The step whose time has begun (negative before step 0)."""
        return math.floor((self.wall() - self.start_unix_s) / self.dt_s)

    def wait_s(self, done_step: int) -> float:
        """Seconds until the next step after ``done_step`` and after the one under way begins
        (at most 0.2: the loop's idle slice)."""
        nxt = max(done_step, self.step_now()) + 1
        return min(0.2, max(0.0, self.start_unix_s + nxt * self.dt_s - self.wall()))

    def next_sense(self, rs: receive.ReceiveState, alive: frozenset) -> Sense | None:
        """The Sense of the step that has begun, or None (not yet; run over; no vehicle state)."""
        if rs.step >= self.last_step:
            return None
        k = min(self.step_now(), self.last_step)
        if k <= rs.step or k < 0:
            return None
        vs = self.vehicle.latest()
        if vs is None:
            if not self._waiting_logged:
                log.warning("step %d: no vehicle state fresher than the link timeout: not stepping", k)
                self._waiting_logged = True
            return None
        if self._waiting_logged:
            log.info("step %d: vehicle state again: stepping", k)
            self._waiting_logged = False
        roster = tuple(sorted((set(alive) & self.team) | {self.me}))
        self.mesh_expected = len(roster) > 1 or self.sensor is not None
        dets = self.sensor.collect(rs, k, self.vehicle.pose_at)
        fp = footprint_at(self.me, k, vs.state[:2], self.sensor.camera)
        return Sense(header=Header(receive.WORLD, k, k * self.dt_s), agent=self.me, state=np.array(vs.state),
                     footprint=fp, detections=dets, roster=roster, final=k == self.last_step)

    def start(self) -> None:
        self.vehicle.start()

    def command(self, u_mps2, step: int) -> None:
        self.vehicle.command(u_mps2, step)

    def close(self) -> None:
        self.vehicle.close()
        log.info("detector: %s", self.sensor.stats.line())
