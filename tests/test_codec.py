"""Wire format (common/codec.py).

The ``msgpack`` package is the oracle of the wire: every payload must read with a plain
``msgpack.unpackb``, and payloads built by hand with ``msgpack.packb`` must decode.
"""

import dataclasses
import math
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import codec
from common.codec import DecodeError, EncodeError, decode, encode
from common.config import CostWeights
from common.faults import parse_link
from common.keys import is_valid_id
from common.messages import (SCHEMA_VERSION, UNKNOWN_TARGET, Cmd, Detection, DetectionReport, FaultChange,
                             Footprint, Header, LinkStats, MapSnapshot, MissionWeights, ProximityReport, SafetyFlags,
                             Sense, Share, TrackEstimate, TrackTable, Truth)

DIGEST = "0123456789abcdef" * 2  # as agent.knowledge.digest makes them: 32 lowercase hex digits


def _cov(rng):
    a = rng.normal(size=(4, 4))
    return a @ a.T + np.eye(4)


def _fp(sender="uav_1", step=7):
    return Footprint(sender=sender, step=step, center_m=(12.5, -40.25), half_width_m=(100.0, 75.0),
                     sigma_disc_m=2.0, sigma_lens=0.02)


def _det(i, sender="uav_1", step=7, target_id=None):
    return Detection(sender=sender, step=step, target_id=i if target_id is None else target_id,
                     position_m=(1.0 + i, -2.5 * i), variance_m2=4.0 + i, index=i)


def _report(m=3, frame="camera"):
    rng = np.random.default_rng(6)
    return DetectionReport(header=Header(sender="uav_1", step=12, t_s=3.25), frame=frame,
                           positions_m=rng.normal(size=(m, 2)) * 50, variances_m2=rng.random(m) + 1.0,
                           target_ids=np.array([UNKNOWN_TARGET, 4, UNKNOWN_TARGET, 0, 1][:m], dtype=np.int64))


def _track(rng, i, step=7):
    return TrackEstimate(target_id=i, step=step - i % 2, state=rng.normal(size=4) * 100, covariance=_cov(rng),
                         last_detection_step=max(step - i, 0))


def _share(n_tracks=3, n_det=2, step=7, summary_shape=(10, 16), digest=DIGEST, seed=0):
    rng = np.random.default_rng(seed)
    return Share(header=Header(sender="uav_1", step=step, t_s=step * 1.0), region="main",
                 state=rng.normal(size=4), waypoint_m=rng.normal(size=2),
                 footprint=_fp(step=step), detections=tuple(_det(i, step=step) for i in range(n_det)),
                 tracks=TrackTable.of(_track(rng, i, step) for i in range(n_tracks)), map_step=step - 1,
                 map_digest=digest, map_summary=rng.random(summary_shape) * 20,
                 mission_achievement=-0.125, stats=LinkStats(delivered=10, dropped=2, malformed=1, late=0))


def _sense(**changes):
    rng = np.random.default_rng(2)
    s = Sense(header=Header(sender="world", step=7, t_s=7.0), agent="uav_1", state=rng.normal(size=4),
              footprint=_fp(), detections=(_det(0), _det(4)), roster=("uav_0", "uav_1"), final=True)
    return dataclasses.replace(s, **changes)


def _truth():
    rng = np.random.default_rng(3)
    return Truth(header=Header(sender="world", step=7, t_s=7.0),
                 agent_states={"uav_0": rng.normal(size=4), "uav_1": rng.normal(size=4)},
                 target_states={0: rng.normal(size=4), 5: rng.normal(size=4)},
                 footprints=(_fp("uav_0"), _fp("uav_1")), roster=("uav_0", "uav_1"), silent=("uav_1",),
                 lost=("uav_2",), detection_truth={"uav_1": (5, UNKNOWN_TARGET), "uav_0": ()})


def _snapshot():
    rng = np.random.default_rng(4)
    return MapSnapshot(header=Header(sender="uav_1", step=7, t_s=7.0), region="main", map_step=7, digest=DIGEST,
                       knowledge=rng.random((5, 8)), cost_terms={"exploration": rng.random((5, 8))},
                       waypoint_m=np.array([1.0, 2.0]),
                       link_stats={"uav_0": LinkStats(5, 1, 0, 2), "uav_2": LinkStats()})


def _weights():
    return MissionWeights(header=Header(sender="operator", step=3, t_s=3.0),
                          weights={"target_attraction": 5.0, "region_exploration": 0.0})


def _faults():
    return FaultChange(header=Header(sender="launcher", step=0, t_s=0.0), loss=0.25,
                       links={"uav_0>*": 1.0, "*>uav_2": 0.5})


def _messages():
    rng = np.random.default_rng(1)
    return [
        _sense(),
        _sense(detections=(), roster=(), final=False),
        _sense(proximity=(ProximityReport("uav_0", 7, (10.5, -3.25), (1.0, -2.0)),
                          ProximityReport("uav_2", 5, (0.0, 400.0), (0.0, 0.0)))),
        _share(),
        _share(n_tracks=0, n_det=0, summary_shape=(1, 1), digest="00", step=0),
        dataclasses.replace(_share(), detections=tuple(_det(i, target_id=UNKNOWN_TARGET) for i in range(3)),
                            nis=(0.5, 3.25, 0.0)),
        Cmd(header=Header(sender="uav_1", step=7, t_s=7.0), u_mps2=np.array([0.5, -1.0]),
            waypoint_m=np.array([100.0, 200.0])),
        _truth(),
        Truth(header=Header(sender="world", step=0, t_s=0.0), agent_states={}, target_states={},
              footprints=(), roster=(), silent=(), lost=()),
        _weights(),
        _faults(),
        FaultChange(header=Header(sender="launcher", step=4, t_s=4.0)),
        _snapshot(),
        MapSnapshot(header=Header(sender="uav_1", step=0, t_s=0.0), region="main", map_step=-1, digest="00",
                    knowledge=np.zeros((3, 2)), waypoint_m=rng.normal(size=2)),
        _report(),
        _report(m=0, frame="map"),
    ]


