"""The recording file (common/recording.py): records written from several threads read back in
order, a truncated tail ignored, corrupt data refused."""

import threading

import msgpack
import pytest

from common.codec import encode
from common.recording import RecordError, RecordWriter, iter_records
from test_codec import _messages


def test_recording_round_trip_from_threads(tmp_path):
    path = tmp_path / "run" / "recording.bin"
    payloads = {t: [encode(m) for m in _messages()] for t in range(4)}
    with RecordWriter(path) as rec:
        def work(t):
            for i, p in enumerate(payloads[t]):
                rec.write(float(t * 100 + i), f"swarmtrack/r/agent/t{t}/share", p)
        threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    records = list(iter_records(path))
    assert len(records) == sum(len(v) for v in payloads.values())
    for t in range(4):
        mine = [r for r in records if r[1] == f"swarmtrack/r/agent/t{t}/share"]
        assert [r[0] for r in mine] == [float(t * 100 + i) for i in range(len(payloads[t]))]
        assert [r[2] for r in mine] == payloads[t]
    with pytest.raises(ValueError, match="closed"):
        rec.write(0.0, "k", b"")


def test_recording_truncated_tail_stops_cleanly(tmp_path):
    path = tmp_path / "rec.bin"
    with RecordWriter(path) as rec:
        for i in range(5):
            rec.write(float(i), "swarmtrack/r/faults", bytes([i]) * 50)
    data = path.read_bytes()
    size = len(data) // 5
    for cut in range(len(data) + 1):
        path.write_bytes(data[:cut])
        records = list(iter_records(path))
        assert len(records) == cut // size
        assert [r[0] for r in records] == [float(i) for i in range(cut // size)]


def test_recording_corrupt_middle_raises(tmp_path):
    path = tmp_path / "rec.bin"
    with RecordWriter(path) as rec:
        rec.write(1.0, "k", b"abc")
    path.write_bytes(path.read_bytes() + b"\xc1" + path.read_bytes())
    with pytest.raises(RecordError, match="record 1"):
        list(iter_records(path))
    path.write_bytes(msgpack.packb([1.0, 2, b""], use_bin_type=True))
    with pytest.raises(RecordError, match="record 0"):
        list(iter_records(path))


def test_record_writer_rejects_bad_arguments(tmp_path):
    with RecordWriter(tmp_path / "r.bin") as rec:
        with pytest.raises(ValueError, match="payload"):
            rec.write(1.0, "k", "text")
        with pytest.raises(ValueError, match="key"):
            rec.write(1.0, b"k", b"")
        with pytest.raises(ValueError, match="recv_time_s"):
            rec.write("1", "k", b"")
