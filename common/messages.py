"""Message data types exchanged on the mesh (no encoding here: see ``common.codec``).

Every message carries a :class:`Header` (schema version, sender, step, sim time).
Arrays are numpy float64 in memory; the codec decides their wire form.
Positions are metres in the world frame, states are ``[x, y, vx, vy]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntFlag
from typing import Iterable, Iterator

import numpy as np

SCHEMA_VERSION = 4
UNKNOWN_TARGET = -1        # a detection's target_id when the camera gives no identity (and every false alarm's)
DETECTION_FRAMES = ("map", "camera")   # DetectionReport.frame
MAX_REPORT_DETECTIONS = 256            # detections in one DetectionReport
HELD_WINDOW_STEPS = 62   # steps a share's held masks and extra footprints cover (a mask fits an int64)


@dataclass(frozen=True)
class Header:
    """Who sent a message, for which step, at which simulated time."""

    sender: str
    step: int
    t_s: float
    version: int = SCHEMA_VERSION


@dataclass(frozen=True)
class Footprint:
    """Where one camera looked at one step: enough to add its knowledge gain (eq. 3.13)
    to any map without a raster.

    The gain in a cell centred at ``r`` inside the rectangle
    ``|r - center| <= half_width`` (per axis) is
    ``1 / (sigma_disc^2 + sigma_lens^2 |r - center|^2)`` (eq. 3.12/3.13).
    """

    sender: str
    step: int
    center_m: tuple[float, float]
    half_width_m: tuple[float, float]
    sigma_disc_m: float
    sigma_lens: float

    @property
    def order_key(self) -> tuple[int, str]:
        """Footprints are applied sorted by (step, sender)."""
        return (self.step, self.sender)


@dataclass(frozen=True)
class Detection:
    """A camera's noisy position measurement of one target.

    ``target_id`` is the target's id when the camera gives identities, else
    :data:`UNKNOWN_TARGET` (-1; a false alarm's always is). ``index`` is the detection's
    position in its sender's list of that step (0, 1, ...), so that a detection without
    identity still has a name.
    """

    sender: str
    step: int
    target_id: int
    position_m: tuple[float, float]
    variance_m2: float  # isotropic, eq. 3.12 at the detected position
    index: int = 0

    @property
    def key(self) -> tuple[str, int, int]:
        """Unique id of a measurement, so that each one is applied once: the target id when
        known, else ``-1 - index`` (negative, so never a target id)."""
        return (self.sender, self.step, self.target_id if self.target_id >= 0 else -1 - self.index)


@dataclass(frozen=True)
class TrackEstimate:
    """One agent's Kalman estimate of one target at ``step``.

    Attributes
    ----------
    state : ndarray, shape (4,)
    covariance : ndarray, shape (4, 4), symmetric positive definite
    """

    target_id: int
    step: int
    state: np.ndarray
    covariance: np.ndarray
    last_detection_step: int


@dataclass(frozen=True, eq=False)
class TrackTable:
    """One agent's track estimates column by column: estimate ``i`` is row ``i`` of every
    array. A Share carries its tracks in this form, so that decoding and fusing them are a few
    array operations rather than one object per track.

    Attributes
    ----------
    target_ids : ndarray, shape (n,), int64
    steps : ndarray, shape (n,), int64
        Step each estimate refers to.
    last_detection_steps : ndarray, shape (n,), int64
    states : ndarray, shape (n, 4), float64
    covariances : ndarray, shape (n, 4, 4), float64, each symmetric positive definite

    Build one with :meth:`of` or :meth:`empty`; iterating yields :class:`TrackEstimate` s
    (made on demand, their arrays views of the table's rows).
    """

    target_ids: np.ndarray
    steps: np.ndarray
    last_detection_steps: np.ndarray
    states: np.ndarray
    covariances: np.ndarray

    @classmethod
    def of(cls, estimates: Iterable[TrackEstimate]) -> TrackTable:
        """The table of ``estimates``, in their order (arrays copied; a state of any shape
        with 4 values and a covariance with 16 are taken)."""
        es = list(estimates)
        n = len(es)
        states = np.empty((n, 4))
        covariances = np.empty((n, 4, 4))
        for i, e in enumerate(es):
            states[i] = np.asarray(e.state, dtype=np.float64).reshape(4)
            covariances[i] = np.asarray(e.covariance, dtype=np.float64).reshape(4, 4)
        return cls(np.array([e.target_id for e in es], dtype=np.int64).reshape(n),
                   np.array([e.step for e in es], dtype=np.int64).reshape(n),
                   np.array([e.last_detection_step for e in es], dtype=np.int64).reshape(n),
                   states, covariances)

    @classmethod
    def empty(cls) -> TrackTable:
        """A table of no estimates."""
        return cls.of(())

    def __len__(self) -> int:
        return len(self.target_ids)

    def __iter__(self) -> Iterator[TrackEstimate]:
        for i, (tid, step, last) in enumerate(zip(self.target_ids.tolist(), self.steps.tolist(),
                                                  self.last_detection_steps.tolist())):
            yield TrackEstimate(tid, step, self.states[i], self.covariances[i], last)

    def equals(self, other: object) -> bool:
        """Whether ``other`` is a table of the same estimates in the same order (exact values)."""
        return isinstance(other, TrackTable) and all(
            np.array_equal(getattr(self, name), getattr(other, name))
            for name in ("target_ids", "steps", "last_detection_steps", "states", "covariances"))


@dataclass(frozen=True)
class ProximityReport:
    """One other vehicle as the agent's proximity sense reported it (``[agents.proximity]``:
    ADS-B In, FLARM, a radar): its id and its noisy position and velocity at ``step``."""

    vehicle: str
    step: int
    position_m: tuple[float, float]
    velocity_mps: tuple[float, float]


@dataclass(frozen=True)
class Sense:
    """world -> agent, step k: own state measurement, footprint, detections, roster, and the
    proximity reports of the vehicles near it (sorted by vehicle id; empty without
    ``[agents.proximity]``)."""

    header: Header
    agent: str
    state: np.ndarray  # shape (4,)
    footprint: Footprint
    detections: tuple[Detection, ...]
    roster: tuple[str, ...]  # live agents at step k, sorted
    final: bool = False      # True on the run's last step
    proximity: tuple[ProximityReport, ...] = ()


@dataclass(frozen=True)
class LinkStats:
    """Counters of one agent's receive path (cumulative)."""

    delivered: int = 0
    dropped: int = 0    # by the fault model
    malformed: int = 0  # failed decoding or validation
    late: int = 0       # arrived after the bounded wait


@dataclass(frozen=True)
class Share:
    """agent -> peers, step k: what this agent saw and plans.

    Attributes
    ----------
    state : ndarray, shape (4,)
    waypoint_m : ndarray, shape (2,)
    u_mps2 : ndarray, shape (2,)
        The input this agent commanded at this step (its Cmd's), so that a peer knows the
        sender's state of the next step exactly (the safety layer's separating lines).
    extra_footprints : tuple of Footprint
        Footprints of earlier steps (``step - HELD_WINDOW_STEPS <= s < step``), the sender's
        own (``comm.retransmit_steps``) and, with ``comm.repair``, any peer's that a peer was
        seen to lack: late but not lost.
    held : tuple of (sender, mask)
        With ``comm.repair``: per team member, bit ``i`` of ``mask`` set when the sender's map
        holds that member's footprint of step ``step - HELD_WINDOW_STEPS + i``.
    tracks : TrackTable
        The sender's track estimates (an agent sends its tracks sorted by target id). Without
        camera identities: only the sender's confirmed tracks, their ``target_ids`` the
        sender's own track ids ((sender, track id) names a track).
    map_summary : ndarray, shape (by, bx), float
        Block means of the consolidated knowledge map (for divergence metrics).
    nis : tuple of float
        Normalised innovation squared of each own detection the sender's filters applied at
        this step (the metrics' NIS band), each >= 0.
    """

    header: Header
    region: str
    state: np.ndarray
    waypoint_m: np.ndarray
    footprint: Footprint
    detections: tuple[Detection, ...]
    tracks: TrackTable
    map_step: int          # last step whose footprints the consolidated map holds
    map_digest: str        # hex digest of the consolidated knowledge map
    map_summary: np.ndarray
    mission_achievement: float  # mean of this agent's C_global (thesis 4.2)
    stats: LinkStats = field(default_factory=LinkStats)
    u_mps2: np.ndarray = field(default_factory=lambda: np.zeros(2))  # the input sent with this step's Cmd
    extra_footprints: tuple[Footprint, ...] = ()   # earlier footprints, any sender's (repair)
    held: tuple[tuple[str, int], ...] = ()         # (sender, mask) of the footprints the sender holds
    nis: tuple[float, ...] = ()                    # NIS of the own detections applied this step


class SafetyFlags(IntFlag):
    """What the agent's safety layer (``agent.control.safety``) did to a step's input (a ``Cmd``'s ``safety``)."""

    NONE = 0
    ZONE = 1         # a no-fly zone or the region's border changed the input
    SEPARATION = 2   # a peer's separating line changed the input
    ESCAPE = 4       # the vehicle was inside a zone (or beyond the border): fastest way out
    RELAXED = 8      # no input met every constraint: some margin was relaxed (best effort)
    LOST_LINK = 16   # a silent peer's reach met the vehicle's path: full braking (safety.lost_link)
    TRAPPED = 32     # inside a zone with no way out inside the region: full braking


@dataclass(frozen=True)
class Cmd:
    """agent -> world, step k: control input (acceleration) and chosen waypoint.

    Attributes
    ----------
    u_mps2 : ndarray, shape (2,)
        The input to apply (after the safety layer).
    waypoint_m : ndarray, shape (2,)
    u_nominal_mps2 : ndarray, shape (2,), or None
        The cost-map controller's input before the safety layer; None when it is ``u_mps2``.
    safety : int
        :class:`SafetyFlags` of this step (0: the layer left the input alone).
    """

    header: Header
    u_mps2: np.ndarray
    waypoint_m: np.ndarray
    u_nominal_mps2: np.ndarray | None = None
    safety: int = 0


@dataclass(frozen=True)
class Truth:
    """world -> recorder only, step k: ground truth and what every camera did.

    Attributes
    ----------
    agent_states : dict agent id -> ndarray shape (4,)
        Every vehicle in the world: the roster's and those coasting while their agent
        process is gone.
    target_states : dict target id -> ndarray shape (4,)
        The targets present at this step (``[[targets.schedule]]``) only.
    detection_truth : dict agent id -> tuple of int
        Per agent, for each of its detections of this step in index order, the true target
        id, or :data:`UNKNOWN_TARGET` (-1) for a false alarm (recorder and metrics only).
    """

    header: Header
    agent_states: dict[str, np.ndarray]
    target_states: dict[int, np.ndarray]
    footprints: tuple[Footprint, ...]
    roster: tuple[str, ...]
    silent: tuple[str, ...]  # roster agents whose cmd did not arrive in time at this step
    lost: tuple[str, ...]    # agents that left the roster at this step
    detection_truth: dict[str, tuple[int, ...]] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class DetectionReport:
    """onboard detector -> its agent (``common.keys.detections``): one frame's detections.

    ``header.sender`` is the agent the detector belongs to, ``header.step`` the detector's
    frame counter, ``header.t_s`` the time of exposure (the vehicle clock's seconds).

    Attributes
    ----------
    frame : str
        ``"map"`` (scenario x/y, metres) or ``"camera"`` (offset from the camera centre,
        metres, scenario axes).
    positions_m : ndarray, shape (m, 2), float64
    variances_m2 : ndarray, shape (m,), float64, each > 0 (isotropic)
    target_ids : ndarray, shape (m,), int64, each >= -1 (:data:`UNKNOWN_TARGET`: unknown)
    """

    header: Header
    frame: str
    positions_m: np.ndarray
    variances_m2: np.ndarray
    target_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.variances_m2)