def _rounded(msg):
    """What a message becomes on the wire: float32 tracks, float16 summary, symmetric covariance."""
    if isinstance(msg, Share):
        t = msg.tracks
        tracks = dataclasses.replace(
            t, states=t.states.astype(np.float32).astype(np.float64),
            covariances=(0.5 * (t.covariances + t.covariances.transpose(0, 2, 1))).astype(np.float32).astype(np.float64))
        return dataclasses.replace(msg, tracks=tracks,
                                   map_summary=msg.map_summary.astype(np.float16).astype(np.float64))
    if isinstance(msg, MapSnapshot):
        return dataclasses.replace(msg, cost_terms={k: v.astype(np.float32).astype(np.float64)
                                                    for k, v in msg.cost_terms.items()})
    return msg


def assert_same(a, b, path="msg"):
    """Field-by-field exact equality; numpy arrays must come back as float64 (int64 for integers)."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and b.dtype == (np.int64 if a.dtype.kind in "iu" else np.float64), path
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


# ---------------------------------------------------------------- the decode contract, as a test oracle

def _finite(x):
    return isinstance(x, float) and math.isfinite(x)


def _int_in(x, lo, hi=2 ** 62):
    return type(x) is int and lo <= x < hi


def _array(a, shape=None):
    return (isinstance(a, np.ndarray) and a.dtype == np.float64 and (shape is None or a.shape == shape)
            and bool(np.isfinite(a).all()))


def _sorted_ids(ids):
    return (type(ids) is tuple and all(map(is_valid_id, ids)) and list(ids) == sorted(set(ids)))


def _footprint_ok(fp, sender, step):
    return (type(fp) is Footprint and fp.sender == sender and fp.step == step
            and all(map(_finite, fp.center_m + fp.half_width_m)) and min(fp.half_width_m) > 0
            and _finite(fp.sigma_disc_m) and fp.sigma_disc_m > 0 and _finite(fp.sigma_lens) and fp.sigma_lens >= 0)


def _detections_ok(dets, sender, step):
    return type(dets) is tuple and len({d.key for d in dets}) == len(dets) and all(
        type(d) is Detection and d.sender == sender and d.step == step and _int_in(d.target_id, -1)
        and _int_in(d.index, 0) and all(map(_finite, d.position_m)) and _finite(d.variance_m2)
        and d.variance_m2 > 0 for d in dets)


def _stats_ok(s):
    return type(s) is LinkStats and all(_int_in(getattr(s, f.name), 0) for f in dataclasses.fields(s))


def contract_violations(msg):
    """The clauses of the decode contract (``common.codec``'s docstring) that ``msg`` breaks."""
    bad = []

    def need(ok, what):
        if not ok:
            bad.append(what)

    h = msg.header
    need(type(h) is Header and h.version == SCHEMA_VERSION and is_valid_id(h.sender)
         and _int_in(h.step, 0) and _finite(h.t_s), "header")
    if isinstance(msg, Sense):
        need(is_valid_id(msg.agent) and _array(msg.state, (4,)), "sense fields")
        need(_footprint_ok(msg.footprint, msg.agent, h.step), "sense footprint")
        need(_detections_ok(msg.detections, msg.agent, h.step), "sense detections")
        need(_sorted_ids(msg.roster) and type(msg.final) is bool, "sense roster/final")
    elif isinstance(msg, Share):
        need(is_valid_id(msg.region) and _array(msg.state, (4,)) and _array(msg.waypoint_m, (2,)), "share fields")
        need(_footprint_ok(msg.footprint, h.sender, h.step), "share footprint")
        need(_detections_ok(msg.detections, h.sender, h.step), "share detections")
        t = msg.tracks
        need(type(t) is TrackTable, "tracks type")
        columns = (t.target_ids, t.steps, t.last_detection_steps)
        n = len(t.target_ids) if isinstance(t.target_ids, np.ndarray) else -1
        if not all(isinstance(c, np.ndarray) and c.dtype == np.int64 and c.shape == (n,) for c in columns):
            bad.append("track columns")
        else:
            ids = t.target_ids.tolist()
            need(len(set(ids)) == n and all(i >= 0 for i in ids), "track ids")
            need(all(0 <= last <= step <= h.step for step, last in zip(t.steps.tolist(), t.last_detection_steps.tolist())),
                 "track steps")
            need(_array(t.states, (n, 4)) and _array(t.covariances, (n, 4, 4)), "track arrays")
            if _array(t.covariances, (n, 4, 4)):
                need(np.array_equal(t.covariances, t.covariances.transpose(0, 2, 1))
                     and bool(np.all(np.linalg.eigvalsh(t.covariances) > 0)), "track covariance PD")
        need(_int_in(msg.map_step, -1) and msg.map_step <= h.step, "map_step")
        need(isinstance(msg.map_digest, str), "digest")
        need(_array(msg.map_summary) and msg.map_summary.ndim == 2, "map_summary")
        need(_finite(msg.mission_achievement) and _stats_ok(msg.stats), "share scalars")
        need(type(msg.nis) is tuple and all(_finite(v) and v >= 0 for v in msg.nis), "share nis")
    elif isinstance(msg, Cmd):
        need(_array(msg.u_mps2, (2,)) and _array(msg.waypoint_m, (2,)), "cmd arrays")
    elif isinstance(msg, Truth):
        need(all(is_valid_id(a) and _array(x, (4,)) for a, x in msg.agent_states.items()), "agent states")
        need(all(_int_in(t, 0) and _array(x, (4,)) for t, x in msg.target_states.items()), "target states")
        need(all(_footprint_ok(fp, fp.sender, h.step) and is_valid_id(fp.sender) for fp in msg.footprints),
             "truth footprints")
        need(all(_sorted_ids(ids) for ids in (msg.roster, msg.silent, msg.lost)), "truth ids")
        need(all(is_valid_id(a) and type(ids) is tuple and all(_int_in(t, -1) for t in ids)
                 for a, ids in msg.detection_truth.items()), "detection truth")
    elif isinstance(msg, DetectionReport):
        m = len(msg.variances_m2) if isinstance(msg.variances_m2, np.ndarray) else -1
        need(msg.frame in ("map", "camera") and 0 <= m <= 256, "report frame/size")
        need(_array(msg.positions_m, (m, 2)) and _array(msg.variances_m2, (m,))
             and bool((msg.variances_m2 > 0).all()), "report arrays")
        need(isinstance(msg.target_ids, np.ndarray) and msg.target_ids.dtype == np.int64
             and msg.target_ids.shape == (m,) and bool((msg.target_ids >= -1).all()), "report ids")
    elif isinstance(msg, MissionWeights):
        names = {f.name for f in dataclasses.fields(CostWeights)}
        need(all(k in names and _finite(v) and v >= 0 for k, v in msg.weights.items()), "weights")
    elif isinstance(msg, FaultChange):
        need(msg.loss is None or (_finite(msg.loss) and 0 <= msg.loss <= 1), "loss")
        for k, v in msg.links.items():
            try:
                parse_link(k)
            except ValueError:
                bad.append("link pattern")
            need(_finite(v) and 0 <= v <= 1, "link loss")
    elif isinstance(msg, MapSnapshot):
        need(is_valid_id(msg.region) and _int_in(msg.map_step, -1) and msg.map_step <= h.step, "map fields")
        need(_array(msg.knowledge) and msg.knowledge.ndim == 2 and bool((msg.knowledge >= 0).all()), "knowledge")
        need(all(_array(v, msg.knowledge.shape) for v in msg.cost_terms.values()), "cost terms")
        need(_array(msg.waypoint_m, (2,)) and all(is_valid_id(a) and _stats_ok(s)
                                                  for a, s in msg.link_stats.items()), "map rest")
    else:
        bad.append(f"not a message: {type(msg).__name__}")
    return bad


# ---------------------------------------------------------------- round trips

@pytest.mark.parametrize("msg", _messages(), ids=lambda m: type(m).__name__)
def test_round_trip_every_kind(msg):
    payload = encode(msg)
    out = decode(payload, codec.kind_of(msg))
    assert_same(_rounded(msg), out)
    assert contract_violations(out) == []
    assert_same(out, decode(encode(out)))  # the rounded form is a fixed point


def test_track_table_of_estimates_and_back():
    rng = np.random.default_rng(5)
    estimates = [_track(rng, i, step=9) for i in (4, 0, 7)]
    table = TrackTable.of(estimates)
    assert len(table) == 3 and table.target_ids.tolist() == [4, 0, 7]
    assert table.states.shape == (3, 4) and table.covariances.shape == (3, 4, 4)
    assert {c.dtype for c in (table.target_ids, table.steps, table.last_detection_steps)} == {np.dtype(np.int64)}
    back = list(table)
    for e, b in zip(estimates, back):
        assert type(b) is TrackEstimate and type(b.target_id) is type(b.step) is type(b.last_detection_step) is int
        assert (b.target_id, b.step, b.last_detection_step) == (e.target_id, e.step, e.last_detection_step)
        assert np.array_equal(b.state, e.state) and np.array_equal(b.covariance, e.covariance)
    assert table.equals(TrackTable.of(back)) and not table.equals(TrackTable.of(back[:2]))
    assert not table.equals(TrackTable.of(back[::-1])) and not table.equals(tuple(back))
    estimates[0].state[0] += 1.0  # the table holds copies
    assert table.states[0, 0] != estimates[0].state[0]
    empty = TrackTable.empty()
    assert len(empty) == 0 and list(empty) == [] and empty.states.shape == (0, 4)
    assert empty.covariances.shape == (0, 4, 4) and empty.target_ids.dtype == np.int64


def test_decoded_tracks_equal_the_rounded_table():
    s = _share(n_tracks=20, n_det=3)
    out = decode(encode(s)).tracks
    assert out.equals(_rounded(s).tracks)
    assert decode(encode(dataclasses.replace(s, tracks=out))).tracks.equals(out)


def test_covariances_accepted_exactly_when_cholesky_succeeds():
    """decode's positive definiteness test says what np.linalg.cholesky of ``P - 1e-9 (tr P / 4) I``
    says, matrix by matrix: definite, semi-definite (singular), indefinite, tiny and huge
    scales, after float32 rounding; and what it accepts has eigenvalues > 0."""
    rng = np.random.default_rng(11)
    w = _wire(_share(n_tracks=1))
    accepted = rejected = 0
    for _ in range(400):
        q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
        eig = rng.choice([1.0, 0.1, 1e-3, 1e-7], size=4)
        if rng.random() < 0.5:  # one eigenvalue zero, barely or clearly negative
            eig[rng.integers(4)] = rng.choice([0.0, -1e-9, -1e-3, -1.0])
        eig *= 10.0 ** rng.integers(-6, 7)
        p = (q * eig) @ q.T
        upper = (0.5 * (p + p.T))[np.triu_indices(4)].astype(np.float32)
        xp = np.concatenate([np.zeros(4, np.float32), upper])
        sym = np.zeros((4, 4))
        sym[np.triu_indices(4)] = upper
        sym += np.triu(sym, 1).T
        try:
            np.linalg.cholesky(sym - 1e-9 * np.trace(sym) / 4.0 * np.eye(4))
            definite = True
        except np.linalg.LinAlgError:
            definite = False
        payload = _pack(_with_xp(w, xp[None]))
        if definite:
            accepted += 1
            assert np.array_equal(next(iter(decode(payload).tracks)).covariance, sym)
            assert np.linalg.eigvalsh(sym).min() > 0
        else:
            rejected += 1
            _reject(payload, match="positive definite")
    assert accepted > 50 and rejected > 50


def test_every_kind_is_covered():
    assert {codec.kind_of(m) for m in _messages()} == set(codec.KINDS)


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: type(m).__name__)
def test_plain_msgpack_reads_every_message(msg):
    wire = msgpack.unpackb(encode(msg), raw=False)
    assert wire["kind"] == codec.kind_of(msg) and wire["v"] == SCHEMA_VERSION
    assert wire["sender"] == msg.header.sender and wire["step"] == msg.header.step


