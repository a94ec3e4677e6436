"""Wire format and recording file (common/codec.py)."""

import dataclasses
import struct
import threading

import msgpack
import numpy as np
import pytest

from common import codec
from common.codec import DecodeError, EncodeError, decode, encode
from common.messages import (Cmd, Detection, FaultChange, Footprint, Header, LinkStats, MapSnapshot,
                             MissionWeights, Sense, Share, TrackEstimate, Truth)

DIGEST = "0123456789abcdef" * 4  # a sha256-length hex digest


def _cov(rng):
    a = rng.normal(size=(4, 4))
    return a @ a.T + np.eye(4)


def _fp(sender="uav_1", step=7):
    return Footprint(sender=sender, step=step, center_m=(12.5, -40.25), half_width_m=(100.0, 75.0),
                     sigma_disc_m=2.0, sigma_lens=0.02)


def _det(i, sender="uav_1", step=7):
    return Detection(sender=sender, step=step, target_id=i, position_m=(1.0 + i, -2.5 * i),
                     variance_m2=4.0 + i)


def _track(rng, i, step=7):
    return TrackEstimate(target_id=i, step=step, state=rng.normal(size=4) * 100, covariance=_cov(rng),
                         last_detection_step=step - i)


def _share(n_tracks=3, n_det=2, step=7, summary_shape=(10, 16), digest=DIGEST, seed=0):
    rng = np.random.default_rng(seed)
    return Share(header=Header(sender="uav_1", step=step, t_s=step * 1.0), region="main",
                 state=rng.normal(size=4), waypoint_m=rng.normal(size=2),
                 footprint=_fp(step=step), detections=tuple(_det(i, step=step) for i in range(n_det)),
                 tracks=tuple(_track(rng, i, step) for i in range(n_tracks)), map_step=step - 1,
                 map_digest=digest, map_summary=rng.random(summary_shape) * 20,
                 mission_achievement=-0.125, stats=LinkStats(delivered=10, dropped=2, malformed=1, late=0))


def _messages():
    rng = np.random.default_rng(1)
    h = Header(sender="world", step=7, t_s=7.0)
    return [
        Sense(header=h, agent="uav_1", state=rng.normal(size=4), footprint=_fp(),
              detections=(_det(0), _det(4)), roster=("uav_0", "uav_1"), final=True),
        Sense(header=h, agent="uav_1", state=rng.normal(size=4), footprint=_fp(), detections=(), roster=()),
        _share(),
        _share(n_tracks=0, n_det=0, summary_shape=(1, 1), digest="ABC"),
        Cmd(header=Header(sender="uav_1", step=7, t_s=7.0), u_mps2=np.array([0.5, -1.0]),
            waypoint_m=np.array([100.0, 200.0])),
        Truth(header=h, agent_states={"uav_0": rng.normal(size=4), "uav_1": rng.normal(size=4)},
              target_states={0: rng.normal(size=4), 5: rng.normal(size=4)},
              footprints=(_fp("uav_0"), _fp("uav_1")), roster=("uav_0", "uav_1"), silent=("uav_1",),
              lost=("uav_2",)),
        MissionWeights(header=Header(sender="operator", step=3, t_s=3.0),
                       weights={"target_attraction": 5.0, "region_exploration": 0.5}),
        FaultChange(header=Header(sender="launcher", step=-1, t_s=0.0), loss=0.25,
                    links={"uav_0>*": 1.0, "*>uav_2": 0.5}),
        FaultChange(header=Header(sender="launcher", step=4, t_s=4.0)),
        MapSnapshot(header=Header(sender="uav_1", step=7, t_s=7.0), region="main", map_step=7, digest=DIGEST,
                    knowledge=rng.random((5, 8)), cost_terms={"exploration": rng.random((5, 8))},
                    waypoint_m=np.array([1.0, 2.0]),
                    link_stats={"uav_0": LinkStats(5, 1, 0, 2), "uav_2": LinkStats()}),
        MapSnapshot(header=Header(sender="uav_1", step=0, t_s=0.0), region="main", map_step=-1, digest="00",
                    knowledge=np.zeros((3, 2))),
    ]