@dataclass(frozen=True)
class MissionWeights:
    """operator -> agents: new cost weights (mixed-initiative control, thesis 4.4)."""

    header: Header
    weights: dict[str, float]


@dataclass(frozen=True)
class FaultChange:
    """launcher/operator -> agents: fault model change during a run.

    ``links`` maps ``"sender>receiver"`` (``*`` allowed on either side) to a loss probability.
    ``params`` sets fields of ``common.faults.LinkParams`` (the other link models) for every
    link, ``link_params`` per link pattern; ``partition`` (None: unchanged) is the groups of
    agents that cannot hear each other from this change on, ``[]`` heals.
    """

    header: Header
    loss: float | None = None
    links: dict[str, float] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    link_params: dict[str, dict[str, float]] = field(default_factory=dict)
    partition: tuple[tuple[str, ...], ...] | None = None


@dataclass(frozen=True)
class MapSnapshot:
    """Queryable reply: an agent's consolidated knowledge map (late join, recovery, plots).

    Attributes
    ----------
    knowledge : ndarray, shape (ny, nx)
    cost_terms : dict name -> ndarray shape (ny, nx); empty unless asked for
    """

    header: Header
    region: str
    map_step: int
    digest: str
    knowledge: np.ndarray
    cost_terms: dict[str, np.ndarray] = field(default_factory=dict)
    waypoint_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    link_stats: dict[str, LinkStats] = field(default_factory=dict)  # by sender