def test_hand_built_payloads_decode():
    cmd = msgpack.packb({"kind": "cmd", "v": SCHEMA_VERSION, "sender": "uav_1", "step": 3, "t_s": 1.5,
                         "u": [0.5, -1.0], "wp": [10, 20.0], "un": [4.0, -2.0], "safe": 3})
    out = decode(cmd, "cmd")
    assert_same(Cmd(Header("uav_1", 3, 1.5), np.array([0.5, -1.0]), np.array([10.0, 20.0]), np.array([4.0, -2.0]),
                    int(SafetyFlags.ZONE | SafetyFlags.SEPARATION)), out)
    upper = [2.0, 0.5, 0, 0, 3.0, 0, 0, 1.0, 0.25, 4.0]
    share = {"kind": "share", "v": SCHEMA_VERSION, "sender": "uav_2", "step": 10, "t_s": 5.0,
             "region": "main", "state": [1.0, 2.0, 3.0, 4.0], "wp": [0.0, 1.0],
             "fp": [1.0, 2.0, 60.0, 45.0, 2.0, 0.0], "det": [[3, 5.0, 6.0, 4.0, 0], [-1, 7.0, 8.0, 9.0, 1]],
             "trk": [[3], [1], [2], np.array([1, 2, 3, 4] + upper, "<f4").tobytes()], "mstep": 9,
             "digest": bytes.fromhex(DIGEST), "summary": ["f4", 1, 2, np.array([0.5, 1.5], "<f4").tobytes()],
             "ma": -1.0, "stats": [1, 2, 3, 4], "u": [0.0, -5.0],
             "xfp": [["uav_0", 8, [5.0, 6.0, 60.0, 45.0, 2.0, 0.02]]], "held": [["uav_0", 5], ["uav_2", 7]]}
    out = decode(msgpack.packb(share, use_bin_type=True), "share")
    assert out.u_mps2.tolist() == [0.0, -5.0]
    assert out.extra_footprints == (Footprint("uav_0", 8, (5.0, 6.0), (60.0, 45.0), 2.0, 0.02),)
    assert out.held == (("uav_0", 5), ("uav_2", 7))
    assert contract_violations(out) == []
    assert out.footprint == Footprint("uav_2", 10, (1.0, 2.0), (60.0, 45.0), 2.0, 0.0)
    assert out.detections == (Detection("uav_2", 10, 3, (5.0, 6.0), 4.0),
                              Detection("uav_2", 10, UNKNOWN_TARGET, (7.0, 8.0), 9.0, index=1))
    assert [d.key for d in out.detections] == [("uav_2", 10, 3), ("uav_2", 10, -2)]
    assert out.nis == ()  # optional on the wire
    (t,) = out.tracks
    assert (t.target_id, t.step, t.last_detection_step) == (3, 9, 7)
    assert t.covariance[0, 1] == t.covariance[1, 0] == 0.5 and t.covariance[2, 3] == 0.25
    assert out.map_digest == DIGEST and out.stats == LinkStats(1, 2, 3, 4)


