"""The run's recorder: every message on ``swarmtrack/<run>/**`` with its receive time.

The recorder rides on the launcher's router session (one hop less than a client). Its
callback only appends ``[recv_time_s, key, payload]`` to the recording file and bumps
counters used for the progress bar (and sets :attr:`Recorder.progress` on each Truth, which
the launcher's run loop waits on); decoding happens later, off the hot path, in
:func:`load_records`.

Edges: a payload over ``recording.RECORD_PAYLOAD_CAP`` is skipped from its length (never
copied) and counted per key kind and key node (``common.edges``, in :attr:`Recorder.edges`,
which the launcher's map queries count into too); nothing a publisher sends can make the
recorder fail or write what :func:`load_records` cannot read.

The launcher's own records (its timing figures, the recorder's counters) are written with
keys under :data:`LAUNCHER_PREFIX`, outside every run's key space: a mesh sample always has a
key under ``swarmtrack/<run>/``, so nobody on the mesh can forge them (a sample on
``swarmtrack/<run>/launcher/timing`` is recorded as the unknown message it is). They are
validated on reading like any message; a bad one is counted, never fatal.

Runs without a world (``swarmtrack run --vehicles mavlink``): each stand-in vehicle
(``experiments.fleet.sim_vehicle``) publishes a ``Truth`` of its own vehicle and the targets per step,
from sender ``sim_<agent>``. :func:`load_records` merges the stand-ins' Truths of one step into
one (:func:`merge_stand_in_truths`), so the metrics, plots and ``swarmtrack replay`` read one
Truth per step as from a world. The recording keeps every stand-in's Truth as it came.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import zenoh

from common import codec, keys, recording
from common.edges import UNKNOWN, EdgeCounters, NodeEdges, pack_edges, unpack_edges
from common.messages import Cmd, Header, Sense, Share, Truth

LAUNCHER_PREFIX = "launcher/"             # keys of the launcher's own records (no mesh key starts so)
TIMING_KEY = LAUNCHER_PREFIX + "timing"
RECORDER_KEY = LAUNCHER_PREFIX + "recorder"
TIMING_KEY_SUFFIX = "launcher/timing"     # what a record's key ends with, theirs or forged
RECORDER_NODE = "launcher"   # the recorder's counters (and the launcher's map queries') in the summary's edges
READER_NODE = "recording"    # what load_records refused
STAND_IN_PREFIX = "sim_"     # a stand-in vehicle's Truth sender (experiments.fleet.sim_vehicle.SIM_PREFIX)
MERGED_SENDER = "sim"        # the sender of a step's merged stand-in Truth
_PUT = zenoh.SampleKind.PUT
_PAYLOAD_CAP = recording.RECORD_PAYLOAD_CAP
_KEY_CAP = recording.RECORD_KEY_CAP
# the timing record's fields and their types (launcher.py and twin.py write them)
TIMING_FIELDS: dict[str, tuple[type, ...]] = {
    "wall_s": (int, float), "steps_per_s": (int, float), "launch_s": (int, float), "killed": (list,),
    "restarted": (list,), "cpu": (dict,), "realtime": (bool,), "in_process": (bool,)}


class Record(NamedTuple):
    """One decoded recorded message."""

    t_recv_s: float
    key: str
    message: object
    n_bytes: int


def write_launcher_record(writer: recording.RecordWriter, t_recv_s: float, key: str, payload: bytes) -> None:
    """Write one of the launcher's own records (``key`` one of ``TIMING_KEY``, ``RECORDER_KEY``)."""
    if not key.startswith(LAUNCHER_PREFIX):
        raise ValueError(f"{key!r} is not a launcher record key ({LAUNCHER_PREFIX}...)")
    writer.write(t_recv_s, key, payload)


