"""``common.codec.encode`` decides as the receiver's full decode would, more cheaply.

``encode`` checks a packed payload without building the message: a Sense's and a Truth's id
lists by a lookup of their packed bytes (each distinct list checked once), a Share's tracks
and summary on the arrays it packed. ``reference.codec_reference.encode_checked`` is the reference: the packed
bytes through the receiver's whole schema and post-check. For random valid and invalid
messages (NaN and inf, float32 and float16 overflow, bad ids, unsorted or duplicate rosters,
wrong shapes and types, covariances at the edge of positive definite, oversized payloads) both
must raise EncodeError in the same cases, and otherwise return the same bytes, which decode.
"""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import codec
from common.codec import EncodeError, decode, encode
from common.messages import UNKNOWN_TARGET, Footprint, Header, LinkStats, ProximityReport, Sense, TrackTable, Truth
from test_codec import _det, _fp, _messages, _share
from reference.codec_reference import encode_checked

_SETTINGS = settings(max_examples=400, deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.too_slow])

_BAD_IDS = ["", "a b", "a/b", "uav*", "x" * 129, 3, None, b"uav_0", 1.5]
_FLOATS = [0.0, -0.0, 1.0, -3.5, 65504.0, 65519.0, 65520.0, -65520.0, 3.4028234e38, 3.5e38, 1e39, 1e308,
           float("nan"), float("inf"), -float("inf"), 1e-30, 7.5e-10]
# values of d in a covariance diag(1, 1, 1, d): PD with the decoder's margin iff d > ~7.5e-10
_EDGE_D = [7.5e-10 * (1.0 + j * 1e-7) for j in range(-6, 7)] + [0.0, -1e-12, 1e-3]


def _pick(data, chosen, name, choices, label):
    """``choices[0]`` unless ``name`` is the field ``chosen`` to vary, else one of ``choices``."""
    return data.draw(st.sampled_from(choices), label=label) if chosen == name else choices[0]


def _roster(data, n_max, chosen="roster"):
    """An id list: mostly sorted unique valid ids (some of them every time the same), else
    unsorted, duplicated, or holding an invalid id."""
    n = data.draw(st.integers(0, n_max), label="roster size")
    ids = sorted(f"uav_{i}" for i in range(n))
    how = _pick(data, chosen, "roster", ["sorted", "long", "unsorted", "duplicate", "bad id", "str subclass", "list"],
                "roster")
    if how == "long":
        ids = sorted(f"{i:04d}" + "x" * 120 for i in range(n))
    elif how == "unsorted" and n > 1:
        i = data.draw(st.integers(0, n - 2))
        ids[i], ids[i + 1] = ids[i + 1], ids[i]
    elif how == "duplicate" and n > 0:
        i = data.draw(st.integers(0, n - 1))
        ids.insert(i, ids[i])
    elif how == "bad id":
        ids.insert(data.draw(st.integers(0, n)), data.draw(st.sampled_from(_BAD_IDS)))
    elif how == "str subclass":
        ids = [np.str_(a) for a in ids]
    return list(ids) if how == "list" else tuple(ids)


def _value(data, label):
    return data.draw(st.sampled_from(_FLOATS), label=label)


def _vector(data, n, label, chosen):
    """``n`` floats; if ``chosen``, some of them extreme, or another shape, or a non-number."""
    how = _pick(data, chosen, label, ["ok", "extreme", "shape", "object"], label)
    v = np.arange(1.0, n + 1.0)
    if how == "extreme":
        v[data.draw(st.integers(0, n - 1))] = _value(data, label)
    elif how == "shape":
        v = np.zeros(data.draw(st.sampled_from([n - 1, n + 1, 0])))
    elif how == "object":
        return [1.0] * (n - 1) + ["x"]
    return v