def test_float64_fields_bit_exact_and_covariance_symmetric():
    s = _share()
    out = decode(encode(s))
    assert out.state.tobytes() == s.state.tobytes()
    assert out.waypoint_m.tobytes() == s.waypoint_m.tobytes()
    assert out.map_digest == s.map_digest
    for t in out.tracks:
        assert np.array_equal(t.covariance, t.covariance.T)
    snap = _snapshot()
    assert decode(encode(snap)).knowledge.tobytes() == snap.knowledge.tobytes()


def test_large_summary_falls_back_to_float32():
    s = dataclasses.replace(_share(), map_summary=np.full((2, 3), 1e6))
    assert msgpack.unpackb(encode(s))["summary"][0] == "f4"
    assert np.array_equal(decode(encode(s)).map_summary, np.full((2, 3), 1e6))


def test_share_size_budget():
    s = _share(n_tracks=20, n_det=3, step=123456, summary_shape=(10, 16))
    size = len(encode(s))
    print(f"share with 20 tracks, 3 detections, 16x10 summary: {size} bytes")
    assert size <= 2048


def test_decoded_arrays_are_writable_float64_and_independent():
    payload = encode(_share(n_tracks=3))
    out = decode(payload)
    tab = out.tracks
    arrays = [out.state, out.waypoint_m, out.map_summary, tab.states, tab.covariances]
    arrays += [a for t in tab for a in (t.state, t.covariance)]
    for a in arrays:
        assert a.dtype == np.float64 and a.flags.writeable
    for i, a in enumerate(arrays[:5]):
        for b in arrays[i + 1:5]:
            assert not np.shares_memory(a, b)
    estimates = list(tab)
    for i, a in enumerate(estimates):
        for b in estimates[i + 1:]:
            assert not np.shares_memory(a.state, b.state) and not np.shares_memory(a.covariance, b.covariance)
    columns = (tab.target_ids, tab.steps, tab.last_detection_steps)
    assert all(c.dtype == np.int64 and c.flags.writeable for c in columns)
    before = tab.states[1].copy()
    tab.states[0] = 0.0
    tab.covariances[0] = 0.0
    assert np.array_equal(tab.states[1], before)
    assert_same(decode(payload), decode(payload))  # nothing shared with the payload either
    truth = decode(encode(_truth()))
    rows = list(truth.agent_states.values()) + list(truth.target_states.values())
    assert all(r.flags.writeable and r.shape == (4,) for r in rows)
    snap = decode(encode(_snapshot()))
    assert snap.knowledge.flags.writeable and snap.knowledge.flags.owndata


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


def _xp(w):
    """The (n, 14) float32 track rows of a Share's wire map, writable."""
    return np.frombuffer(w["trk"][3], dtype="<f4").reshape(-1, 14).copy()


def _with_xp(w, xp):
    return {**w, "trk": [*w["trk"][:3], xp.astype("<f4").tobytes()]}


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01", b"garbage!", b"\xff" * 100, b"\x00",
                                     _pack([1, 2, 3]), _pack("share"), _pack(None), _pack({})])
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
    _reject(encode(_share()) + b"\x00", match="trailing")


