"""The recording file of a run: every payload the recorder heard, with its key and receive time.

A stream of records ``[recv_time_s: float, key: str, payload: bytes]`` (:class:`RecordWriter`,
:func:`iter_records`), each one msgpack array packed and read by :mod:`common.codec` (the one
module owning msgpack); a truncated tail (a killed run) is ignored.
"""

import threading
import time
from pathlib import Path
from typing import Iterator

from common import codec

# a recording holds payloads up to this size (a Truth's cap; a recorder skips and counts larger
# ones) and keys up to RECORD_KEY_CAP characters: iter_records reads whatever RecordWriter wrote
RECORD_PAYLOAD_CAP = 8 * codec.MIB
RECORD_KEY_CAP = 4 * codec.KIB


class RecordError(ValueError):
    """A recording that is corrupt (not merely cut short)."""


class RecordWriter:
    """Append ``[recv_time_s, key, payload]`` records to a recording file (payloads up to
    :data:`RECORD_PAYLOAD_CAP` bytes, keys up to :data:`RECORD_KEY_CAP` characters: what
    :func:`iter_records` reads back).

    Thread-safe (Zenoh callbacks of different subscribers run on different threads). Data are
    flushed to the OS at least every ``flush_interval_s`` while writes arrive, and on
    :meth:`flush` / close; a killed process leaves at most a truncated last record, which
    :func:`iter_records` ignores. Use as ``with RecordWriter(path) as rec: rec.write(...)``.
    """

    def __init__(self, path: str | Path, flush_interval_s: float = 0.25):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = float(flush_interval_s)
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")
        self._last_flush = time.monotonic()
        self.records = 0
        self.bytes = 0

    def write(self, recv_time_s: float, key: str, payload: bytes) -> None:
        """Append one record. Raises ValueError for wrong types or a closed writer."""
        if isinstance(recv_time_s, bool) or not isinstance(recv_time_s, (int, float)):
            raise ValueError(f"recv_time_s must be a number (got {recv_time_s!r})")
        if not isinstance(key, str):
            raise ValueError(f"key must be a str (got {type(key).__name__})")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise ValueError(f"payload must be bytes (got {type(payload).__name__})")
        if len(payload) > RECORD_PAYLOAD_CAP or len(key) > RECORD_KEY_CAP:
            raise ValueError(f"record on {key[:80]!r}: {len(payload)} bytes (cap {RECORD_PAYLOAD_CAP}), "
                             f"key of {len(key)} characters (cap {RECORD_KEY_CAP})")
        record = codec.pack_record(recv_time_s, key, payload)
        with self._lock:
            if self._file is None:
                raise ValueError(f"recording {self.path} is closed")
            self._file.write(record)
            self.records += 1
            self.bytes += len(record)
            now = time.monotonic()
            if now - self._last_flush >= self.flush_interval_s:
                self._file.flush()
                self._last_flush = now

    def flush(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.flush()
                self._last_flush = time.monotonic()

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None

    def __enter__(self) -> "RecordWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_records(path: str | Path) -> Iterator[tuple[float, str, bytes]]:
    """The ``(recv_time_s, key, payload)`` records of a recording, in file order.

    Stops cleanly at a truncated tail; raises :class:`RecordError` for corrupt data.
    """
    with open(path, "rb") as f:
        index = 0
        try:
            # a record's key is at most RECORD_KEY_CAP characters of up to 4 bytes each
            for record in codec.unpack_stream(f, RECORD_PAYLOAD_CAP + 4 * RECORD_KEY_CAP + 64):
                if (not isinstance(record, list) or len(record) != 3
                        or isinstance(record[0], bool) or not isinstance(record[0], (int, float))
                        or not isinstance(record[1], str) or not isinstance(record[2], bytes)):
                    raise RecordError(f"{path}: record {index} is not [recv_time_s, key, payload]")
                yield float(record[0]), record[1], record[2]
                index += 1
        except codec.DecodeError as e:
            raise RecordError(f"{path}: record {index} is corrupt: {e.reason}") from None