def _footprint(data, sender, step, chosen):
    fp = _fp(sender=sender, step=step)
    how = _pick(data, chosen, "footprint", ["ok", "value", "sender", "step"], "footprint")
    if how == "value":
        name = data.draw(st.sampled_from(["center_m", "half_width_m", "sigma_disc_m", "sigma_lens"]))
        v = _value(data, name)
        fp = dataclasses.replace(fp, **{name: (v, 1.0) if name.endswith("_m") and name != "sigma_disc_m" else v})
    elif how == "sender":
        fp = dataclasses.replace(fp, sender="uav_9")
    elif how == "step":
        fp = dataclasses.replace(fp, step=step + 1)
    return fp


def _detections(data, sender, step, chosen):
    n = data.draw(st.integers(0, 4), label="detections")
    dets = [_det(i, sender=sender, step=step) for i in range(n)]
    if n and chosen == "detections":
        i = data.draw(st.integers(0, n - 1))
        how = data.draw(st.sampled_from(["variance", "position", "target", "duplicate", "sender", "unknown"]))
        d = dets[i]
        dets[i] = {"variance": lambda: dataclasses.replace(d, variance_m2=_value(data, "variance")),
                   "position": lambda: dataclasses.replace(d, position_m=(_value(data, "x"), 0.0)),
                   "target": lambda: dataclasses.replace(d, target_id=-2),
                   "duplicate": lambda: dataclasses.replace(d, target_id=dets[0].target_id),
                   "sender": lambda: dataclasses.replace(d, sender="uav_9"),
                   "unknown": lambda: dataclasses.replace(d, target_id=UNKNOWN_TARGET, index=0)}[how]()
    return tuple(dets)


def _header(data, sender, chosen):
    how = _pick(data, chosen, "header", ["ok", "step", "sender", "t_s", "version"], "header")
    h = Header(sender=sender, step=7, t_s=7.0)
    if how == "step":
        return dataclasses.replace(h, step=data.draw(st.sampled_from([-1, 2 ** 62, 2 ** 64, 7.0, True])))
    if how == "sender":
        return dataclasses.replace(h, sender=data.draw(st.sampled_from(_BAD_IDS)))
    if how == "t_s":
        return dataclasses.replace(h, t_s=_value(data, "t_s"))
    if how == "version":
        return dataclasses.replace(h, version=3)
    return h