def test_wrong_version_rejected():
    w = _wire(_share())
    for v in (SCHEMA_VERSION - 1, SCHEMA_VERSION + 1, True, float(SCHEMA_VERSION), str(SCHEMA_VERSION)):
        _reject(_pack({**w, "v": v}), match="`$.v`")
    _reject(_pack({k: v for k, v in w.items() if k != "v"}), match="`v`")
    with pytest.raises(EncodeError, match="v"):
        encode(dataclasses.replace(_share(), header=Header("uav_1", 7, 7.0, version=1)))


def test_wrong_kind_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "kind": "bogus"}), match="kind")
    _reject(_pack({k: v for k, v in w.items() if k != "kind"}), match="kind")
    _reject(encode(_share()), "cmd", match="expected 'cmd'")
    _reject(encode(_share()), "no_such_kind", match="expected_kind")
    _reject(encode(_share()), ["share"], match="expected_kind")
    _reject(_pack({**_wire(Cmd(Header("uav_1", 1, 1.0), np.zeros(2), np.zeros(2))), "kind": "share"}),
            match="field")


def test_nan_and_inf_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "t_s": float("nan")}), match="t_s")
    _reject(_pack({**w, "ma": float("inf")}), match="ma")
    _reject(_pack({**w, "state": [0.0, float("nan"), 0.0, 0.0]}), match="state")
    _reject(_pack({**w, "wp": [float("-inf"), 0.0]}), match="wp")
    summary = list(w["summary"])
    summary[3] = np.full(160, np.inf, dtype="<f2").tobytes()
    _reject(_pack({**w, "summary": summary}), match="summary")
    fp = list(w["fp"])
    fp[0] = float("nan")
    _reject(_pack({**w, "fp": fp}), match="fp")
    xp = _xp(w)
    xp[1, 2] = np.nan
    _reject(_pack(_with_xp(w, xp)), match="trk")
    snap = _wire(_snapshot())
    knowledge = list(snap["knowledge"])
    knowledge[3] = np.full(40, np.inf).tobytes()
    _reject(_pack({**snap, "knowledge": knowledge}), match="knowledge")


def test_nan_rejected_in_encode_too():
    with pytest.raises(EncodeError, match="state"):
        encode(dataclasses.replace(_share(), state=np.array([0.0, np.nan, 0.0, 0.0])))


def test_wrong_shapes_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "state": [0.0] * 3}), match="state")
    summary = list(w["summary"])
    summary[1] = 11
    _reject(_pack({**w, "summary": summary}), match="summary")
    _reject(_pack({**w, "trk": [*w["trk"][:3], w["trk"][3][:-4]]}), match="trk")
    _reject(_pack({**w, "trk": [w["trk"][0], w["trk"][1][:-1], *w["trk"][2:]]}), match="trk")
    _reject(_pack({**w, "fp": w["fp"][:-1]}), match="fp")
    _reject(_pack({**w, "fp": w["fp"] + [1.0]}), match="fp")  # array-like records take no extras
    snap = _wire(_snapshot())
    cost = {"exploration": ["f4", 4, 8, np.zeros(32, dtype="<f4").tobytes()]}
    _reject(_pack({**snap, "cost": cost}), match="cost")
    _reject(_pack({**snap, "knowledge": ["f4", 5, 8, np.zeros(40, dtype="<f4").tobytes()]}), match="dtype")
    with pytest.raises(EncodeError, match="cannot encode share"):
        encode(dataclasses.replace(_share(), state=np.zeros(3)))


def test_missing_and_extra_fields_rejected():
    w = _wire(_share())
    _reject(_pack({k: v for k, v in w.items() if k != "wp"}), match="missing required field `wp`")
    _reject(_pack({k: v for k, v in w.items() if k != "sender"}), match="missing required field `sender`")
    _reject(_pack({**w, "zz": 1}), match="unknown field `zz`")
    _reject(_pack({**w, "trk": w["trk"] + [[]]}), match="trk")


def test_wrong_types_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "step": "7"}), match="step")
    _reject(_pack({**w, "step": True}), match="step")
    _reject(_pack({**w, "step": 1.5}), match="step")
    _reject(_pack({**w, "mstep": -2}), match="mstep")
    _reject(_pack({**w, "state": np.zeros(4).tobytes()}), match="state")
    _reject(_pack({**w, "det": {}}), match="det")
    _reject(_pack({**w, "digest": DIGEST}), match="digest")  # the text, not the bytes
    _reject(_pack({**_wire(_sense()), "final": 1}), match="final")
    _reject(_pack({**w, 5: 1}))  # non-string map key


def test_negative_variances_and_bad_covariances_rejected():
    w = _wire(_share())
    det = [list(d) for d in w["det"]]
    det[0][3] = -1.0
    _reject(_pack({**w, "det": det}), match="det")
    det[0][3] = 0.0
    _reject(_pack({**w, "det": det}), match="det")
    for i, value in ((4, -2.0), (4, 0.0), (2, 0.0), (5, -0.01)):  # sigma_disc_m, half width, sigma_lens
        fp = list(w["fp"])
        fp[i] = value
        _reject(_pack({**w, "fp": fp}), match="fp")
    xp = _xp(w)
    xp[0, 4] = -1.0  # P_00
    _reject(_pack(_with_xp(w, xp)), match="positive definite")
    xp = _xp(w)
    xp[0, 5] = 1e6  # |P_01| >> sqrt(P_00 P_11)
    _reject(_pack(_with_xp(w, xp)), match="positive definite")
    xp = _xp(w)
    xp[1, 4:] = [1, 1, 0, 0, 1, 0, 0, 1, 0, 1]  # |P_01| = sqrt(P_00 P_11): singular, not definite
    _reject(_pack(_with_xp(w, xp)), match="positive definite")
    xp = _xp(w)
    xp[2, 4:] = [1, 0.9, 0.9, 0, 1, -0.9, 0, 1, 0, 1]  # every |P_ij| < 1 but one eigenvalue < 0
    _reject(_pack(_with_xp(w, xp)), match="positive definite")


