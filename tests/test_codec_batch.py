"""``common.codec.decode_many``: a batch decodes to exactly what ``decode`` gives one by one.

The batch runs the Shares' float checks (finite track rows and summaries, positive definite
covariances with a margin, track steps >= 0) once over all of them; the mutations below aim at
exactly those checks (and at the margin's edge), so that a batch that decided differently from
``decode`` for any payload, or let one bad payload change another's result, fails here.
"""

import dataclasses
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import codec
from common.codec import DecodeError, decode, decode_many, encode
from common.messages import UNKNOWN_TARGET, Footprint, TrackTable
from reference.codec_reference import rows_valid_lapack
from test_codec import _POOL, _det, _messages, _paths, _share, assert_same


def _f4_share(**kw):
    """A share whose summary does not fit float16 (sent as float32)."""
    s = _share(**kw)
    return dataclasses.replace(s, map_summary=s.map_summary * 1e4)


def _with_extras(s):
    """A share with earlier footprints, held masks, NIS values and detections without identity."""
    h = s.header
    fps = tuple(Footprint(sender=a, step=h.step - d, center_m=(1.0, 2.0), half_width_m=(3.0, 4.0),
                          sigma_disc_m=1.0, sigma_lens=0.0) for a, d in (("uav_1", 1), ("uav_2", 3)))
    return dataclasses.replace(s, extra_footprints=fps, held=(("uav_0", 5), ("uav_2", 1 << 40)), nis=(0.5, 2.0),
                               detections=tuple(_det(i, step=h.step, target_id=UNKNOWN_TARGET) for i in range(3)))


_SHARES = [encode(m) for m in (
    _share(), _share(n_tracks=0, n_det=0), _share(n_tracks=1, step=3, seed=1), _share(n_tracks=20, n_det=3, seed=2),
    _f4_share(n_tracks=4, seed=3), _f4_share(n_tracks=0, seed=4), _with_extras(_share(n_tracks=6, step=90, seed=5)),
    _share(n_tracks=0, n_det=0, summary_shape=(1, 1), digest="00", step=0))]
_OTHERS = [encode(m) for m in _messages()]
_F4 = struct.Struct("<f")
_F4_VALUES = [float("nan"), float("inf"), -float("inf"), 0.0, -1.0, 1e-30, 1e30, 3.4e38, -3.4e38]
# a diagonal covariance (1, 1, 1, d): PD with the margin 1e-9 tr / 4 iff d > ~7.5e-10, so these
# values of d straddle the edge, where the batch's arithmetic must equal decode's to the last bit
_EDGE_D = [7.5e-10 * (1.0 + j * 2e-7) for j in range(-8, 9)] + [7.49999e-10, 7.50001e-10]
_HALF_NONFINITE = [0x7E00, 0x7C00, 0xFC00, 0x7C01]


def _mutant(payload: bytes, data) -> bytes:
    """``payload`` (a Share) with 1-3 mutations aimed at the checks the batch runs at once."""
    wire = msgpack.unpackb(payload, raw=False)
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        try:
            _mutate(wire, data)
        except (struct.error, TypeError, KeyError, IndexError, ValueError, AttributeError):
            pass  # an earlier mutation took away what this one changes
    return msgpack.packb(wire, use_bin_type=True)