def _chosen(data, fields):
    """The field to vary (None: none, about one message in four)."""
    return data.draw(st.sampled_from([None] * max(1, len(fields) // 3) + fields), label="field varied")


def _proximity(data, agent, step, chosen):
    """0-4 reports of other vehicles; maybe of the agent itself, unsorted, after the step, or not finite."""
    n = data.draw(st.integers(0, 4), label="reports")
    reps = [ProximityReport(f"uav_{i + 2}", step - i % 2, (10.0 * i, -5.0), (1.0, 2.0)) for i in range(n)]
    how = _pick(data, chosen, "proximity", ["ok", "own", "unsorted", "step", "value", "id"], "proximity defect")
    if n and how == "own":
        reps[-1] = dataclasses.replace(reps[-1], vehicle=agent)
    elif n > 1 and how == "unsorted":
        reps[0], reps[1] = reps[1], reps[0]
    elif n and how == "step":
        reps[0] = dataclasses.replace(reps[0], step=step + 1)
    elif n and how == "value":
        reps[0] = dataclasses.replace(reps[0], velocity_mps=(_value(data, "velocity"), 0.0))
    elif n and how == "id":
        reps[0] = dataclasses.replace(reps[0], vehicle=data.draw(st.sampled_from(_BAD_IDS)))
    return tuple(reps)


def _sense(data):
    chosen = _chosen(data, ["header", "agent", "final", "state", "footprint", "detections", "roster", "proximity"])
    h = _header(data, "world", chosen)
    agent = _pick(data, chosen, "agent", ["uav_1", "a b", ""], "agent")
    final = _pick(data, chosen, "final", [False, True, np.bool_(True), 1, None], "final")
    return Sense(header=h, agent=agent, state=_vector(data, 4, "state", chosen),
                 footprint=_footprint(data, agent, h.step, chosen), detections=_detections(data, agent, h.step, chosen),
                 roster=_roster(data, 120, chosen), final=final, proximity=_proximity(data, agent, h.step, chosen))


def _tracks(data, step, chosen):
    """A track table of 0-20 tracks; maybe with a defect the receiver refuses (or nearly)."""
    n = data.draw(st.integers(0, 20), label="tracks")
    rng = np.random.default_rng(data.draw(st.integers(0, 3), label="seed"))
    ids = np.arange(n, dtype=np.int64)
    steps = np.full(n, step, dtype=np.int64) - rng.integers(0, 3, n)
    lasts = steps - rng.integers(0, 3, n)
    states = rng.normal(size=(n, 4)) * 100.0
    a = rng.normal(size=(n, 4, 4))
    covs = a @ a.transpose(0, 2, 1) + np.eye(4)
    how = _pick(data, chosen, "tracks", ["ok", "value", "edge", "asymmetric", "ids", "steps", "steps", "shape", "dtype"],
                "track defect")
    if n and how == "value":
        i = data.draw(st.integers(0, n - 1))
        if data.draw(st.booleans()):
            states[i, data.draw(st.integers(0, 3))] = _value(data, "track state")
        else:
            j, k = data.draw(st.integers(0, 3)), data.draw(st.integers(0, 3))
            covs[i, j, k] = _value(data, "track covariance")
    elif n and how == "edge":
        covs[data.draw(st.integers(0, n - 1))] = np.diag([1.0, 1.0, 1.0, data.draw(st.sampled_from(_EDGE_D))])
    elif n and how == "asymmetric":
        i = data.draw(st.integers(0, n - 1))
        covs[i, 0, 1] += data.draw(st.sampled_from([1e-3, 10.0, 1e3]))
    elif n and how == "ids":
        ids[data.draw(st.integers(0, n - 1))] = data.draw(st.sampled_from([-1, 0, 2 ** 62]))
    elif n and how == "steps":
        i = data.draw(st.integers(0, n - 1))
        which = data.draw(st.sampled_from(["ahead", "last ahead", "last negative"]), label="step defect")
        if which == "ahead":
            steps[i] = step + 1
        elif which == "last ahead":
            lasts[i] = steps[i] + 1
        else:
            lasts[i] = -1
    elif how == "shape":
        which = data.draw(st.sampled_from(["states", "steps", "covs"]))
        if which == "states":
            states = states[:, :3]
        elif which == "steps":
            steps = steps[: max(n - 1, 0)]
        else:
            covs = covs[:, :3, :3]
    elif n and how == "dtype":
        ids = ids + 0.5 if data.draw(st.booleans()) else ids.astype(np.int32)
    return TrackTable(ids, steps, lasts, states, covs)


def _summary(data, chosen):
    shape = _pick(data, chosen, "summary shape", [(10, 16), (1, 1), (4, 4), (0, 16), (16,), (2, 2, 2), (100, 100),
                                                  (80, 120)], "summary shape")
    arr = np.full(shape, 0.25)
    if arr.size and chosen == "summary":
        arr.flat[data.draw(st.integers(0, arr.size - 1))] = _value(data, "summary")
    return arr


def _share_msg(data):
    chosen = _chosen(data, ["header", "held", "xfp", "region", "state", "waypoint", "footprint", "detections",
                            "tracks", "tracks", "tracks", "map_step", "digest", "summary", "summary shape",
                            "achievement", "stats", "u", "nis"])
    h = _header(data, "uav_1", chosen)
    base = _share(step=7)
    held_n = data.draw(st.integers(0, 20), label="held")
    held = [(a, 5) for a in sorted(f"uav_{i}" for i in range(held_n))]
    if held and chosen == "held":
        i = data.draw(st.integers(0, len(held) - 1))
        held[i] = data.draw(st.sampled_from([("uav_0", 2 ** 62), ("uav_0", -1), ("a b", 1), held[0]]))
    xfp = tuple(Footprint(sender=a, step=h.step - d, center_m=(1.0, 2.0), half_width_m=(3.0, 4.0),
                          sigma_disc_m=1.0, sigma_lens=0.0)
                for a, d in data.draw(st.lists(st.tuples(st.sampled_from(["uav_0", "uav_2"]),
                                                         st.sampled_from([1, 2, 62] if chosen != "xfp" else
                                                                         [1, 2, 62, 63, 0])),
                                               max_size=3, unique=chosen != "xfp"),
                                      label="extra footprints"))
    return dataclasses.replace(
        base, header=h, region=_pick(data, chosen, "region", ["main", "a b"], "region"),
        state=_vector(data, 4, "state", chosen), waypoint_m=_vector(data, 2, "waypoint", chosen),
        footprint=_footprint(data, "uav_1", h.step, chosen), detections=_detections(data, "uav_1", h.step, chosen),
        tracks=_tracks(data, h.step if type(h.step) is int and 0 <= h.step < 2 ** 62 else 7, chosen),
        map_step=_pick(data, chosen, "map_step", [6, 7, 8, -1, -2, np.int64(6), "6"], "map_step"),
        map_digest=_pick(data, chosen, "digest", [base.map_digest, "ABC", "0", ""], "digest"),
        map_summary=_summary(data, chosen),
        mission_achievement=_pick(data, chosen, "achievement", [-0.5, float("nan"), 1e39], "achievement"),
        stats=_pick(data, chosen, "stats", [LinkStats(1, 2, 3, 4), LinkStats(delivered=-1)], "stats"),
        u_mps2=_vector(data, 2, "u", chosen), extra_footprints=xfp, held=tuple(held),
        nis=tuple(data.draw(st.lists(st.sampled_from([0.0, 1.5, -1.0, float("nan")] if chosen == "nis" else [0.0, 1.5]),
                                     max_size=3), label="nis")))


def _truth(data):
    chosen = _chosen(data, ["header", "roster", "silent", "lost", "footprints", "agent state", "targets", "dtruth"])
    h = _header(data, "world", chosen)
    roster = _roster(data, 100, chosen)
    agents = [a for a in roster if isinstance(a, str)]
    fps = tuple(_fp(sender=a, step=h.step) for a in agents[:data.draw(st.integers(0, len(agents)))])
    if fps and chosen == "footprints":
        fps = fps[:-1] + (dataclasses.replace(fps[-1], step=h.step + 1),)
    return Truth(header=h, agent_states={a: _vector(data, 4, "agent state", chosen) if i == 0 else np.zeros(4)
                                         for i, a in enumerate(agents)},
                 target_states={t: np.ones(4) for t in _pick(data, chosen, "targets", [(0, 5), (), (-1,)], "targets")},
                 footprints=fps, roster=roster, silent=_roster(data, 5, "roster" if chosen == "silent" else None),
                 lost=_roster(data, 5, "roster" if chosen == "lost" else None),
                 detection_truth={a: _pick(data, chosen, "dtruth", [(1, -1), (), (-2,)], "dtruth") for a in agents[:3]})


def _outcome(fn, msg):
    try:
        return fn(msg)
    except EncodeError:
        return None


def _agree(msg):
    """encode and the reference raise in the same cases, else return the same decodable bytes."""
    ref = _outcome(encode_checked, msg)
    got = _outcome(encode, msg)
    assert (got is None) == (ref is None), (ref is None, msg)
    if got is not None:
        assert got == ref
        decode(got, codec.kind_of(msg))  # never sends what a receiver rejects
    return got


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@_SETTINGS
@given(st.data())
def test_sense_encode_decides_as_the_receiver(data):
    _agree(_sense(data))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@_SETTINGS
@given(st.data())
def test_share_encode_decides_as_the_receiver(data):
    _agree(_share_msg(data))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@settings(_SETTINGS, max_examples=200)
@given(st.data())
def test_truth_encode_decides_as_the_receiver(data):
    _agree(_truth(data))


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: type(m).__name__)
def test_every_kind_encodes_as_the_reference(msg):
    assert _agree(msg) is not None


def test_the_property_tests_meet_both_outcomes():
    """The strategies above draw accepted and refused messages of each kind (else the
    equivalence they test would be vacuous)."""
    outcomes = {}

    @settings(_SETTINGS, max_examples=150)
    @given(st.data())
    def run(data):
        for name, build in (("sense", _sense), ("share", _share_msg), ("truth", _truth)):
            outcomes.setdefault(name, set()).add(_outcome(encode_checked, build(data)) is None)

    with np.errstate(all="ignore"):
        run()
    assert outcomes == {"sense": {True, False}, "share": {True, False}, "truth": {True, False}}


def test_a_checked_roster_is_still_checked_with_the_rest():
    """A roster found valid once is looked up, never taken as the whole message's verdict;
    an invalid one is refused every time (it is not remembered)."""
    roster = tuple(sorted(f"uav_{i}" for i in range(100)))
    ok = Sense(header=Header("world", 3, 1.5), agent="uav_1", state=np.zeros(4), footprint=_fp(step=3),
               detections=(), roster=roster)
    assert decode(encode(ok)).roster == roster
    for bad in (dataclasses.replace(ok, state=np.array([0.0, np.nan, 0.0, 0.0])),
                dataclasses.replace(ok, footprint=_fp(step=4)),
                dataclasses.replace(ok, detections=(_det(0, step=3), _det(0, step=3)))):
        with pytest.raises(EncodeError):
            encode(bad)
    unsorted = roster[1:2] + roster[:1] + roster[2:]
    for _ in range(2):
        with pytest.raises(EncodeError, match="roster"):
            encode(dataclasses.replace(ok, roster=unsorted))
        with pytest.raises(EncodeError, match="roster"):
            encode(dataclasses.replace(ok, roster=roster + ("a b",)))
    assert encode(ok) == encode_checked(ok)


def test_the_id_list_memory_stays_bounded():
    for n in range(3 * codec._ID_LISTS_CAP):
        encode(Sense(header=Header("world", 3, 1.5), agent="uav_1", state=np.zeros(4), footprint=_fp(step=3),
                     detections=(), roster=(f"uav_{n}",)))
        assert len(codec._id_lists_seen) <= codec._ID_LISTS_CAP


def _table_with(s, i=0, **columns):
    t = s.tracks
    arrays = {name: getattr(t, name).copy() for name in ("target_ids", "steps", "last_detection_steps", "states",
                                                         "covariances")}
    for name, (index, value) in columns.items():
        arrays[name][index] = value
    return dataclasses.replace(s, tracks=TrackTable(**arrays))


def _edge_shares():
    s = _share(n_tracks=4, step=7)
    yield "last detection step < 0", _table_with(s, last_detection_steps=(0, -1))
    yield "track step ahead", _table_with(s, steps=(1, 8))
    for d in _EDGE_D:
        yield f"covariance diag(1, 1, 1, {d!r})", _table_with(s, covariances=(2, np.diag([1.0, 1.0, 1.0, d])))
    for v in (3.4028234e38, 3.5e38, 1e39, float("nan"), float("inf")):
        yield f"track state {v}", _table_with(s, states=((1, 2), v))
    for v in (65504.0, 65519.0, 65520.0, -65520.0, 3.5e38, 1e39, float("nan"), -float("inf")):
        yield f"summary value {v}", dataclasses.replace(s, map_summary=np.full((10, 16), v))
    yield "summary of 160 kB", dataclasses.replace(s, map_summary=np.full((200, 200), 1e6))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("name, msg", list(_edge_shares()), ids=[n for n, _ in _edge_shares()])
def test_share_edges_decide_as_the_receiver(name, msg):
    _agree(msg)