def test_step_relations_rejected():
    w = _wire(_share())
    _reject(_pack({**w, "step": -1}), match="step")
    _reject(_pack({**w, "step": 2 ** 62}), match="step")
    _reject(_pack({**w, "mstep": w["step"] + 1}), match="mstep")
    ids, age, since, xp = w["trk"]
    _reject(_pack({**w, "trk": [ids, [w["step"] + 1] + age[1:], since, xp]}), match="step")  # track step < 0
    _reject(_pack({**w, "trk": [ids, age, [-1] + since[1:], xp]}), match="trk")  # last detection after step
    _reject(_pack({**w, "trk": [[ids[0]] * len(ids), age, since, xp]}), match="duplicate")
    snap = _wire(_snapshot())
    _reject(_pack({**snap, "mstep": snap["step"] + 1}), match="mstep")
    sense = _wire(_sense())
    _reject(_pack({**sense, "roster": ["uav_1", "uav_0"]}), match="roster")
    _reject(_pack({**sense, "roster": ["uav_0", "uav_0"]}), match="roster")
    truth = _wire(_truth())
    _reject(_pack({**truth, "silent": ["uav_1", "uav_0"]}), match="silent")
    _reject(_pack({**truth, "agents": [truth["agents"][0]] * 2}), match="duplicate")
    _reject(_pack({**truth, "targets": [truth["targets"][0]] * 2}), match="duplicate")


def test_encode_refuses_what_the_wire_cannot_carry():
    s = _share()
    other_step = dataclasses.replace(s.footprint, step=6)
    with pytest.raises(EncodeError, match="footprint"):
        encode(dataclasses.replace(s, footprint=other_step))
    with pytest.raises(EncodeError, match="detection"):
        encode(dataclasses.replace(s, detections=(_det(0, sender="uav_9"),)))
    with pytest.raises(EncodeError, match="footprint"):
        encode(_sense(footprint=_fp(sender="uav_0")))
    with pytest.raises(EncodeError, match="digest"):
        encode(dataclasses.replace(s, map_digest="ABC"))
    t0 = next(iter(s.tracks))
    with pytest.raises(EncodeError):
        encode(dataclasses.replace(s, tracks=TrackTable.of([dataclasses.replace(t0, last_detection_step=t0.step + 1)])))
    with pytest.raises(EncodeError):
        encode(dataclasses.replace(s, tracks=TrackTable.of([t0, t0])))  # duplicate target id
    singular = np.zeros((4, 4))
    with pytest.raises(EncodeError, match="positive definite"):
        encode(dataclasses.replace(s, tracks=TrackTable.of([dataclasses.replace(t0, covariance=singular)])))
    with pytest.raises(EncodeError, match="TrackTable"):
        encode(dataclasses.replace(s, tracks=tuple(s.tracks)))


def test_invalid_ids_names_and_values_rejected():
    w = _wire(_share())
    for bad in ("a/b", "*", "", "x y", "uav$", "uav\n", "x" * 129):
        _reject(_pack({**w, "sender": bad}), match="sender")
    _reject(_pack({**w, "region": "**"}), match="region")
    _reject(_pack({**_wire(_truth()), "roster": ["uav_0", "a/b"]}), match="roster")
    fc = _wire(_faults())
    _reject(_pack({**fc, "links": {"a>b>c": 0.5}}), match="link pattern")
    _reject(_pack({**fc, "links": {"a/b>*": 0.5}}), match="link pattern")
    _reject(_pack({**fc, "links": {"a>b": 1.5}}), match="links")
    _reject(_pack({**fc, "loss": 1.5}), match="loss")
    _reject(_pack({**fc, "loss": -0.0 - 1e-9}), match="loss")
    mw = _wire(_weights())
    _reject(_pack({**mw, "weights": {"no_such_weight": 1.0}}), match="weights")
    _reject(_pack({**mw, "weights": {"target_attraction": -4.0}}), match="weights")
    _reject(_pack({**mw, "weights": {"target_attraction": float("inf")}}), match="weights")
    with pytest.raises(EncodeError, match="sender"):
        encode(Cmd(Header(sender="a/b", step=1, t_s=1.0), np.zeros(2), np.zeros(2)))
    with pytest.raises(EncodeError, match="weights"):
        encode(MissionWeights(Header("operator", 1, 0.0), {"no_such_weight": 1.0}))


def test_decoded_weights_always_apply_to_cost_weights():
    out = decode(encode(_weights()))
    weights = dataclasses.replace(CostWeights(), **out.weights)
    assert weights.target_attraction == 5.0


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.one_of(st.text(max_size=140), st.text(alphabet="ab_.-/*$ \n\t0Z", max_size=6)))
def test_id_schema_agrees_with_is_valid_id(value):
    w = _wire(_share())
    try:
        out = decode(_pack({**w, "region": value}))
    except DecodeError:
        assert not is_valid_id(value)
    else:
        assert is_valid_id(value) and out.region == value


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