def _mutate(wire: dict, data) -> None:
    """One of :func:`_mutant`'s mutations, in place."""
    ids, age, since, xp = wire["trk"]
    n = len(ids)
    op = data.draw(st.integers(0, 7), label="op")
    if op <= 3 and n:
        r = data.draw(st.integers(0, n - 1), label="row")
        row = list(struct.unpack("<14f", xp[56 * r:56 * r + 56]))
        if op == 0:  # any value of the row
            row[data.draw(st.integers(0, 13))] = data.draw(st.sampled_from(_F4_VALUES))
        elif op == 1:  # a covariance at the margin's edge: diag(1, 1, 1, d), upper triangle row-major
            row[4:] = [1.0, 0, 0, 0, 1.0, 0, 0, 1.0, 0, data.draw(st.sampled_from(_EDGE_D))]
        elif op == 2:  # a negative variance, or a correlation beyond 1
            row[data.draw(st.sampled_from([4, 8, 11, 13, 5, 6, 9]))] = data.draw(st.sampled_from([-1.0, 1e3]))
        else:  # a singular covariance
            row[4:] = [1.0] * 10
        wire["trk"][3] = xp[:56 * r] + struct.pack("<14f", *row) + xp[56 * r + 56:]
    elif op == 4 and n:  # a track step or last detection step < 0 (or just another one)
        column = data.draw(st.sampled_from([1, 2]))
        wire["trk"][column][data.draw(st.integers(0, n - 1))] += data.draw(st.sampled_from([1, 60, 10 ** 6]))
    elif op == 5:  # a summary value not finite (or, for float32, a large one)
        dtype, rows, cols, raw = wire["summary"]
        i = data.draw(st.integers(0, rows * cols - 1))
        if dtype == "f2":
            value = struct.pack("<H", data.draw(st.sampled_from(_HALF_NONFINITE)))
        else:
            value = _F4.pack(data.draw(st.sampled_from(_F4_VALUES)))
        wire["summary"][3] = raw[:len(value) * i] + value + raw[len(value) * (i + 1):]
    elif op == 6:  # any field, as in test_codec's field mutations
        path = data.draw(st.sampled_from(list(_paths(wire))[1:]))
        parent = wire
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = data.draw(st.sampled_from(_POOL))
    elif n > 1 and data.draw(st.booleans()):  # a duplicate id
        wire["trk"][0][1] = wire["trk"][0][0]
    else:  # a truncated row buffer
        wire["trk"][3] = xp[:-1]


def _payloads(data, size: int) -> list:
    out = []
    for _ in range(size):
        what = data.draw(st.integers(0, 9), label="what")
        if what <= 3:
            out.append(data.draw(st.sampled_from(_SHARES)))
        elif what <= 7:
            out.append(_mutant(data.draw(st.sampled_from(_SHARES)), data))
        elif what == 8:
            out.append(data.draw(st.sampled_from(_OTHERS)))
        else:
            out.append(data.draw(st.one_of(st.binary(max_size=40), st.sampled_from([None, "share", 3, bytearray(b"\x80")]))))
    return out


def _same(a, b) -> None:
    """Two outcomes of decoding one payload: equal messages, or DecodeErrors of one reason."""
    if isinstance(a, DecodeError) or isinstance(b, DecodeError):
        assert type(a) is DecodeError and type(b) is DecodeError and a.reason == b.reason, (a, b)
    else:
        assert_same(a, b)


def _one_by_one(payloads, kind):
    out = []
    for p in payloads:
        try:
            out.append(decode(p, kind))
        except DecodeError as e:
            out.append(e)
    return out