class Recorder:
    """Subscribes to a run's whole key space and writes the recording file."""

    def __init__(self, session: zenoh.Session, run: str, path: Path):
        self.run = run
        self.path = path
        self.writer = recording.RecordWriter(path)
        self.writer.__enter__()
        self.t0 = time.monotonic()
        self.lock = threading.Lock()
        self.truth_steps = 0             # distinct steps with a Truth (a world sends one per step)
        self.truths_by_step: dict[int, int] = {}  # Truths per step (stand-ins: one each)
        self.shares_by_step: dict[int, int] = {}
        self.truth_prefix = keys.truth(run)
        self.share_suffix = "/share"
        self.edges = EdgeCounters()
        # set on every Truth: the launcher waits on it instead of polling (one wake-up per step)
        self.progress = threading.Event()
        self.sub = session.declare_subscriber(keys.everything(run), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # once per message of the run (~3 N per step): each attribute of a Sample crosses into
        # Zenoh's Rust side, so each is read once
        if sample.kind != _PUT:
            return
        key = str(sample.key_expr)
        zbytes = sample.payload
        if len(zbytes) > _PAYLOAD_CAP or len(key) > _KEY_CAP:
            self.edges.add(keys.kind_of_key(key), _key_node(key), "oversized")
            return
        payload = zbytes.to_bytes()
        self.writer.write(time.monotonic() - self.t0, key, payload)
        if key == self.truth_prefix:
            step = codec.peek_step(payload)
            with self.lock:
                if step is not None:
                    self.truths_by_step[step] = self.truths_by_step.get(step, 0) + 1
                self.truth_steps = len(self.truths_by_step)
            self.progress.set()
        elif key.endswith(self.share_suffix):
            step = codec.peek_step(payload)
            if step is not None:
                with self.lock:
                    self.shares_by_step[step] = self.shares_by_step.get(step, 0) + 1

    def write_timing(self, timing: dict) -> None:
        """Append the launcher's wall-clock figures so a replay reproduces the summary whole."""
        write_launcher_record(self.writer, time.monotonic() - self.t0, TIMING_KEY, codec.pack_json_like(timing))

    def close(self) -> None:
        self.sub.undeclare()
        counts = self.edges.snapshot()
        if counts:
            write_launcher_record(self.writer, time.monotonic() - self.t0, RECORDER_KEY,
                                  pack_edges(RECORDER_NODE, counts))
        self.writer.__exit__(None, None, None)


def _key_node(key: str) -> str:
    node = keys.agent_of(key) or keys.node_of_edges(key)
    return node if node is not None else UNKNOWN


def _on_its_key(key: str, kind: str, msg: object) -> bool:
    """Whether a decoded message is of its key's kind, and a share's, cmd's or Sense's key
    names its agent (the recorder's receive rule)."""
    if codec.kind_of(msg) != kind:
        return False
    if isinstance(msg, (Share, Cmd)):
        return keys.agent_of(key) == msg.header.sender
    if isinstance(msg, Sense):
        return keys.agent_of(key) == msg.agent
    return True


def check_timing(obj: Any) -> dict:
    """The launcher's timing record if ``obj`` is one (known fields of the right types), else
    raise ``codec.DecodeError``."""
    if not isinstance(obj, dict):
        raise codec.DecodeError("timing record: not a map")
    for name, value in obj.items():
        types = TIMING_FIELDS.get(name)
        if types is None or isinstance(value, bool) != (bool in types) or not isinstance(value, types):
            raise codec.DecodeError(f"timing record: field {name!r} = {value!r:.80}")
    return obj


def load_records(path: Path) -> tuple[list[Record], dict, int]:
    """Read a recording back without any process.

    Returns
    -------
    records : list of Record
        Every message that decodes, in file order, and every node's edge counters
        (:class:`common.edges.NodeEdges`: the nodes' records, the recorder's (node
        :data:`RECORDER_NODE`), and one of what this reader refused, node :data:`READER_NODE`).
    timing : dict
        The launcher's timing record (empty if the run was cut short or it is bad).
    undecodable : int
        Recorded payloads that failed strict decoding (garbage someone published), or whose
        message is not of its key's kind or not of the agent its key names.
    """
    records: list[Record] = []
    timing: dict = {}
    bad = 0
    refused = EdgeCounters()
    for t, key, payload in recording.iter_records(path):
        if key.startswith(LAUNCHER_PREFIX):
            try:
                if key == TIMING_KEY:
                    timing = check_timing(codec.unpack_json_like(payload))
                elif key == RECORDER_KEY:
                    records.append(Record(t, key, unpack_edges(payload, RECORDER_NODE), len(payload)))
                else:
                    raise codec.DecodeError(f"unknown launcher record {key!r}")
            except codec.DecodeError:
                refused.add("launcher", "launcher", "malformed")
            continue
        kind = keys.kind_of_key(key)
        if kind == "edges":
            try:
                records.append(Record(t, key, unpack_edges(payload, keys.node_of_edges(key)), len(payload)))
            except codec.DecodeError:
                refused.add(kind, _key_node(key), "malformed")
            continue
        try:
            msg = codec.decode(payload)
        except codec.DecodeError:
            bad += 1
            refused.add(kind, _key_node(key), "malformed")
            continue
        if not _on_its_key(key, kind, msg):
            bad += 1
            refused.add(kind, _key_node(key), "refused")
            continue
        records.append(Record(t, key, msg, len(payload)))
    counts = refused.snapshot()
    if counts:
        records.append(Record(0.0, READER_NODE, NodeEdges(READER_NODE, counts), 0))
    return merge_stand_in_truths(records), timing, bad


def merge_stand_in_truths(records: list[Record]) -> list[Record]:
    """``records`` with the stand-in vehicles' Truths (sender ``sim_<agent>``) of each step
    replaced by one Truth of that step, in the place of the group's last record.

    The merged Truth (sender :data:`MERGED_SENDER`, the step's ``t_s``) holds every stand-in's
    vehicle, footprints, roster, silent, lost and detection truth (sorted by agent); the targets
    are the lowest stand-in id's (every stand-in of a run steps the same targets from the
    run's seed). Its record's receive time is the group's latest, its size the sum. A world's
    Truths and every other record pass unchanged.
    """
    groups: dict[int, list[int]] = {}
    for i, rec in enumerate(records):
        msg = rec.message
        if isinstance(msg, Truth) and msg.header.sender.startswith(STAND_IN_PREFIX):
            groups.setdefault(int(msg.header.step), []).append(i)
    if not groups:
        return records
    merged_at: dict[int, Record] = {}
    for step, idx in groups.items():
        parts = sorted((records[i].message for i in idx), key=lambda t: t.header.sender)
        agent_states: dict = {}
        detection_truth: dict = {}
        for t in parts:
            agent_states.update(t.agent_states)
            detection_truth.update(t.detection_truth)
        first = parts[0]
        fields = dict(header=Header(MERGED_SENDER, step, first.header.t_s),
                      agent_states=dict(sorted(agent_states.items())), target_states=dict(first.target_states),
                      footprints=tuple(sorted((f for t in parts for f in t.footprints), key=lambda f: f.sender)),
                      roster=tuple(sorted({a for t in parts for a in t.roster})),
                      silent=tuple(sorted({a for t in parts for a in t.silent})),
                      lost=tuple(sorted({a for t in parts for a in t.lost})),
                      detection_truth=dict(sorted(detection_truth.items())))
        merged_at[idx[-1]] = Record(max(records[i].t_recv_s for i in idx), records[idx[-1]].key, Truth(**fields),
                                    sum(records[i].n_bytes for i in idx))
    dropped = {i for idx in groups.values() for i in idx[:-1]}
    return [merged_at.get(i, rec) for i, rec in enumerate(records) if i not in dropped]