def _rounded(msg):
    """What a message becomes on the wire: float32 tracks, float16 summary, symmetric covariance."""
    if isinstance(msg, Share):
        tracks = tuple(dataclasses.replace(
            t, state=t.state.astype(np.float32).astype(np.float64),
            covariance=(0.5 * (t.covariance + t.covariance.T)).astype(np.float32).astype(np.float64))
            for t in msg.tracks)
        return dataclasses.replace(msg, tracks=tracks,
                                   map_summary=msg.map_summary.astype(np.float16).astype(np.float64))
    if isinstance(msg, MapSnapshot):
        return dataclasses.replace(msg, cost_terms={k: v.astype(np.float32).astype(np.float64)
                                                    for k, v in msg.cost_terms.items()})
    return msg


def assert_same(a, b, path="msg"):
    """Field-by-field exact equality, numpy arrays must come back as float64."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and b.dtype == np.float64, path
        assert a.shape == b.shape and np.array_equal(a, b), path
    elif isinstance(a, (tuple, list)):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), path
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k!r}]")
    else:
        assert type(a) is type(b) and a == b, f"{path}: {a!r} != {b!r}"


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: type(m).__name__)
def test_round_trip_every_kind(msg):
    payload = encode(msg)
    out = decode(payload, codec.kind_of(msg))
    assert_same(_rounded(msg), out)
    assert_same(out, decode(encode(out)))  # the rounded form is a fixed point


def test_every_kind_is_covered():
    assert {codec.kind_of(m) for m in _messages()} == set(codec.KINDS)


def test_float64_fields_bit_exact_and_covariance_symmetric():
    s = _share()
    out = decode(encode(s))
    assert out.state.tobytes() == s.state.tobytes()
    assert out.waypoint_m.tobytes() == s.waypoint_m.tobytes()
    assert out.map_digest == s.map_digest
    for t in out.tracks:
        assert np.array_equal(t.covariance, t.covariance.T)
    snap = _messages()[-2]
    assert decode(encode(snap)).knowledge.tobytes() == snap.knowledge.tobytes()


def test_large_summary_falls_back_to_float32():
    s = dataclasses.replace(_share(), map_summary=np.full((2, 3), 1e6))
    assert np.array_equal(decode(encode(s)).map_summary, np.full((2, 3), 1e6))


def test_share_size_budget():
    s = _share(n_tracks=20, n_det=3, step=123456, summary_shape=(10, 16))
    size = len(encode(s))
    print(f"share with 20 tracks, 3 detections, 16x10 summary: {size} bytes")
    assert size <= 2048


# ---------------------------------------------------------------- malformed payloads

def _wire(msg):
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(obj):
    return msgpack.packb(obj, use_bin_type=True)


def _reject(payload, expected_kind=None, match=None):
    with pytest.raises(DecodeError) as err:
        decode(payload, expected_kind)
    if match is not None:
        assert match in err.value.reason, err.value.reason
    return err.value


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01", b"garbage!", b"\xff" * 100, b"\x00",
                                     _pack([1, 2, 3]), _pack("share"), _pack(None)])
def test_garbage_rejected(payload):
    _reject(payload)


def test_not_bytes_rejected():
    _reject("a string", match="not bytes")
    _reject(None, match="not bytes")


def test_truncated_rejected():
    payload = encode(_share())
    for cut in (1, 2, len(payload) // 2, len(payload) - 1):
        _reject(payload[:cut])


def test_trailing_bytes_rejected():
    _reject(encode(_share()) + b"\x00")


def test_wrong_version_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "v": 2}), match="version")
    _reject(_pack({**w, "v": True}), match="version")
    _reject(_pack({k: v for k, v in w.items() if k != "v"}), match="version")


def test_wrong_kind_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "kind": "bogus"}), match="unknown kind")
    _reject(encode(_share()), "cmd", match="expected 'cmd'")
    _reject(encode(_share()), "no_such_kind", match="expected_kind")
    cmd = [m for m in _messages() if isinstance(m, Cmd)][0]
    _reject(_pack({**_wire(cmd), "kind": "share"}), match="missing")


def test_nan_and_inf_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "t_s": float("nan")}), match="t_s")
    _reject(_pack({**w, "ma": float("inf")}), match="mission_achievement")
    _reject(_pack({**w, "state": np.array([0, np.nan, 0, 0]).tobytes()}), match="state")
    _reject(_pack({**w, "wp": np.array([np.inf, 0]).tobytes()}), match="waypoint_m")
    summary = list(w["summary"])
    summary[3] = np.full(160, np.inf, dtype="<f2").tobytes()
    _reject(_pack({**w, "summary": summary}), match="map_summary")
    fp = list(w["fp"])
    fp[2] = float("nan")
    _reject(_pack({**w, "fp": fp}), match="center_m")
    trk = dict(w["trk"])
    trk["x"] = np.full(12, np.nan, dtype="<f4").tobytes()
    _reject(_pack({**w, "trk": trk}), match="tracks.x")


def test_nan_rejected_in_encode_too():
    with pytest.raises(EncodeError, match="state"):
        encode(dataclasses.replace(_share(), state=np.array([0.0, np.nan, 0.0, 0.0])))


def test_wrong_shapes_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "state": np.zeros(3).tobytes()}), match="state")
    summary = list(w["summary"])
    summary[1] = 11
    _reject(_pack({**w, "summary": summary}), match="map_summary")
    trk = dict(w["trk"])
    trk["P"] = trk["P"][:-4]
    _reject(_pack({**w, "trk": trk}), match="tracks.P")
    trk = dict(w["trk"])
    trk["step"] = trk["step"][:-1]
    _reject(_pack({**w, "trk": trk}), match="tracks.step")
    _reject(_pack({**w, "fp": w["fp"][:-1]}), match="footprint")
    snap = _wire(_messages()[-2])
    cost = {"exploration": ["f4", 4, 8, np.zeros(32, dtype="<f4").tobytes()]}
    _reject(_pack({**snap, "cost": cost}), match="cost_terms")
    with pytest.raises(EncodeError, match="cannot encode share"):
        encode(dataclasses.replace(_share(), state=np.zeros(3)))


def test_missing_and_extra_fields_rejected():
    w = _wire(_share())
    _reject(_pack({k: v for k, v in w.items() if k != "wp"}), match="missing field(s) wp")
    _reject(_pack({k: v for k, v in w.items() if k != "sender"}), match="missing field(s) sender")
    _reject(_pack({**w, "zz": 1}), match="unexpected field(s) zz")
    _reject(_pack({**w, "trk": {**w["trk"], "extra": []}}), match="unexpected")


def test_wrong_types_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "step": "7"}), match="step")
    _reject(_pack({**w, "step": True}), match="step")
    _reject(_pack({**w, "step": 1.5}), match="step")
    _reject(_pack({**w, "mstep": -2}), match="map_step")
    _reject(_pack({**w, "state": [0.0, 0.0, 0.0, 0.0]}), match="state")
    _reject(_pack({**w, "det": {}}), match="detections")
    sense = [m for m in _messages() if isinstance(m, Sense)][0]
    _reject(_pack({**_wire(sense), "final": 1}), match="final")
    _reject(_pack({**w, 5: 1}))  # non-string map key


def test_negative_variances_rejected():
    w = _wire(_share())
    det = [list(d) for d in w["det"]]
    det[0][5] = -1.0
    _reject(_pack({**w, "det": det}), match="variance_m2")
    fp = list(w["fp"])
    fp[6] = -2.0
    _reject(_pack({**w, "fp": fp}), match="sigma_disc_m")
    upper = np.frombuffer(w["trk"]["P"], dtype="<f4").copy()
    upper[0] = -1.0
    _reject(_pack({**w, "trk": {**w["trk"], "P": upper.tobytes()}}), match="negative variance")
    upper = np.frombuffer(w["trk"]["P"], dtype="<f4").copy()
    upper[1] = 1e6  # |P_01| >> sqrt(P_00 P_11)
    _reject(_pack({**w, "trk": {**w["trk"], "P": upper.tobytes()}}), match="semidefinite")


def test_invalid_ids_rejected():
    w = _wire(_share())
    for bad in ("a/b", "*", "", "x y", "uav$"):
        _reject(_pack({**w, "sender": bad}), match="sender")
    _reject(_pack({**w, "region": "**"}), match="region")
    _reject(_pack({**w, "digest": "xyz"}), match="map_digest")
    truth = [m for m in _messages() if isinstance(m, Truth)][0]
    _reject(_pack({**_wire(truth), "roster": ["uav_0", "a/b"]}), match="roster")
    fc = _wire(_messages()[7])
    _reject(_pack({**fc, "links": {"a>b>c": 0.5}}), match="link pattern")
    _reject(_pack({**fc, "loss": 1.5}), match="loss")
    mw = _wire(_messages()[6])
    _reject(_pack({**mw, "weights": {"bad name": 1.0}}), match="weights")
    with pytest.raises(EncodeError, match="sender"):
        encode(dataclasses.replace(_share(), header=Header(sender="a/b", step=1, t_s=1.0)))


def test_huge_payload_rejected():
    _reject(b"\x00" * (64 * 1024 + 1), "share", match="cap")
    _reject(b"\x00" * (codec.MAX_PAYLOAD + 1), match="cap")
    big = _wire(_share())
    big["summary"] = ["f4", 200, 200, np.zeros(40000, dtype="<f4").tobytes()]
    _reject(_pack(big), match="exceeds its cap")
    with pytest.raises(EncodeError, match="exceed"):
        encode(dataclasses.replace(_share(), map_summary=np.full((200, 200), 1e6)))


def test_encode_rejects_non_messages():
    with pytest.raises(EncodeError, match="not a message type"):
        encode({"kind": "share"})
    with pytest.raises(EncodeError, match="Header"):
        encode(dataclasses.replace(_share(), header=("uav_1", 1, 1.0)))


def test_fuzz_only_decode_error_escapes():
    rng = np.random.default_rng(1234)
    for _ in range(300):
        junk = rng.integers(0, 256, size=int(rng.integers(0, 200)), dtype=np.uint8).tobytes()
        with pytest.raises(DecodeError):
            decode(junk)
    valid = [encode(m) for m in _messages()]
    accepted = 0
    for _ in range(1500):
        b = bytearray(valid[int(rng.integers(len(valid)))])
        op = int(rng.integers(4))
        i = int(rng.integers(len(b)))
        if op == 0:
            b[i] = int(rng.integers(256))
        elif op == 1:
            b[i] ^= 1 << int(rng.integers(8))
        elif op == 2:
            del b[i:i + int(rng.integers(1, 8))]
        else:
            b[i:i] = rng.integers(0, 256, size=int(rng.integers(1, 8)), dtype=np.uint8).tobytes()
        try:
            out = decode(bytes(b))
        except DecodeError:
            continue
        accepted += 1
        assert type(out) in codec.KINDS.values()
        decode(encode(out))  # anything accepted is a valid message again
    assert accepted < 1500


# ---------------------------------------------------------------- JSON-like payloads

def test_json_like_round_trip_and_errors():
    obj = {"agents": ["uav_0", "uav_1"], "n": 3, "x": 1.5, "ok": True, "none": None, "raw": b"\x00"}
    assert codec.unpack_json_like(codec.pack_json_like(obj)) == obj
    with pytest.raises(ValueError, match="not finite"):
        codec.pack_json_like({"x": float("nan")})
    with pytest.raises(ValueError, match="not JSON-like"):
        codec.pack_json_like({"x": np.zeros(2)})
    with pytest.raises(DecodeError):
        codec.unpack_json_like(b"\xc1")
    with pytest.raises(DecodeError):
        codec.unpack_json_like(_pack({1: 2}))
    with pytest.raises(DecodeError):
        codec.unpack_json_like(b"\xcb" + struct.pack(">d", float("inf")))


# ---------------------------------------------------------------- recording

def test_recording_round_trip_from_threads(tmp_path):
    path = tmp_path / "run" / "recording.bin"
    payloads = {t: [encode(m) for m in _messages()] for t in range(4)}
    with codec.RecordWriter(path) as rec:
        def work(t):
            for i, p in enumerate(payloads[t]):
                rec.write(float(t * 100 + i), f"swarmtrack/r/agent/t{t}/share", p)
        threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    records = list(codec.iter_records(path))
    assert len(records) == sum(len(v) for v in payloads.values())
    for t in range(4):
        mine = [r for r in records if r[1] == f"swarmtrack/r/agent/t{t}/share"]
        assert [r[0] for r in mine] == [float(t * 100 + i) for i in range(len(payloads[t]))]
        assert [r[2] for r in mine] == payloads[t]
    with pytest.raises(ValueError, match="closed"):
        rec.write(0.0, "k", b"")


def test_recording_truncated_tail_stops_cleanly(tmp_path):
    path = tmp_path / "rec.bin"
    with codec.RecordWriter(path) as rec:
        for i in range(5):
            rec.write(float(i), "swarmtrack/r/faults", bytes([i]) * 50)
    data = path.read_bytes()
    size = len(data) // 5
    for cut in range(len(data) + 1):
        path.write_bytes(data[:cut])
        records = list(codec.iter_records(path))
        assert len(records) == cut // size
        assert [r[0] for r in records] == [float(i) for i in range(cut // size)]


def test_recording_corrupt_middle_raises(tmp_path):
    path = tmp_path / "rec.bin"
    with codec.RecordWriter(path) as rec:
        rec.write(1.0, "k", b"abc")
    path.write_bytes(path.read_bytes() + b"\xc1" + path.read_bytes())
    with pytest.raises(codec.RecordError, match="record 1"):
        list(codec.iter_records(path))
    path.write_bytes(_pack([1.0, 2, b""]))
    with pytest.raises(codec.RecordError, match="record 0"):
        list(codec.iter_records(path))


def test_record_writer_rejects_bad_arguments(tmp_path):
    with codec.RecordWriter(tmp_path / "r.bin") as rec:
        with pytest.raises(ValueError, match="payload"):
            rec.write(1.0, "k", "text")
        with pytest.raises(ValueError, match="key"):
            rec.write(1.0, b"k", b"")
        with pytest.raises(ValueError, match="recv_time_s"):
            rec.write("1", "k", b"")


def test_peek_step():
    assert codec.peek_step(encode(_share(step=42))) == 42
    assert codec.peek_step(_pack({"step": True})) is None
    for junk in (b"", b"\xc1", _pack([1]), _pack({"step": "3"}), None):
        assert codec.peek_step(junk) is None


# ---------------------------------------------------------------- fast path against the reference

def _hot():
    """The test messages of the kinds with a fast path."""
    return [m for m in _messages() if codec.kind_of(m) in codec._FAST]


def _reference(obj):
    """What the field-by-field reference validator makes of a wire object (None: rejected)."""
    try:
        return codec._check_wire_reference(obj, None, 0)
    except DecodeError:
        return None


def _generic_payload(msg):
    """The payload as the generic encoder builds it (the fused Share encoder must match it)."""
    h = msg.header
    t_s = codec._plain(h.t_s)
    wire = {"v": codec._plain(h.version), "kind": codec.kind_of(msg), "sender": h.sender,
            "step": codec._plain(h.step), "t_s": float(t_s) if type(t_s) is int else t_s}
    wire.update(codec._enc_body(msg))
    return msgpack.packb(wire, use_bin_type=True)


def test_fast_builders_match_the_message_layouts():
    assert codec._RAW_BUILD

    @dataclasses.dataclass(frozen=True)
    class Checked:
        a: int

        def __post_init__(self):
            pass

    assert not codec._layout_is(Checked, ("a",))
    assert not codec._layout_is(Header, ("sender", "step", "t_s"))


@pytest.mark.parametrize("msg", _hot(), ids=lambda m: type(m).__name__)
def test_fast_path_takes_plain_messages_and_builds_what_the_reference_builds(msg):
    fast = codec._decode_fast(_wire(msg), None, 0)
    assert fast is not None
    assert_same(_reference(_wire(msg)), fast)
    assert codec._fast_valid(_wire(msg), codec.kind_of(msg))


def test_fused_share_encoder_is_used_and_sends_the_generic_bytes():
    for share in (_share(), _share(n_tracks=20, n_det=3, step=1234), _share(n_tracks=0, n_det=0, digest="ABC")):
        h = share.header
        head = {"v": h.version, "kind": "share", "sender": h.sender, "step": h.step, "t_s": float(h.t_s)}
        assert codec._share_body_checked(share, head) is not None
        assert encode(share) == _generic_payload(share)


def _mutations(rng, obj, depth=0):
    """Yield ``(path, copy)`` pairs of a wire object, each copy with one change at ``path``: a
    value replaced, a byte of a binary set, a list element dropped or a map key renamed."""
    pool = [None, True, False, 0, -1, -2, 1, 7, 2 ** 61, 2 ** 62, 2 ** 62 + 1, 2 ** 63, -2 ** 62 - 1, 1.5,
            -0.0, float("nan"), float("inf"), -float("inf"), 1e308, -1e308, "", "a/b", "uav_0", "f2", "f8",
            b"", b"\x00" * 4, [], {}, [1, 2], "0a"]
    paths = []

    def walk(node, path):
        paths.append(path)
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, path + (k,))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, path + (i,))

    walk(obj, ())
    for _ in range(400):
        path = paths[int(rng.integers(1, len(paths)))]
        new = msgpack.unpackb(msgpack.packb(obj, use_bin_type=True), raw=False)
        parent = new
        for key in path[:-1]:
            parent = parent[key]
        key = path[-1]
        old = parent[key]
        op = int(rng.integers(4))
        if isinstance(old, bytes) and old and op < 2:
            b = bytearray(old)
            i = int(rng.integers(len(b)))
            b[i] = int(rng.choice([0x7f, 0xff, 0x80, 0x00, 0xfc, 0x7c, int(rng.integers(256))]))
            parent[key] = bytes(b)
        elif op == 2 and isinstance(parent, list):
            del parent[key]
        elif op == 2 and isinstance(parent, dict):
            parent[key + "_x" if isinstance(key, str) else key] = parent.pop(key)
        else:
            parent[key] = pool[int(rng.integers(len(pool)))]
        yield path, new


def test_fast_path_never_accepts_what_the_reference_rejects():
    rng = np.random.default_rng(7)
    fast_accepted = rejected = 0
    for msg in _hot():
        for path, obj in _mutations(rng, _wire(msg)):
            fast = codec._decode_fast(obj, None, 0)
            ref = _reference(obj)
            if ref is None:
                rejected += 1
            if fast is not None:
                fast_accepted += 1
                assert ref is not None, path
                assert_same(ref, fast)
            # and decode agrees with the reference whichever path it took
            if ref is None:
                with pytest.raises(DecodeError):
                    decode(_pack(obj))
            else:
                assert_same(ref, decode(_pack(obj)))
    assert fast_accepted > 100 and rejected > 500


@pytest.mark.filterwarnings("ignore:overflow encountered in cast")
def test_encode_rejects_exactly_what_the_reference_rejects():
    base = _share(n_tracks=3, n_det=2)
    t0 = base.tracks[0]
    bad_cov = t0.covariance.copy()
    bad_cov[0, 1] = bad_cov[1, 0] = 1e3 * np.sqrt(bad_cov[0, 0] * bad_cov[1, 1])
    neg_var = t0.covariance.copy()
    neg_var[2, 2] = -1.0
    def track(**changes):
        return dataclasses.replace(base, tracks=(dataclasses.replace(t0, **changes),))

    variants = {
        "nan state": dataclasses.replace(base, state=np.array([0.0, np.nan, 0.0, 0.0])),
        "inf waypoint": dataclasses.replace(base, waypoint_m=np.array([np.inf, 0.0])),
        "bad region": dataclasses.replace(base, region="a b"),
        "bad det sender": dataclasses.replace(base, detections=(dataclasses.replace(base.detections[0],
                                                                                    sender="*"),)),
        "negative variance_m2": dataclasses.replace(base, detections=(dataclasses.replace(base.detections[0],
                                                                                          variance_m2=-1.0),)),
        "negative target id": dataclasses.replace(base, detections=(dataclasses.replace(base.detections[0],
                                                                                        target_id=-3),)),
        "fp step": dataclasses.replace(base, footprint=dataclasses.replace(base.footprint, step=-2)),
        "map_step": dataclasses.replace(base, map_step=-5),
        "mission nan": dataclasses.replace(base, mission_achievement=float("nan")),
        "stats": dataclasses.replace(base, stats=LinkStats(delivered=-1)),
        "digest": dataclasses.replace(base, map_digest="not hex"),
        "summary inf": dataclasses.replace(base, map_summary=np.full((10, 16), np.inf)),
        "summary empty": dataclasses.replace(base, map_summary=np.zeros((0, 16))),
        "summary huge": dataclasses.replace(base, map_summary=np.full((10, 16), 1e39)),
        "track nan": track(state=np.full(4, np.nan)),
        "track cov": track(covariance=bad_cov),
        "track var": track(covariance=neg_var),
        "track id": track(target_id=-1),
        "track last": track(last_detection_step=-2),
        "track step": track(step=-2, last_detection_step=-2),
        "last after step": track(last_detection_step=t0.step + 3),
        "column state": track(state=t0.state.reshape(4, 1)),
        "short state": track(state=t0.state[:3]),
        "huge state": dataclasses.replace(base, state=np.full(4, 1e308)),
        "int t_s": dataclasses.replace(base, header=Header(sender="uav_1", step=7, t_s=7)),
        "numpy ints": dataclasses.replace(base, map_step=np.int64(6), tracks=tuple(
            dataclasses.replace(t, target_id=np.int32(t.target_id), step=np.int64(t.step)) for t in base.tracks)),
        "bad header step": dataclasses.replace(base, header=Header(sender="uav_1", step=-3, t_s=1.0)),
    }
    outcomes = set()
    for name, msg in variants.items():
        try:
            generic = _generic_payload(msg)
            ref = _reference(msgpack.unpackb(generic, raw=False))
        except (EncodeError, ValueError):  # the generic builder fails: encode must refuse
            ref = generic = None
        if ref is None:
            with pytest.raises(EncodeError):
                encode(msg)
            outcomes.add("rejected")
        else:
            assert encode(msg) == generic, name
            outcomes.add("sent")
    assert outcomes == {"rejected", "sent"}


def _wire_with(msg, **changes):
    w = _wire(msg)
    w.update(changes)
    return w


def test_valid_oddities_take_the_reference_path_and_decode():
    s = _share(n_tracks=2, n_det=1)
    w = _wire(s)
    upper = np.frombuffer(w["trk"]["P"], dtype="<f4").reshape(2, 10).copy()
    # |P_01| a hair above sqrt(P_00 P_11): inside the reference's 1e-5 float32 slack only
    upper[0] = [1.0, 1.0 + 2.0 ** -20, 0, 0, 1.0, 0, 0, 1.0, 0, 1.0]
    oddities = {
        "covariance at the slack": {**w, "trk": {**w["trk"], "P": upper.tobytes()}},
        "last detection after step": {**w, "trk": {**w["trk"], "last": [-2, 1]}},
        "integer t_s": {**w, "t_s": 7},
        "float version": {**w, "v": 1.0},
        "float sum overflows": {**w, "fp": [*w["fp"][:2], 1e308, 0.0, 1e308, 1.0, 2.0, 0.02]},
    }
    for name, obj in oddities.items():
        assert codec._decode_fast(obj, None, 0) is None, name
        ref = _reference(obj)
        assert ref is not None, name
        assert_same(ref, decode(_pack(obj)))
    out = decode(_pack(oddities["last detection after step"]))
    assert out.tracks[0].last_detection_step == out.tracks[0].step + 2


def test_decoded_arrays_are_writable_float64_and_independent():
    payload = encode(_share(n_tracks=3))
    out = decode(payload)
    arrays = [out.state, out.waypoint_m, out.map_summary]
    arrays += [a for t in out.tracks for a in (t.state, t.covariance)]
    for a in arrays:
        assert a.dtype == np.float64 and a.flags.writeable
    for i, a in enumerate(arrays):
        for b in arrays[i + 1:]:
            assert not np.shares_memory(a, b)
    before = out.tracks[1].state.copy()
    out.tracks[0].state[:] = 0.0
    out.tracks[0].covariance[:] = 0.0
    assert np.array_equal(out.tracks[1].state, before)
    assert_same(decode(payload), decode(payload))  # nothing shared with the payload either
    truth = decode(encode([m for m in _messages() if isinstance(m, Truth)][0]))
    rows = list(truth.agent_states.values()) + list(truth.target_states.values())
    assert all(r.flags.writeable and r.shape == (4,) for r in rows)


def test_id_cache_holds_only_valid_ids_and_is_bounded(monkeypatch):
    monkeypatch.setattr(codec, "_ID_CACHE", set())
    w = _wire(_share())
    _reject(_pack({**w, "sender": "a/b"}), match="sender")
    assert "a/b" not in codec._ID_CACHE and "uav_1" in codec._ID_CACHE
    monkeypatch.setattr(codec, "_ID_CACHE", set())
    monkeypatch.setattr(codec, "_ID_CACHE_MAX", 0)
    assert_same(_rounded(_share()), decode(_pack(w)))
    assert codec._ID_CACHE == set()


def test_combined_defects_the_fast_checks_must_catch():
    w = _wire(_share(n_tracks=2))
    upper = np.frombuffer(w["trk"]["P"], dtype="<f4").reshape(2, 10).copy()
    upper[1] = [-1.0, 0, 0, 0, -2.0, 0, 0, -3.0, 0, -4.0]  # every variance negative: products stay >= 0
    bad = {**w, "trk": {**w["trk"], "P": upper.tobytes()}}
    assert codec._decode_fast(bad, None, 0) is None
    _reject(_pack(bad), match="negative variance")
    truth = _wire([m for m in _messages() if isinstance(m, Truth)][0])
    ids, states = truth["agents"]
    twice = {**truth, "agents": [[ids[0], ids[0]], states]}
    assert codec._decode_fast(twice, None, 0) is None
    _reject(_pack(twice), match="duplicate")
    tids, tstates = truth["targets"]
    _reject(_pack({**truth, "targets": [[tids[0], tids[0]], tstates]}), match="duplicate")