@pytest.mark.filterwarnings("ignore:overflow encountered in cast")
def test_encode_refuses_exactly_what_decode_would_reject():
    base = _share(n_tracks=3, n_det=2)
    t0 = next(iter(base.tracks))
    bad_cov = t0.covariance.copy()
    bad_cov[0, 1] = bad_cov[1, 0] = 1e3 * np.sqrt(bad_cov[0, 0] * bad_cov[1, 1])

    def track(**changes):
        return dataclasses.replace(base, tracks=TrackTable.of([dataclasses.replace(t0, **changes)]))

    def table(**changes):
        return dataclasses.replace(base, tracks=dataclasses.replace(base.tracks, **changes))

    rejected = {
        "nan state": dataclasses.replace(base, state=np.array([0.0, np.nan, 0.0, 0.0])),
        "inf waypoint": dataclasses.replace(base, waypoint_m=np.array([np.inf, 0.0])),
        "bad region": dataclasses.replace(base, region="a b"),
        "negative variance_m2": dataclasses.replace(
            base, detections=(dataclasses.replace(base.detections[0], variance_m2=-1.0),)),
        "negative target id": dataclasses.replace(
            base, detections=(dataclasses.replace(base.detections[0], target_id=-3),)),
        "map_step": dataclasses.replace(base, map_step=-5),
        "map_step ahead": dataclasses.replace(base, map_step=base.header.step + 1),
        "mission nan": dataclasses.replace(base, mission_achievement=float("nan")),
        "stats": dataclasses.replace(base, stats=LinkStats(delivered=-1)),
        "summary inf": dataclasses.replace(base, map_summary=np.full((10, 16), np.inf)),
        "summary empty": dataclasses.replace(base, map_summary=np.zeros((0, 16))),
        "summary huge": dataclasses.replace(base, map_summary=np.full((10, 16), 1e39)),
        "track nan": track(state=np.full(4, np.nan)),
        "track beyond float32": track(state=np.full(4, 1e39)),
        "track cov": track(covariance=bad_cov),
        "track id": track(target_id=-1),
        "track ahead": track(step=base.header.step + 1),
        "short states": table(states=base.tracks.states[:, :3]),
        "fewer states": table(states=base.tracks.states[:2]),
        "fewer steps": table(steps=base.tracks.steps[:2]),
        "float ids": table(target_ids=base.tracks.target_ids + 0.5),
        "tracks as estimates": dataclasses.replace(base, tracks=tuple(base.tracks)),
        "step as text": dataclasses.replace(base, map_step="6"),
        "bad header step": dataclasses.replace(base, header=Header(sender="uav_1", step=-3, t_s=1.0)),
    }
    sent = {
        "column state": track(state=t0.state.reshape(4, 1)),
        "huge float64 state": dataclasses.replace(base, state=np.full(4, 1e308)),
        "int t_s": dataclasses.replace(base, header=Header(sender="uav_1", step=7, t_s=7)),
        "numpy scalars": dataclasses.replace(base, map_step=np.int64(6), mission_achievement=np.float32(0.5)),
        "int32 and float32 tables": table(target_ids=base.tracks.target_ids.astype(np.int32),
                                          steps=base.tracks.steps.astype(np.int32),
                                          states=base.tracks.states.astype(np.float32)),
        "column states": table(states=base.tracks.states[:, :, None]),
    }
    for name, msg in rejected.items():
        with pytest.raises(EncodeError):
            encode(msg)
    for name, msg in sent.items():
        assert contract_violations(decode(encode(msg))) == [], name


# ---------------------------------------------------------------- decode is total (property tests)

_VALID = [encode(m) for m in _messages()] + [encode(_share(n_tracks=20, n_det=3))]
_POOL = [None, True, False, 0, -1, 1, 7, 2 ** 61, 2 ** 62, 2 ** 63, -2 ** 62 - 1, 1.5, -0.0, float("nan"),
         float("inf"), 1e308, "", "a/b", "uav_0", "f2", "f8", "*>uav_0", b"", b"\x00" * 4, [], {}, [1, 2],
         [1.0, 2.0], [1.0, 2.0, 3.0, 4.0], {"target_attraction": 1.0}]


def _check_total(payload):
    """decode returns a message satisfying the contract, or raises DecodeError: nothing else."""
    try:
        out = decode(payload)
    except DecodeError:
        return None
    assert contract_violations(out) == []
    assert_same(out, decode(encode(out)))  # anything accepted is a valid message again
    return out


def _paths(node, path=()):
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, path + (i,))


_SETTINGS = settings(max_examples=300, deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.too_slow])


@_SETTINGS
@given(st.binary(max_size=300))
def test_decode_is_total_on_arbitrary_bytes(payload):
    _check_total(payload)


@_SETTINGS
@given(st.sampled_from(_VALID), st.lists(st.tuples(st.integers(0, 3), st.integers(0, 2 ** 20),
                                                   st.integers(0, 255)), min_size=1, max_size=4))
def test_decode_is_total_on_byte_mutations(payload, ops):
    b = bytearray(payload)
    for op, pos, value in ops:
        i = pos % max(len(b), 1)
        if op == 0 and b:
            b[i] = value
        elif op == 1 and b:
            b[i] ^= 1 << (value % 8)
        elif op == 2:
            del b[i:]  # truncation
        else:
            b[i:i] = bytes([value])
    _check_total(bytes(b))


@_SETTINGS
@given(st.sampled_from(_VALID), st.data())
def test_decode_is_total_on_field_mutations(payload, data):
    wire = msgpack.unpackb(payload, raw=False)
    paths = list(_paths(wire))[1:]
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        other = data.draw(st.sampled_from(paths))
        parent = wire
        try:
            for key in path[:-1]:
                parent = parent[key]
            source = wire
            for key in other:
                source = source[key]
            key = path[-1]
            old = parent[key]
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed the path
        if not isinstance(parent, (dict, list)):
            continue  # or replaced a container by a scalar
        op = data.draw(st.integers(0, 3))
        if op == 0:
            parent[key] = data.draw(st.sampled_from(_POOL))
        elif op == 1:
            parent[key] = msgpack.unpackb(msgpack.packb(source, use_bin_type=True), raw=False)  # field swap
        elif op == 2:
            del parent[key]
        elif isinstance(old, bytes) and old:
            i = data.draw(st.integers(0, len(old) - 1))
            parent[key] = old[:i] + bytes([data.draw(st.integers(0, 255))]) + old[i + 1:]
        else:
            parent[key] = data.draw(st.sampled_from(_POOL))
    _check_total(msgpack.packb(wire, use_bin_type=True))


def test_mutated_payloads_are_mostly_rejected_and_some_accepted():
    """The property tests above could pass vacuously: check that mutations do both."""
    rng = np.random.default_rng(1234)
    outcomes = set()
    for _ in range(400):
        b = bytearray(_VALID[int(rng.integers(len(_VALID)))])
        b[int(rng.integers(len(b)))] = int(rng.integers(256))
        outcomes.add(_check_total(bytes(b)) is None)
    assert outcomes == {True, False}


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


def test_peek_step():
    assert codec.peek_step(encode(_share(step=42))) == 42
    assert codec.peek_step(_pack({"step": 5, "other": [1, {"x": b""}]})) == 5
    for junk in (b"", b"\xc1", _pack([1]), _pack({"step": "3"}), _pack({"step": True}), None):
        assert codec.peek_step(junk) is None


# ---------------------------------------------------------------- schema 4: detections without identity