# inf + -inf in a finiteness sum (decode's, and the batch's) warns; the payload is refused all the same
pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered")
_SETTINGS = settings(max_examples=250, deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@_SETTINGS
@given(st.data())
def test_a_batch_decodes_as_decode_does_one_by_one(data):
    payloads = _payloads(data, data.draw(st.integers(0, 12), label="size"))
    kind = data.draw(st.sampled_from([None, "share", "share", "sense", "bogus", 3]), label="kind")
    got = decode_many(payloads, kind)
    assert isinstance(got, list) and len(got) == len(payloads)
    for a, b in zip(got, _one_by_one(payloads, kind)):
        _same(a, b)


@_SETTINGS
@given(st.data())
def test_one_bad_payload_changes_nothing_for_the_others(data):
    good = [data.draw(st.sampled_from(_SHARES)) for _ in range(data.draw(st.integers(1, 10)))]
    bad = _mutant(data.draw(st.sampled_from(_SHARES)), data)
    at = data.draw(st.integers(0, len(good)))
    alone = decode_many(good, "share")
    mixed = decode_many(good[:at] + [bad] + good[at:], "share")
    assert all(not isinstance(m, DecodeError) for m in alone)
    for a, b in zip(alone, mixed[:at] + mixed[at + 1:]):
        _same(a, b)
    _same(mixed[at], _one_by_one([bad], "share")[0])


def test_the_mutations_reach_every_float_check_of_the_batch():
    """The properties above could pass vacuously: the mutants must be refused for each of the
    values the batch checks, some accepted, and the margin's edge crossed both ways."""
    reasons, accepted = set(), []

    @_SETTINGS
    @given(st.data())
    def collect(data):
        out = decode_many([_mutant(data.draw(st.sampled_from(_SHARES)), data)], "share")[0]
        if isinstance(out, DecodeError):
            reasons.add(out.reason[:22])
        else:
            accepted.append(out)

    collect()
    for reason in ("trk.xp: a covariance i", "trk.xp: contains NaN o", "trk: a track or last d",
                   "summary: contains NaN "):
        assert reason in reasons, sorted(reasons)
    assert accepted
    outcomes = [isinstance(m, DecodeError) for m in decode_many([_edge_share(d) for d in _EDGE_D], "share")]
    assert True in outcomes and False in outcomes


def _edge_share(d: float) -> bytes:
    wire = msgpack.unpackb(_SHARES[0], raw=False)
    row = list(struct.unpack("<14f", wire["trk"][3][:56]))
    row[4:] = [1.0, 0, 0, 0, 1.0, 0, 0, 1.0, 0, d]
    wire["trk"][3] = struct.pack("<14f", *row) + wire["trk"][3][56:]
    return msgpack.packb(wire, use_bin_type=True)


def test_batched_tables_own_their_arrays_and_share_nothing():
    payloads = [_SHARES[3], _SHARES[0], _SHARES[1], _SHARES[4]]
    out = decode_many(payloads, "share")
    arrays = []
    for m, single in zip(out, _one_by_one(payloads, "share")):
        assert_same(m, single)
        t = m.tracks
        arrays += [t.target_ids, t.steps, t.last_detection_steps, t.states, t.covariances, m.map_summary, m.state]
        assert all(a.flags.writeable for a in arrays[-7:])
        if len(t):  # one (n, 20) float64 and one (3, n) int64 array of the message's own
            assert t.states.base is t.covariances.base and t.states.base.shape == (len(t), 20)
            assert t.target_ids.base is t.steps.base and t.target_ids.base.shape == (3, len(t))
    for i, a in enumerate(arrays):
        for b in arrays[i + 1:]:
            if a.base is None or a.base is not b.base:
                assert not np.shares_memory(a, b)
    before = decode(_SHARES[0])
    out[1].tracks.states[:] = 0.0
    assert_same(decode_many([_SHARES[0]])[0], before)


def test_a_batch_of_nothing_and_of_other_kinds():
    assert decode_many([]) == []
    for kind in (None, "sense", "cmd"):
        for a, b in zip(decode_many(_OTHERS, kind), _one_by_one(_OTHERS, kind)):
            _same(a, b)
    errors = decode_many([_SHARES[0], b"\xc1"], "nonsense")
    assert all(isinstance(e, DecodeError) and "expected_kind" in e.reason for e in errors)


def test_every_share_of_a_batch_with_a_bad_covariance_elsewhere_still_decodes():
    """The batch's Cholesky fails for one payload: bisected, every other one still decodes."""
    bad = _edge_share(1e-12)
    payloads = [_SHARES[3]] * 7 + [bad] + [_SHARES[2], _SHARES[6]] * 4
    out = decode_many(payloads, "share")
    assert isinstance(out[7], DecodeError) and "positive definite" in out[7].reason
    for i, (a, b) in enumerate(zip(out, _one_by_one(payloads, "share"))):
        _same(a, b)
        assert (i == 7) == isinstance(a, DecodeError)
    assert codec.decode_many([bad, bad], "share")[1].reason == out[7].reason


def _big_share(n_tracks: int, seed: int, ids=None) -> bytes:
    """A share of ``n_tracks`` tracks (target ids ``ids`` on the wire, default 0..n-1)."""
    payload = encode(_share(n_tracks=n_tracks, seed=seed))
    if ids is None:
        return payload
    wire = msgpack.unpackb(payload, raw=False)
    wire["trk"][0] = list(ids)
    return msgpack.packb(wire, use_bin_type=True)


def test_a_large_batch_decodes_as_decode_does_one_by_one():
    """A step of a swarm of 100 (tracks enough for the batch's quick positive definiteness test,
    ids and steps packed as single bytes), with target ids past 127, unsorted and duplicated
    ids (packed as larger ints, or out of order) and a bad covariance among them."""
    payloads = [_big_share(40 + i % 9, seed=i) for i in range(60)]
    payloads[3] = _big_share(30, 3, ids=[200 + 5 * i for i in range(30)])  # ids past a fixint
    payloads[7] = _big_share(30, 4, ids=list(range(29, -1, -1)))           # not increasing, unique
    payloads[11] = _big_share(30, 5, ids=[4] + list(range(1, 30)))          # a duplicate, out of order
    payloads[12] = _big_share(30, 6, ids=[300 + i for i in range(29)] + [300])  # a duplicate past 127
    payloads[20] = _edge_share(1e-12)
    payloads[21] = _edge_share(7.5e-10 * (1 + 4e-7))  # accepted at the margin's edge
    out = decode_many(payloads, "share")
    for a, b in zip(out, _one_by_one(payloads, "share")):
        _same(a, b)
    assert [i for i, m in enumerate(out) if isinstance(m, DecodeError)] == [11, 12, 20]
    assert "duplicate target id" in out[11].reason and "duplicate target id" in out[12].reason
    assert sum(len(m.tracks) for m in out if not isinstance(m, DecodeError)) >= codec._SURE_ROWS


def _covariance_rows(rng, m: int) -> np.ndarray:
    """Track rows ``(m, 20)`` with covariances from well conditioned to singular and indefinite,
    at scales from 1e-30 to 1e30, rounded through float32 as on the wire."""
    a = rng.normal(size=(m, 4, 4)) * rng.choice([1e-3, 1.0, 1e3], size=(m, 1, 4))
    cov = a @ a.transpose(0, 2, 1)
    w, v = np.linalg.eigh(cov)
    # the least eigenvalue relative to the largest: around the margin (1e-9), tiny, zero, negative
    rel = rng.choice([1e-2, 1e-6, 1e-8, 5e-9, 1.1e-9, 1e-9, 9e-10, 1e-12, 0.0, -1e-9, -1e-3], size=m)
    w[:, 0] = rel * w[:, 3]
    cov = (v * w[:, None, :]) @ v.transpose(0, 2, 1)
    cov *= rng.choice([1e-30, 1e-10, 1.0, 1e10, 1e30], size=(m, 1, 1))
    upper = cov[:, codec._TRIU[0], codec._TRIU[1]]
    xp = np.concatenate([rng.normal(size=(m, 4)), upper], axis=1).astype(np.float32)
    return codec._track_rows(xp.tobytes(), m)


def test_the_quick_positive_definiteness_test_decides_as_lapack():
    """_surely_cholesky only vouches for rows LAPACK accepts; with it, every row is decided as
    by LAPACK alone, and it vouches for the well conditioned ones (else it would save nothing)."""
    rng = np.random.default_rng(14)
    rows = _covariance_rows(rng, 4000)
    sure = codec._surely_cholesky(rows)
    lapack = np.array([rows_valid_lapack(rows[i:i + 1]) is None for i in range(len(rows))])
    assert not (sure & ~lapack).any()
    assert sure.sum() > 300 and (~lapack).sum() > 1000 and (lapack & ~sure).sum() > 300
    for lo in range(0, len(rows), 500):
        block = rows[lo:lo + 500]
        assert (codec._rows_valid(block) is None) == lapack[lo:lo + 500].all()
        good = block[lapack[lo:lo + 500]]
        assert len(good) >= codec._SURE_ROWS and codec._rows_valid(good) is None
