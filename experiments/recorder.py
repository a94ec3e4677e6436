"""The run's recorder: every message on ``swarmtrack/<run>/**`` with its receive time.

The recorder rides on the launcher's router session (one hop less than a client). Its
callback only appends ``[recv_time_s, key, payload]`` to the recording file and bumps
counters used for the progress bar; decoding happens later, off the hot path, in
:func:`load_records`.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import NamedTuple

import zenoh

from common import codec, keys
from common.messages import Share, Truth

TIMING_KEY_SUFFIX = "launcher/timing"


class Record(NamedTuple):
    """One decoded recorded message."""

    t_recv_s: float
    key: str
    message: object
    n_bytes: int


class Recorder:
    """Subscribes to a run's whole key space and writes the recording file."""

    def __init__(self, session: zenoh.Session, run: str, path: Path):
        self.run = run
        self.path = path
        self.writer = codec.RecordWriter(path)
        self.writer.__enter__()
        self.t0 = time.monotonic()
        self.lock = threading.Lock()
        self.truth_steps = 0
        self.shares_by_step: dict[int, int] = {}
        self.truth_prefix = keys.truth(run)
        self.share_suffix = "/share"
        self.sub = session.declare_subscriber(keys.everything(run), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        self.writer.write(time.monotonic() - self.t0, key, payload)
        if key == self.truth_prefix:
            with self.lock:
                self.truth_steps += 1
        elif key.endswith(self.share_suffix):
            step = codec.peek_step(payload)
            if step is not None:
                with self.lock:
                    self.shares_by_step[step] = self.shares_by_step.get(step, 0) + 1

    def write_timing(self, timing: dict) -> None:
        """Append the launcher's wall-clock figures so a replay reproduces the summary whole."""
        key = f"{keys.run_prefix(self.run)}/{TIMING_KEY_SUFFIX}"
        self.writer.write(time.monotonic() - self.t0, key, codec.pack_json_like(timing))

    def close(self) -> None:
        self.sub.undeclare()
        self.writer.__exit__(None, None, None)


def load_records(path: Path) -> tuple[list[Record], dict, int]:
    """Read a recording back without any process.

    Returns
    -------
    records : list of Record
        Every message that decodes, in file order.
    timing : dict
        The launcher's timing record (empty if the run was cut short).
    undecodable : int
        Recorded payloads that failed strict decoding (garbage someone published).
    """
    records: list[Record] = []
    timing: dict = {}
    bad = 0
    for t, key, payload in codec.iter_records(path):
        if key.endswith(TIMING_KEY_SUFFIX):
            timing = codec.unpack_json_like(payload)
            continue
        try:
            msg = codec.decode(payload)
        except codec.DecodeError:
            bad += 1
            continue
        if isinstance(msg, Share) and keys.agent_of(key) != msg.header.sender:
            bad += 1
            continue
        if isinstance(msg, Truth) and key != keys.truth(keys.run_of(key) or ""):
            bad += 1
            continue
        records.append(Record(t, key, msg, len(payload)))
    return records, timing, bad