def test_detection_key_names_a_detection_without_identity_by_its_index():
    assert _det(3).key == ("uav_1", 7, 3)  # identity mode: unchanged
    assert _det(0, target_id=UNKNOWN_TARGET).key == ("uav_1", 7, -1)
    assert _det(2, target_id=UNKNOWN_TARGET).key == ("uav_1", 7, -3)
    assert Detection("uav_1", 7, 5, (0.0, 0.0), 1.0).index == 0


def test_detection_rules_of_schema_4():
    w = _wire(_sense())
    assert [d[4] for d in w["det"]] == [0, 4]  # the index is on the wire
    for bad, match in (([[-2, 1.0, 2.0, 4.0, 0]], "det"), ([[0, 1.0, 2.0, 4.0, -1]], "det"),
                       ([[-1, 1.0, 2.0, 4.0, 1], [-1, 3.0, 2.0, 4.0, 1]], "index"),
                       ([[2, 1.0, 2.0, 4.0, 0], [2, 3.0, 2.0, 4.0, 1]], "target id"),
                       ([[2, 1.0, 2.0, 4.0]], "det")):
        _reject(_pack({**w, "det": bad}), match=match)
        _reject(_pack({**_wire(_share()), "det": bad}), match=match)
    # identified detections may share an index (hand-built ones all have 0); the keys differ
    out = decode(_pack({**w, "det": [[2, 1.0, 2.0, 4.0, 0], [3, 1.0, 2.0, 4.0, 0], [-1, 0.0, 0.0, 1.0, 0]]}))
    assert [d.key[2] for d in out.detections] == [2, 3, -1]
    with pytest.raises(EncodeError, match="index"):
        encode(_sense(detections=(_det(0, target_id=-1), dataclasses.replace(_det(1, target_id=-1), index=0))))


def test_share_nis_and_truth_detection_truth_rules():
    w = _wire(dataclasses.replace(_share(), nis=(1.0, 2.5)))
    assert w["nis"] == [1.0, 2.5]
    for bad in ([-0.5], [float("nan")], [float("inf")], ["1"], 1.0):
        _reject(_pack({**w, "nis": bad}), match="nis")
    t = _wire(_truth())
    assert decode(_pack({k: v for k, v in t.items() if k != "dtruth"})).detection_truth == {}
    _reject(_pack({**t, "dtruth": [["uav_1", [0]], ["uav_1", [1]]]}), match="duplicate")
    _reject(_pack({**t, "dtruth": [["uav_1", [-2]]]}), match="dtruth")
    _reject(_pack({**t, "dtruth": [["a/b", [0]]]}), match="dtruth")
    assert decode(encode(_truth())).detection_truth == {"uav_1": (5, -1), "uav_0": ()}


def test_detection_report_round_trip_and_rules():
    msg = _report(m=5)
    out = decode(encode(msg), "detections")
    assert_same(msg, out)
    assert out.target_ids.tolist() == [-1, 4, -1, 0, 1] and len(out) == 5
    assert out.positions_m.flags.writeable and not np.shares_memory(out.positions_m, out.variances_m2)
    w = _wire(msg)
    assert w["frame"] == "camera" and w["det"][0][3] == -1
    for bad, match in (({"frame": "world"}, "frame"), ({"frame": None}, "frame"),
                       ({"det": [[0.0, 0.0, 0.0, 1]]}, "det"), ({"det": [[0.0, 0.0, -1.0, 1]]}, "det"),
                       ({"det": [[0.0, 0.0, 1.0, -2]]}, "det"), ({"det": [[float("nan"), 0.0, 1.0, 0]]}, "det"),
                       ({"det": [[0.0, 0.0, 1.0]]}, "det"), ({"det": [[0.0, 0.0, 1.0, 0, 5]]}, "det"),
                       ({"det": [[0.0, 0.0, 1.0, 0.5]]}, "det"), ({"det": [[0.0, 0.0, 1.0, 0]] * 257}, "<= 256"),
                       ({"extra": 1}, "extra")):
        _reject(_pack({**w, **bad}), match=match)
    assert len(decode(_pack({**w, "det": [[1.0, 2.0, 3.0, 0]] * 256})).variances_m2) == 256
    _reject(encode(msg), "share", match="expected 'share'")
    _reject(b"\x00" * (codec.SIZE_CAPS["detections"] + 1), "detections", match="cap")
    assert len(encode(_report(m=5))) < 400
    with pytest.raises(EncodeError, match="expected"):
        encode(dataclasses.replace(msg, variances_m2=msg.variances_m2[:4]))
    with pytest.raises(EncodeError, match="integers"):
        encode(dataclasses.replace(msg, target_ids=msg.target_ids.astype(float)))
    with pytest.raises(EncodeError):
        encode(dataclasses.replace(msg, frame="world"))
    with pytest.raises(EncodeError):
        encode(dataclasses.replace(msg, variances_m2=np.zeros(5)))
    big = DetectionReport(Header("uav_1", 1, 0.0), "map", np.zeros((256, 2)) + 1e300, np.full(256, 1e300),
                          np.arange(256, dtype=np.int64))
    assert len(encode(big)) <= codec.SIZE_CAPS["detections"]  # the largest valid report fits its cap


def test_a_sense_without_proximity_reports_keeps_its_bytes_and_refuses_bad_ones():
    """The reports are optional on the wire: a Sense without them packs no ``prox`` key (old
    runs keep their bytes); reports of the agent itself, unsorted or of a later step are refused."""
    plain = _sense()
    assert b"prox" not in encode(plain)
    assert decode(encode(plain)).proximity == ()
    rep = ProximityReport("uav_0", 7, (1.0, 2.0), (3.0, 4.0))
    assert b"prox" in encode(_sense(proximity=(rep,)))
    for bad, why in (((dataclasses.replace(rep, vehicle="uav_1"),), "own agent"),
                     ((dataclasses.replace(rep, vehicle="uav_3"), rep), "sorted"),
                     ((dataclasses.replace(rep, step=8),), "after")):
        with pytest.raises(EncodeError, match=why):
            encode(_sense(proximity=bad))
