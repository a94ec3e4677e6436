"""Wire format of every mesh message (and the msgpack of the recording file's records). The
only module importing msgpack and msgspec.

Message payloads
----------------
A payload is one msgpack map, declared once below as msgspec Structs (``_SenseW``,
``_ShareW``, ...) and decoded through one tagged union on ``kind``::

    {"kind": "<kind>", "v": SCHEMA_VERSION, "sender": id, "step": int, "t_s": float, ...body}

Kinds (:data:`KINDS`) and their bodies (wire key: meaning)::

    sense            agent: id, state: [4], fp: footprint, det: [detection], roster: [id], final: bool,
                     prox: [proximity report] (optional, default [] and then not sent: the
                     bytes of a Sense without proximity reports are those of before)
    share            region: id, state: [4], wp: [2], fp: footprint, det: [detection], trk: tracks,
                     mstep: map_step, digest: bin, summary: grid, ma: mission_achievement,
                     stats: link stats, u: [2] (the step's commanded input),
                     xfp: [[sender, step, footprint]] (earlier footprints: late, not lost),
                     held: [[sender, mask]] (footprints held, bit i = step - 62 + i),
                     nis: [float >= 0] (optional, default [])
    cmd              u: [2] (u_mps2), wp: [2] (waypoint_m), un: [2] or nil (u_nominal_mps2),
                     safe: int in [0, 63] (common.messages.SafetyFlags)
    truth            agents: [[id, [4]]], targets: [[target id, [4]]], fps: [[id, footprint]],
                     roster, silent, lost: [id], dtruth: [[id, [target id or -1]]] (optional,
                     default []: the true target of each detection, -1 a false alarm)
    detections       frame: "map" | "camera", det: [[x, y, variance_m2, target id or -1]]
                     (at most 256; common.messages.DetectionReport)
    mission_weights  weights: {name of a common.config.CostWeights field: float >= 0}
    fault_change     loss: float in [0, 1] or nil, links: {"sender>receiver": float in [0, 1]},
                     optional: params: {name: float} (common.faults.LinkParams), lp: {"sender>receiver":
                     {name: float}}, part: [[id]] or nil (partition groups)
    map              region: id, mstep: map_step, digest: bin, knowledge: grid, cost: {name: grid},
                     wp: [2], stats: {id: link stats}

Sub-records are positional arrays (msgspec ``array_like``) to stay small:

- vectors (states ``[x, y, vx, vy]``, inputs, waypoints): arrays of float64
- footprint: ``[cx, cy, hx, hy, sigma_disc_m, sigma_lens]``; its sender and step are not sent
  but are the message's: ``agent`` and ``step`` for a Sense, ``sender`` and ``step`` for a
  Share, the paired id and ``step`` in a Truth
- detection: ``[target_id, x, y, variance_m2, index]`` (``target_id`` -1: no identity);
  sender and step likewise the message's
- link stats: ``[delivered, dropped, malformed, late]``
- proximity report: ``[vehicle, step, x, y, vx, vy]`` (``common.messages.ProximityReport``);
  vehicle ids sorted, unique and not the Sense's agent, steps at most the message's
- tracks (columnar): ``[ids, age, since, xp]``: ``age`` = header step - track step and
  ``since`` = track step - last detection step (small ints >= 0, so the track relations hold
  by the schema), ``xp`` the ``(n, 14)`` little-endian **float32** rows ``[x (4), P (10)]``,
  state then the upper triangle (row-major) of the symmetrised covariance (a Share with 20
  tracks must fit in 2 KiB)
- grid (2-D array): ``[dtype, rows, cols, bytes]``, dtype ``"f2"``, ``"f4"`` or ``"f8"``,
  little-endian, row-major
- digests: the bytes of a lowercase hex digest (decoded back to that hex text)

Precision on the wire (decoded arrays are always float64):

==========================  ======================================================
Share.state, waypoint_m     float64 (exact)
Share.tracks                float32 state and covariance (symmetrised, upper triangle)
Share.map_summary           float16 when every value fits, else float32
Sense/Cmd/Truth arrays      float64 (exact)
MapSnapshot.knowledge       float64 (exact: a late joiner adopts it, digest must match)
MapSnapshot.cost_terms      float32 (plots)
==========================  ======================================================

So ``decode(encode(m)) == m`` field by field, exactly except for the float32/float16 fields.
Because a peer only ever sees the rounded tracks, an in-process harness that wants to be bit
for bit identical with the mesh must pass Shares through ``decode(encode(share))`` too.

Decoding
--------
Strict and total: :func:`decode` returns a message of :mod:`common.messages` or raises
:class:`DecodeError`, nothing else. The size is checked before any unpacking (the expected
kind's cap of :data:`SIZE_CAPS`, else :data:`MAX_PAYLOAD`, then the kind's cap). The schema
states types, ranges, id patterns, tuple lengths and unknown fields; one post-check per kind
(``_CHECKS``) states the rest: finite buffers of the right length, positive definite
covariances (one Cholesky over all tracks), unique track ids, sorted unique rosters, link
patterns (:func:`common.faults.parse_link`), ``map_step <= step``.

:func:`decode_many` decodes a batch (a node's drained shares of one step) to exactly what
:func:`decode` gives for each payload, message or DecodeError, returned in a list: the Shares'
value checks (finite track rows and summaries, positive definite covariances, track steps
>= 0) run once over the batch, by the function decode runs on one share (``_share_values``),
and a payload that fails any other check takes decode's path alone.

What decode returns is TRUSTED by nodes and cores (nothing validates it again). The contract:

- every float finite; states ``(4,)``, inputs and waypoints ``(2,)``, covariances ``(4, 4)``,
  float64; header version ``SCHEMA_VERSION``, sender a valid id, ``0 <= step < 2**62``;
- footprints: half widths and ``sigma_disc_m`` > 0, ``sigma_lens >= 0``; detections: variance
  > 0, target id >= -1 (-1: unknown), index >= 0, keys (``Detection.key``: the target id, or
  without one the index) unique within the message; a Sense's or
  Share's footprint and detections are its own (the message's sender or agent, and its step);
  rosters, silent and lost lists sorted and unique; a Share's NIS values finite >= 0; a Sense's
  proximity reports of vehicles sorted, unique and not its agent, of steps <= its step;
- a Truth's detection truth: unique valid agent ids, target ids >= -1;
- a DetectionReport: frame ``"map"`` or ``"camera"``, at most 256 detections, positions
  ``(m, 2)``, variances ``(m,)`` finite > 0, target ids ``(m,)`` int64 >= -1;
- a Share's tracks: unique target ids >= 0, ``0 <= last_detection_step <= step <= header
  step``, symmetric positive definite covariances; ``map_step <= header step``; the map
  summary 2-D and finite; link counters >= 0;
- weights: names of ``common.config.CostWeights`` fields, values >= 0; fault changes: loss
  None or in [0, 1], valid link patterns, link losses in [0, 1], link-model parameters valid
  (``common.faults.check_params``: probabilities in [0, 1], integral step and byte counts),
  partition groups of valid ids, none in two groups;
- map snapshots: knowledge 2-D, finite, >= 0; cost terms of the knowledge's shape.

Checks that depend on the receiver (the Sense is mine and after my step, the share is of my
region and team, the key names the header's sender) are receive rules: ``agent.receive``,
``world.core``.

:func:`encode` builds the wire Struct, packs it and runs the receiver's schema and post-check
on the packed bytes, so it raises :class:`EncodeError` instead of ever sending what a receiver
would reject (a footprint or detection of another sender or step, a non-PD covariance after
rounding to float32, a digest that is not lowercase hex, too large for its kind, ...). It decides
as that full decode (``pack_unchecked`` then ``decode``, tested against it) but cheaper: an id list it found
valid before (the roster of every Sense of a step) is a lookup of its packed bytes, and a Share's
tracks and summary are checked on the arrays it packed.

A Share's tracks decode to a :class:`~common.messages.TrackTable` built straight from the wire
columns, with no object per track (iterating the table makes ``TrackEstimate`` s on demand).
Decoded arrays are writable float64 and own their data, except the table's: its states and
covariances are (disjoint) views of one ``(n, 20)`` float64 array per message, its ids, steps
and last detection steps rows of one ``(3, n)`` int64 array.

The recording file (:mod:`common.recording`) is a stream of msgpack values too: its records
are packed and read here (:func:`pack_record`, :func:`unpack_stream`).
"""

import dataclasses
import math
import re
import sys
from itertools import accumulate
from typing import Annotated, Any, BinaryIO, Callable, Iterator, Literal, Sequence, Union

import msgpack
import msgspec
import numpy as np
from msgspec import Meta, Struct

from common.config import CostWeights
from common.faults import PARAM_NAMES, Partition, check_params, parse_link
from common.keys import MAX_ID_LEN
from common.messages import (DETECTION_FRAMES, HELD_WINDOW_STEPS, MAX_REPORT_DETECTIONS, SCHEMA_VERSION,
                             UNKNOWN_TARGET, Cmd, Detection, DetectionReport, FaultChange, Footprint, Header,
                             LinkStats, MapSnapshot, MissionWeights, ProximityReport, SafetyFlags, Sense, Share,
                             TrackTable, Truth)

KIB = 1024
MIB = 1024 * KIB

KINDS: dict[str, type] = {
    "sense": Sense,
    "share": Share,
    "cmd": Cmd,
    "truth": Truth,
    "mission_weights": MissionWeights,
    "fault_change": FaultChange,
    "map": MapSnapshot,
    "detections": DetectionReport,
}
_KIND_OF_TYPE = {cls: kind for kind, cls in KINDS.items()}

SIZE_CAPS: dict[str, int] = {
    "sense": 64 * KIB,
    "share": 64 * KIB,
    "cmd": 4 * KIB,
    "truth": 8 * MIB,
    "mission_weights": 16 * KIB,
    "fault_change": 64 * KIB,
    "map": 64 * MIB,
    "detections": 16 * KIB,
}
MAX_PAYLOAD = max(SIZE_CAPS.values())
JSON_LIKE_CAP = 1 * MIB

_MAX_INT = 2 ** 62
_MAX_DIM = 1 << 20
_MAX_F = sys.float_info.max
_LOWER_HEX = re.compile(r"(?:[0-9a-f]{2}){1,64}")
_DTYPES = {"f2": np.dtype("<f2"), "f4": np.dtype("<f4"), "f8": np.dtype("<f8")}
_F4 = _DTYPES["f4"]
_F16_MAX = float(np.finfo(np.float16).max)
_TRIU = np.triu_indices(4)
_EYE4 = np.eye(4)
_PD_MARGIN = 1e-9   # least eigenvalue accepted, relative to the mean one
# a (4, 4) covariance from its 10 upper-triangle values (row-major): P_ij = upper[index[i, j]]
_UPPER_OF = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(*_TRIU))}
_SYM_FROM_UPPER = np.array([[_UPPER_OF[min(i, j), max(i, j)] for j in range(4)] for i in range(4)])
# a track row [x (4), P upper (10)] -> [x (4), P row-major (16)]
_ROW_FROM_WIRE = np.concatenate([np.arange(4), 4 + _SYM_FROM_UPPER.ravel()])


class DecodeError(ValueError):
    """A payload that is not a valid message; ``reason`` says why."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


class EncodeError(ValueError):
    """A message that cannot be sent (it would fail decoding); names the field."""


def kind_of(msg: object) -> str:
    """The wire kind of a message object (``"share"`` for a :class:`Share`, ...)."""
    try:
        return _KIND_OF_TYPE[type(msg)]
    except KeyError:
        raise EncodeError(f"cannot encode a {type(msg).__name__}: not a message type "
                          f"({', '.join(c.__name__ for c in KINDS.values())})") from None


# ---------------------------------------------------------------- the schema

Finite = Annotated[float, Meta(ge=-_MAX_F, le=_MAX_F)]  # NaN fails every comparison
NonNeg = Annotated[float, Meta(ge=0.0, le=_MAX_F)]
Positive = Annotated[float, Meta(gt=0.0, le=_MAX_F)]
Prob = Annotated[float, Meta(ge=0.0, le=1.0)]
Count = Annotated[int, Meta(ge=0, lt=_MAX_INT)]
MapStep = Annotated[int, Meta(ge=-1, lt=_MAX_INT)]  # -1: a map that holds no footprint yet
TargetId = Annotated[int, Meta(ge=UNKNOWN_TARGET, lt=_MAX_INT)]  # -1: no identity (or a false alarm)
Dim = Annotated[int, Meta(ge=1, le=_MAX_DIM)]
# common.keys.is_valid_id as a schema (a test checks that the two agree)
Id = Annotated[str, Meta(min_length=1, max_length=MAX_ID_LEN, pattern=r"^[A-Za-z0-9_.\-]+\Z")]
Name = Annotated[str, Meta(pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,63}\Z")]
LinkPattern = Annotated[str, Meta(max_length=2 * MAX_ID_LEN + 1)]  # then parse_link
Digest = Annotated[bytes, Meta(min_length=1, max_length=64)]
WeightName = Literal[tuple(f.name for f in dataclasses.fields(CostWeights))]
ParamName = Literal[PARAM_NAMES]
Vec2 = tuple[Finite, Finite]
Vec4 = tuple[Finite, Finite, Finite, Finite]


class _Record(Struct, array_like=True, forbid_unknown_fields=True, frozen=True, gc=False):
    """A positional sub-record."""


class _FootprintW(_Record):
    cx: Finite
    cy: Finite
    hx: Positive
    hy: Positive
    sigma_disc_m: Positive
    sigma_lens: NonNeg


class _DetectionW(_Record):
    target_id: TargetId
    x: Finite
    y: Finite
    variance_m2: Positive
    index: Count


class _ReportDetectionW(_Record):
    x: Finite
    y: Finite
    variance_m2: Positive
    target_id: TargetId


class _StatsW(_Record):
    delivered: Count
    dropped: Count
    malformed: Count
    late: Count


class _TracksW(_Record):
    ids: list[Count]
    age: list[Count]    # header step - track step
    since: list[Count]  # track step - last detection step
    xp: bytes           # (n, 14) float32: state (4), covariance upper triangle (10)


class _GridW(_Record):
    dtype: Literal["f2", "f4", "f8"]
    rows: Dim
    cols: Dim
    data: bytes


class _MessageW(Struct, tag_field="kind", forbid_unknown_fields=True, frozen=True, gc=False):
    """The header every message starts with."""

    v: Literal[SCHEMA_VERSION]
    sender: Id
    step: Count
    t_s: Finite


class _ProximityW(_Record):
    vehicle: Id
    step: Count
    x: Finite
    y: Finite
    vx: Finite
    vy: Finite


class _SenseW(_MessageW, tag="sense", omit_defaults=True):
    agent: Id
    state: Vec4
    fp: _FootprintW
    det: list[_DetectionW]
    roster: list[Id]
    final: bool
    prox: list[_ProximityW] = []


class _LateFootprintW(_Record):
    sender: Id
    step: Count
    fp: _FootprintW


class _HeldW(_Record):
    sender: Id
    mask: Annotated[int, Meta(ge=0, lt=2 ** HELD_WINDOW_STEPS)]


class _ShareW(_MessageW, tag="share"):
    region: Id
    state: Vec4
    wp: Vec2
    fp: _FootprintW
    det: list[_DetectionW]
    trk: _TracksW
    mstep: MapStep
    digest: Digest
    summary: _GridW
    ma: Finite
    stats: _StatsW
    u: Vec2
    xfp: list[_LateFootprintW]
    held: list[_HeldW]
    nis: list[NonNeg] = []


class _CmdW(_MessageW, tag="cmd"):
    u: Vec2
    wp: Vec2
    un: Union[Vec2, None]
    safe: Annotated[int, Meta(ge=0, le=sum(f.value for f in SafetyFlags))]


class _TruthW(_MessageW, tag="truth"):
    agents: list[tuple[Id, Vec4]]
    targets: list[tuple[Count, Vec4]]
    fps: list[tuple[Id, _FootprintW]]
    roster: list[Id]
    silent: list[Id]
    lost: list[Id]
    dtruth: list[tuple[Id, list[TargetId]]] = []


class _MissionWeightsW(_MessageW, tag="mission_weights"):
    weights: dict[WeightName, NonNeg]


class _FaultChangeW(_MessageW, tag="fault_change", omit_defaults=True):
    loss: Union[Prob, None]
    links: dict[LinkPattern, Prob]
    # the link models beyond Bernoulli loss (common.faults.LinkParams); absent: unchanged
    params: dict[ParamName, NonNeg] = {}
    lp: dict[LinkPattern, dict[ParamName, NonNeg]] = {}
    part: Union[list[list[Id]], None] = None


class _DetectionReportW(_MessageW, tag="detections"):
    frame: Literal[DETECTION_FRAMES]
    det: Annotated[list[_ReportDetectionW], Meta(max_length=MAX_REPORT_DETECTIONS)]


class _MapW(_MessageW, tag="map"):
    region: Id
    mstep: MapStep
    digest: Digest
    knowledge: _GridW
    cost: dict[Name, _GridW]
    wp: Vec2
    stats: dict[Id, _StatsW]


_WIRE: dict[str, type] = {
    "sense": _SenseW, "share": _ShareW, "cmd": _CmdW, "truth": _TruthW,
    "mission_weights": _MissionWeightsW, "fault_change": _FaultChangeW, "map": _MapW,
    "detections": _DetectionReportW,
}
_KIND_OF_WIRE = {cls: kind for kind, cls in _WIRE.items()}
# the union, not one decoder per kind: decoding a tagged Struct alone would accept a missing tag
_DECODER = msgspec.msgpack.Decoder(Union[tuple(_WIRE.values())])


def _enc_hook(obj: Any) -> Any:
    """numpy scalars as Python numbers (anything else cannot be sent)."""
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


# ---------------------------------------------------------------- post-decode checks (one per kind)

def _unsorted(ids: list[str], what: str) -> str | None:
    """Why ``ids`` are refused (not sorted and unique), or None."""
    if any(a >= b for a, b in zip(ids, ids[1:])):
        return f"{what}: ids not sorted and unique ({ids!r})"
    return None


def _sorted_ids(ids: list[str], what: str) -> None:
    why = _unsorted(ids, what)
    if why is not None:
        raise DecodeError(why)


def _grid_refusal(g: _GridW, what: str, dtypes: tuple[str, ...]) -> str | None:
    """Why a grid is refused for its dtype or its size (the checks before its values), or None."""
    if g.dtype not in dtypes:
        return f"{what}: dtype {g.dtype!r} not one of {dtypes}"
    if len(g.data) != g.rows * g.cols * _DTYPES[g.dtype].itemsize:
        return f"{what}: {len(g.data)} bytes for {g.rows} x {g.cols} {g.dtype}"
    return None


def _grid_array(g: _GridW) -> np.ndarray:
    """The values of a grid that passed :func:`_grid_refusal`, float64 ``(rows, cols)``, its own."""
    return np.frombuffer(g.data, _DTYPES[g.dtype]).reshape(g.rows, g.cols).astype(np.float64)


def _grid(g: _GridW, what: str, dtypes: tuple[str, ...]) -> np.ndarray:
    """A grid as a finite float64 ``(rows, cols)`` array of its own."""
    why = _grid_refusal(g, what, dtypes)
    if why is not None:
        raise DecodeError(why)
    dtype = _DTYPES[g.dtype]
    arr = _grid_array(g)
    # a float64 sum of float16/32 values cannot overflow: it is finite iff every value is
    if not (math.isfinite(np.add.reduce(arr, None)) if dtype.itemsize < 8 else np.isfinite(arr).all()):
        raise DecodeError(f"{what}: contains NaN or inf")
    return arr


def _empty_table() -> TrackTable:
    """A table of no estimates (what ``TrackTable.empty()`` gives, without its per-row path)."""
    return _Table(np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 4)),
                  np.empty((0, 4, 4)))


def _track_rows(xp: bytes, n: int) -> np.ndarray:
    """Wire rows ``(n, 14)`` float32 as float64 rows ``[x (4), P row-major (16)]``, shape (n, 20)."""
    return np.frombuffer(xp, _F4).reshape(n, 14).take(_ROW_FROM_WIRE, axis=1).astype(np.float64)


def _rows_valid(rows: np.ndarray) -> str | None:
    """Why track rows ``(n, 20)`` (n >= 1) are refused, or None: a value not finite, or a
    covariance not positive definite with a margin (LAPACK's Cholesky decides, run only on the
    rows :func:`_surely_cholesky` cannot vouch for; the tests' reference runs it on all)."""
    # float32 values: as in _grid; every wire value is in a row
    if not math.isfinite(np.add.reduce(rows, None)):
        return "trk.xp: contains NaN or inf"
    if len(rows) < _SURE_ROWS:
        return _cholesky_refusal(rows)
    doubtful = np.flatnonzero(~_surely_cholesky(rows))
    return None if doubtful.size == 0 else _cholesky_refusal(rows[doubtful])


# the upper triangle of P in a row [x (4), P row-major (16)]: P00 P01 P02 P03 P11 P12 P13 P22 P23 P33
_UPPER_COLUMNS = 4 + np.array([0, 1, 2, 3, 5, 6, 7, 10, 11, 15])
_SURE_DET = 1e-8  # det of the unit-diagonal scaling, above which the Cholesky surely succeeds
_SURE_ROWS = 128  # fewer rows: LAPACK on all is cheaper than the ~40 array operations of the test


def _surely_cholesky(rows: np.ndarray) -> np.ndarray:
    """Whether LAPACK's Cholesky of each row's ``P - 1e-9 (tr P / 4) I`` surely succeeds, shape
    (n,) bool (False: not known; rows finite). Sufficient, never necessary, so decisions stay
    LAPACK's: an LDL^T in floating point with pivots d_k > 0 is the exact one of A + E, |E| <=
    ~6 eps |L| D |L^T| (Higham, Accuracy and Stability, ch. 10), so H = diag(A)^-1/2 A
    diag(A)^-1/2 has lambda_min >= prod(d_k / a_kk) / 4.1^3 - 3e-15 >= 1.5e-10 when that product
    is >= 1e-8, far above 4 gamma_5 / (1 - 4 gamma_5) ~ 2.3e-15, past which Cholesky in floating
    point succeeds in any order of summation (Demmel's theorem, Higham Thm 10.7)."""
    a00, a01, a02, a03, a11, a12, a13, a22, a23, a33 = rows.T[_UPPER_COLUMNS]
    margin = (_PD_MARGIN / 4.0) * (a00 + a11 + a22 + a33)
    a00, a11, a22, a33 = a00 - margin, a11 - margin, a22 - margin, a33 - margin
    with np.errstate(all="ignore"):  # a zero pivot gives inf or NaN: not sure
        # LDL^T, column by column: l_ij = b_ij / d_j, b_ij = a_ij - sum_k<j l_ik b_jk, d_j = b_jj
        l10, l20, l30 = a01 / a00, a02 / a00, a03 / a00
        d1 = a11 - l10 * a01
        b12, b13 = a12 - l10 * a02, a13 - l10 * a03
        l21, l31 = b12 / d1, b13 / d1
        d2 = a22 - l20 * a02 - l21 * b12
        b23 = a23 - l20 * a03 - l21 * b13
        d3 = a33 - l30 * a03 - l31 * b13 - (b23 / d2) * b23
        # pivot d_k over diagonal a_kk (both > 0) for k = 0..3, multiplied: det of the scaling
        sure = (d1 / a11) * (d2 / a22) * (d3 / a33) >= _SURE_DET
        sure &= (a00 > 0.0) & (a11 > 0.0) & (a22 > 0.0) & (a33 > 0.0)
        sure &= (d1 > 0.0) & (d2 > 0.0) & (d3 > 0.0)
    return sure


def _cholesky_refusal(rows: np.ndarray) -> str | None:
    """Why finite track rows ``(n, 20)`` are refused by LAPACK's Cholesky of their margined
    covariances, or None (per row: a row's decision does not depend on the others')."""
    cov = rows[:, 4:].reshape(-1, 4, 4)
    # PD with a margin: a Cholesky of P - 1e-9 (tr P / 4) I, so that a matrix at the edge of
    # singular (which passes a plain Cholesky, then shows an eigenvalue <= 0 to whoever
    # inverts it: seen with mutated payloads) is refused; cheaper than eigenvalues
    margin = _PD_MARGIN * np.trace(cov, axis1=1, axis2=2) / 4.0
    try:
        np.linalg.cholesky(cov - margin[:, None, None] * _EYE4)
    except np.linalg.LinAlgError:
        return "trk.xp: a covariance is not positive definite"
    return None


def _track_shape(t: _TracksW) -> str | None:
    """Why wire tracks are refused for their lengths or ids (the checks before any value), or None."""
    n = len(t.ids)
    if len(t.age) != n or len(t.since) != n:
        return f"trk: {n} ids but {len(t.age)} ages and {len(t.since)} since"
    if len(t.xp) != 56 * n:
        return f"trk.xp: {len(t.xp)} bytes for {n} tracks of 14 float32"
    if n > 1 and len(set(t.ids)) != n:
        return f"trk.ids: duplicate target id ({t.ids!r})"
    return None


def _table(columns: np.ndarray, rows: np.ndarray) -> TrackTable:
    """The table of int64 columns ``(3, n)`` (ids, steps, last detection steps) and float64
    rows ``(n, 20)``, both its own: states and covariances are views of the rows."""
    return _Table(columns[0], columns[1], columns[2], rows[:, :4], rows[:, 4:].reshape(-1, 4, 4))


def _duplicate_keys(det: list[_DetectionW]) -> str | None:
    """Why detections are refused (two of one key), or None: keys unique, target ids among the
    identified, indices among the others (``Detection.key``), so that every detection of a
    message is applied once."""
    if len(det) < 2:
        return None
    keys = [d.target_id if d.target_id >= 0 else -1 - d.index for d in det]
    if len(set(keys)) != len(keys):
        return (f"det: two detections of one target id or, without identity, one index "
                f"({[(d.target_id, d.index) for d in det]!r})")
    return None


def _proximity_refusal(w: _SenseW) -> str | None:
    """Why a Sense's proximity reports are refused (ids not sorted and unique, the agent's
    own, a step after the message's), or None."""
    if not w.prox:
        return None
    ids = [r.vehicle for r in w.prox]
    why = _unsorted(ids, "prox")
    if why is not None:
        return why
    if w.agent in ids:
        return f"prox: a report of the Sense's own agent {w.agent!r}"
    if any(r.step > w.step for r in w.prox):
        return f"prox: a report of a step after the message's ({w.step})"
    return None


def _check_sense(w: _SenseW) -> None:
    _sorted_ids(w.roster, "roster")
    why = _duplicate_keys(w.det) or _proximity_refusal(w)
    if why is not None:
        raise DecodeError(why)


def _share_refusal(w: _ShareW) -> str | None:
    """Why a share is refused for anything but its values (track steps, track rows, the
    summary), or None."""
    why = _share_head_refusal(w)
    return why if why is not None else _track_shape(w.trk)


def _share_head_refusal(w: _ShareW) -> str | None:
    """:func:`_share_refusal` but for the tracks (:func:`_track_shape`)."""
    step = w.step
    if w.mstep > step:
        return f"mstep: map step {w.mstep} after the message's step {step}"
    xfp = w.xfp
    if xfp:
        if len({(f.step, f.sender) for f in xfp}) != len(xfp):
            return "xfp: two footprints of one (step, sender)"
        for f in xfp:
            if not step - HELD_WINDOW_STEPS <= f.step < step:
                return (f"xfp: a footprint of step {f.step} in a share of step {step} (the window is "
                        f"the {HELD_WINDOW_STEPS} steps before it)")
    held = w.held
    why = _unsorted([h.sender for h in held], "held") if len(held) > 1 else None
    return why if why is not None else _duplicate_keys(w.det)


def _check_share(w: _ShareW) -> tuple:
    why = _share_refusal(w)
    if why is not None:
        raise DecodeError(why)
    t = w.trk
    columns = np.array((t.ids, t.age, t.since), dtype=np.int64) if t.ids else _NO_COLUMNS
    values = _share_values([w], [len(t.ids)], columns)[0]
    if isinstance(values, str):
        raise DecodeError(values)
    return values


_NO_COLUMNS = np.empty((3, 0), np.int64)  # of a share without tracks (read, never written)
_SUMMARY_DTYPES = ("f2", "f4")


def _share_values(shares: list, counts: list, columns: np.ndarray, skip: frozenset | set = frozenset()) -> list:
    """The values of wire shares that passed :func:`_share_refusal` (but for the positions in
    ``skip``), checked over all of them at once (:func:`decode` checks one, :func:`decode_many`
    a step's): per share its ``(tracks, summary)`` for :func:`_share_of`, or why it is refused,
    the first of: a track or last detection step < 0, track rows not finite or a covariance not
    positive definite, a summary of another dtype or size, or not finite; None for those in ``skip``.

    ``counts``: the number of tracks of each share; ``columns``: int64 ``(3, sum(counts))``,
    the shares' ids, ages and since one after the other (overwritten; the table's own when one
    share has tracks). A table's states and covariances are views of one ``(n, 20)`` float64
    array of rows ``[x (4), P (16)]`` of its own, its ids, steps and last detection steps rows
    of one ``(3, n)`` int64 array (no object per track)."""
    out: list = [None] * len(shares)  # why each share is refused, until its values replace None
    with_tracks = [j for j, n in enumerate(counts) if n]
    start = [0, *accumulate([counts[j] for j in with_tracks])]
    rows = None
    if with_tracks:
        steps = shares[with_tracks[0]].step if len(with_tracks) == 1 else np.repeat(
            np.array([shares[j].step for j in with_tracks], dtype=np.int64), np.diff(start))
        # track step = header step - age, last detection step = track step - since (all < 2**62)
        np.subtract(steps, columns[1], out=columns[1])
        np.subtract(columns[1], columns[2], out=columns[2])
        if np.minimum.reduce(columns[2]) < 0:
            for m in set(np.searchsorted(start, np.flatnonzero(columns[2] < 0), side="right").tolist()):
                out[with_tracks[m - 1]] = "trk: a track or last detection step < 0"
        rows = _track_rows(b"".join([shares[j].trk.xp for j in with_tracks]), start[-1])
        for m, why in _refused_rows(rows, start, 0, len(with_tracks)):
            if out[with_tracks[m]] is None:
                out[with_tracks[m]] = why
    summaries = {}  # of the shares not refused so far (nor skipped)
    for j, w in enumerate(shares):
        if out[j] is None and j not in skip:
            why = _grid_refusal(w.summary, "summary", _SUMMARY_DTYPES)
            if why is None:
                summaries[j] = _grid_array(w.summary)
            else:
                out[j] = why
    # a float64 sum of float16/32 values cannot overflow: it is finite iff every value is
    if summaries and not math.isfinite(np.add.reduce(
            np.concatenate([a.ravel() for a in summaries.values()]) if len(summaries) > 1
            else next(iter(summaries.values())), None)):
        for j, a in list(summaries.items()):
            if not math.isfinite(np.add.reduce(a, None)):
                out[j] = "summary: contains NaN or inf"
                del summaries[j]
    for m, j in enumerate(with_tracks):
        if j in summaries:
            if len(with_tracks) == 1:
                out[j] = (_table(columns, rows), summaries.pop(j))
            else:
                a, b = start[m], start[m + 1]
                out[j] = (_table(columns[:, a:b].copy(), rows[a:b].copy()), summaries.pop(j))
    for j, summary in summaries.items():  # the accepted shares without tracks
        out[j] = (_empty_table(), summary)
    for j in skip:  # their rows were checked with the others': whatever that found is decode's to say
        out[j] = None
    return out


def _refused_rows(rows: np.ndarray, start: list, lo: int, hi: int) -> list:
    """``(m, why)`` of the shares ``lo <= m < hi`` whose track rows, ``rows[start[m]:start[m + 1]]``,
    :func:`_rows_valid` refuses (bisecting a failing range)."""
    why = _rows_valid(rows[start[lo]:start[hi]])
    if why is None:
        return []
    if hi - lo == 1:
        return [(lo, why)]
    mid = (lo + hi) // 2
    return _refused_rows(rows, start, lo, mid) + _refused_rows(rows, start, mid, hi)


def _check_nothing(w: Any) -> None:
    """Kinds the schema states completely."""


def _check_truth(w: _TruthW, check_ids: Callable[[Any, str], None] | None = None) -> None:
    """The Truth's post-check; ``check_ids`` checks its id lists (default :func:`_sorted_ids`;
    encode passes its check of packed lists)."""
    for what, pairs in (("agents", w.agents), ("targets", w.targets)):
        if len({key for key, _ in pairs}) != len(pairs):
            raise DecodeError(f"{what}: duplicate id")
    for what in ("roster", "silent", "lost"):
        (check_ids or _sorted_ids)(getattr(w, what), what)
    if len({a for a, _ in w.dtruth}) != len(w.dtruth):
        raise DecodeError("dtruth: duplicate agent id")


def _check_fault_change(w: _FaultChangeW) -> None:
    for pattern in w.links:
        try:
            parse_link(pattern)
        except ValueError as e:
            raise DecodeError(f"links: {e}") from None
    try:
        check_params(w.params)
        for pattern, values in w.lp.items():
            parse_link(pattern)
            check_params(values)
        if w.part is not None:
            Partition(groups=tuple(tuple(g) for g in w.part), from_step=0)
    except ValueError as e:
        raise DecodeError(f"link models: {e}") from None


def _check_map(w: _MapW) -> tuple:
    if w.mstep > w.step:
        raise DecodeError(f"mstep: map step {w.mstep} after the message's step {w.step}")
    knowledge = _grid(w.knowledge, "knowledge", ("f8",))
    if (knowledge < 0.0).any():
        raise DecodeError("knowledge: negative values")
    cost = {}
    for name, g in w.cost.items():
        cost[name] = _grid(g, f"cost[{name!r}]", ("f4",))
        if cost[name].shape != knowledge.shape:
            raise DecodeError(f"cost[{name!r}]: shape {cost[name].shape}, knowledge {knowledge.shape}")
    return knowledge, cost


_CHECKS = {
    "sense": _check_sense, "share": _check_share, "cmd": _check_nothing, "truth": _check_truth,
    "mission_weights": _check_nothing, "fault_change": _check_fault_change, "map": _check_map,
    "detections": _check_nothing,
}


# ---------------------------------------------------------------- wire Structs -> messages

def _builder(cls: type) -> Any:
    """A constructor of the frozen dataclass ``cls`` taking every field positionally.

    The dataclass ``__init__`` sets each field through ``object.__setattr__``, several times
    slower than filling the instance dict at once, which matters for the many small records of
    a Share. Generated from the fields as ``dataclasses`` generates ``__init__``; same result as
    ``cls(*values)``. ``cls`` itself when it has a ``__post_init__`` or slots.
    """
    if hasattr(cls, "__post_init__") or hasattr(cls, "__slots__"):
        return cls
    names = [f.name for f in dataclasses.fields(cls)]
    args = ", ".join(names)
    fields = ", ".join(f"{n!r}: {n}" for n in names)
    namespace = {"new": object.__new__, "setattr_": object.__setattr__, "cls": cls}
    exec(f"def build({args}):\n    obj = new(cls)\n    setattr_(obj, '__dict__', {{{fields}}})\n"
         f"    return obj\n", namespace)
    return namespace["build"]


_Header, _Footprint, _Detection, _Table, _Stats = map(
    _builder, (Header, Footprint, Detection, TrackTable, LinkStats))
_Sense, _Share, _Cmd = map(_builder, (Sense, Share, Cmd))


def _header(w: _MessageW) -> Header:
    return _Header(w.sender, w.step, w.t_s, SCHEMA_VERSION)


def _footprint(f: _FootprintW, sender: str, step: int) -> Footprint:
    return _Footprint(sender, step, (f.cx, f.cy), (f.hx, f.hy), f.sigma_disc_m, f.sigma_lens)


def _detections(det: list[_DetectionW], sender: str, step: int) -> tuple[Detection, ...]:
    return tuple([_Detection(sender, step, d.target_id, (d.x, d.y), d.variance_m2, d.index) for d in det])


def _stats(s: _StatsW) -> LinkStats:
    return _Stats(s.delivered, s.dropped, s.malformed, s.late)


def _sense_of(w: _SenseW, _: None) -> Sense:
    return _Sense(_header(w), w.agent, np.array(w.state), _footprint(w.fp, w.agent, w.step),
                  _detections(w.det, w.agent, w.step), tuple(w.roster), w.final,
                  tuple([ProximityReport(r.vehicle, r.step, (r.x, r.y), (r.vx, r.vy)) for r in w.prox]))


def _share_of(w: _ShareW, parts: tuple) -> Share:
    tracks, summary = parts
    sender, step, f, s = w.sender, w.step, w.fp, w.stats
    # the helpers above inlined, and nothing built for empty parts: one call per peer and step
    return _Share(_Header(sender, step, w.t_s, SCHEMA_VERSION), w.region, np.array(w.state), np.array(w.wp),
                  _Footprint(sender, step, (f.cx, f.cy), (f.hx, f.hy), f.sigma_disc_m, f.sigma_lens),
                  _detections(w.det, sender, step) if w.det else (), tracks, w.mstep, w.digest.hex(), summary,
                  w.ma, _Stats(s.delivered, s.dropped, s.malformed, s.late), np.array(w.u),
                  tuple([_footprint(x.fp, x.sender, x.step) for x in w.xfp]) if w.xfp else (),
                  tuple([(h.sender, h.mask) for h in w.held]) if w.held else (), tuple(w.nis))


def _cmd_of(w: _CmdW, _: None) -> Cmd:
    return _Cmd(_header(w), np.array(w.u), np.array(w.wp), None if w.un is None else np.array(w.un), w.safe)


def _truth_of(w: _TruthW, _: None) -> Truth:
    return Truth(header=_header(w), agent_states={a: np.array(x) for a, x in w.agents},
                 target_states={t: np.array(x) for t, x in w.targets},
                 footprints=tuple(_footprint(f, a, w.step) for a, f in w.fps),
                 roster=tuple(w.roster), silent=tuple(w.silent), lost=tuple(w.lost),
                 detection_truth={a: tuple(ids) for a, ids in w.dtruth})


def _report_of(w: _DetectionReportW, _: None) -> DetectionReport:
    m = len(w.det)
    return DetectionReport(header=_header(w), frame=w.frame,
                           positions_m=np.array([(d.x, d.y) for d in w.det], dtype=np.float64).reshape(m, 2),
                           variances_m2=np.array([d.variance_m2 for d in w.det], dtype=np.float64).reshape(m),
                           target_ids=np.array([d.target_id for d in w.det], dtype=np.int64).reshape(m))


def _weights_of(w: _MissionWeightsW, _: None) -> MissionWeights:
    return MissionWeights(header=_header(w), weights=dict(w.weights))


def _fault_change_of(w: _FaultChangeW, _: None) -> FaultChange:
    return FaultChange(header=_header(w), loss=w.loss, links=dict(w.links), params=check_params(w.params),
                       link_params={p: check_params(v) for p, v in w.lp.items()},
                       partition=None if w.part is None else tuple(tuple(g) for g in w.part))


def _map_of(w: _MapW, parts: tuple) -> MapSnapshot:
    knowledge, cost = parts
    return MapSnapshot(header=_header(w), region=w.region, map_step=w.mstep, digest=w.digest.hex(),
                       knowledge=knowledge, cost_terms=cost, waypoint_m=np.array(w.wp),
                       link_stats={a: _stats(s) for a, s in w.stats.items()})


_BUILD = {
    "sense": _sense_of, "share": _share_of, "cmd": _cmd_of, "truth": _truth_of,
    "mission_weights": _weights_of, "fault_change": _fault_change_of, "map": _map_of,
    "detections": _report_of,
}


# ---------------------------------------------------------------- messages -> wire Structs

def _vec(a: Any, n: int, what: str) -> list:
    v = np.asarray(a, dtype=np.float64)
    if v.size != n:
        raise EncodeError(f"{what}: shape {v.shape}, expected ({n},)")
    return v.reshape(n).tolist()


def _grid_w(a: Any, dtype: str, what: str) -> _GridW:
    return _grid_parts(a, dtype, what)[0]


def _grid_parts(a: Any, dtype: str, what: str) -> tuple[_GridW, np.ndarray]:
    """The wire grid of ``a`` and the ``(rows, cols)`` array of ``dtype`` it carries."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2:
        raise EncodeError(f"{what}: expected a 2-d array, got shape {arr.shape}")
    sent = arr.astype(_DTYPES[dtype])
    return _GridW(dtype, arr.shape[0], arr.shape[1], sent.tobytes()), sent


def _summary_parts(a: Any) -> tuple[_GridW, np.ndarray]:
    """float16 when every value fits (so they are finite too), else float32."""
    arr = np.asarray(a, dtype=np.float64)
    fits = bool((np.abs(arr) <= _F16_MAX).all())
    return _grid_parts(arr, "f2" if fits else "f4", "map_summary")


def _digest_w(digest: Any, what: str) -> bytes:
    if not isinstance(digest, str) or _LOWER_HEX.fullmatch(digest) is None:
        raise EncodeError(f"{what}: {digest!r} is not a lowercase hex digest of 1-64 bytes")
    return bytes.fromhex(digest)


def _footprint_w(fp: Footprint, sender: str, step: int, what: str) -> _FootprintW:
    if fp.sender != sender or fp.step != step:
        raise EncodeError(f"{what}: footprint of {fp.sender!r} at step {fp.step}, but the message "
                          f"carries those of {sender!r} at step {step}")
    (cx, cy), (hx, hy) = fp.center_m, fp.half_width_m
    return _FootprintW(cx, cy, hx, hy, fp.sigma_disc_m, fp.sigma_lens)


def _detections_w(det: tuple[Detection, ...], sender: str, step: int) -> list[_DetectionW]:
    out = []
    for d in det:
        if d.sender != sender or d.step != step:
            raise EncodeError(f"detections: a detection of {d.sender!r} at step {d.step}, but the "
                              f"message carries those of {sender!r} at step {step}")
        x, y = d.position_m
        out.append(_DetectionW(d.target_id, x, y, d.variance_m2, d.index))
    return out


def _stats_w(s: LinkStats) -> _StatsW:
    return _StatsW(s.delivered, s.dropped, s.malformed, s.late)


def _tracks_parts(table: TrackTable, step: int) -> tuple[_TracksW, np.ndarray]:
    """The wire tracks and the ``(n, 14)`` float32 rows they carry."""
    if not isinstance(table, TrackTable):
        raise EncodeError(f"tracks: a {type(table).__name__}, not a TrackTable (TrackTable.of(estimates))")
    ids = np.asarray(table.target_ids)
    steps = np.asarray(table.steps)
    lasts = np.asarray(table.last_detection_steps)
    n = len(ids)
    if steps.shape != (n,) or lasts.shape != (n,):
        raise EncodeError(f"tracks: {ids.shape} target ids, {steps.shape} steps and {lasts.shape} last "
                          f"detection steps, expected ({n},) each")
    x = np.asarray(table.states, dtype=np.float64).reshape(n, 4)
    cov = np.asarray(table.covariances, dtype=np.float64).reshape(n, 4, 4)
    # P_sym = (P + P^T) / 2, sent as its upper triangle
    upper = 0.5 * (cov[:, _TRIU[0], _TRIU[1]] + cov[:, _TRIU[1], _TRIU[0]])
    xp = np.concatenate([x, upper], axis=1).astype(_F4)
    # non-integer ids or steps stay what they are and fail the receiver's schema
    return _TracksW(ids.tolist(), (step - steps).tolist(), (steps - lasts).tolist(), xp.tobytes()), xp


def _sense_w(m: Sense) -> _SenseW:
    h = m.header
    return _SenseW(h.version, h.sender, h.step, h.t_s, m.agent, _vec(m.state, 4, "state"),
                   _footprint_w(m.footprint, m.agent, h.step, "footprint"),
                   _detections_w(m.detections, m.agent, h.step), list(m.roster), m.final,
                   [_ProximityW(r.vehicle, r.step, *r.position_m, *r.velocity_mps) for r in m.proximity])


def _share_w(m: Share) -> _ShareW:
    return _share_parts(m)[0]


def _share_parts(m: Share) -> tuple[_ShareW, tuple[np.ndarray, np.ndarray]]:
    """The wire share and the arrays it carries: track rows ``(n, 14)`` float32 and the summary
    (float16 or float32), for encode to check without unpacking them again."""
    h = m.header
    tracks, rows = _tracks_parts(m.tracks, h.step)
    summary, sent_summary = _summary_parts(m.map_summary)
    w = _ShareW(h.version, h.sender, h.step, h.t_s, m.region, _vec(m.state, 4, "state"),
                _vec(m.waypoint_m, 2, "waypoint_m"),
                _footprint_w(m.footprint, h.sender, h.step, "footprint"),
                _detections_w(m.detections, h.sender, h.step), tracks,
                m.map_step, _digest_w(m.map_digest, "map_digest"), summary,
                m.mission_achievement, _stats_w(m.stats), _vec(m.u_mps2, 2, "u_mps2"),
                [_LateFootprintW(f.sender, f.step, _footprint_w(f, f.sender, f.step, "extra_footprints"))
                 for f in m.extra_footprints],
                [_HeldW(sender, int(mask)) for sender, mask in m.held], [float(v) for v in m.nis])
    return w, (rows, sent_summary)


def _cmd_w(m: Cmd) -> _CmdW:
    h = m.header
    nominal = None if m.u_nominal_mps2 is None else _vec(m.u_nominal_mps2, 2, "u_nominal_mps2")
    return _CmdW(h.version, h.sender, h.step, h.t_s, _vec(m.u_mps2, 2, "u_mps2"),
                 _vec(m.waypoint_m, 2, "waypoint_m"), nominal, int(m.safety))


def _truth_w(m: Truth) -> _TruthW:
    h = m.header
    return _TruthW(h.version, h.sender, h.step, h.t_s,
                   [(a, _vec(x, 4, f"agent_states[{a!r}]")) for a, x in m.agent_states.items()],
                   [(t, _vec(x, 4, f"target_states[{t!r}]")) for t, x in m.target_states.items()],
                   [(fp.sender, _footprint_w(fp, fp.sender, h.step, "footprints")) for fp in m.footprints],
                   list(m.roster), list(m.silent), list(m.lost),
                   [(a, [int(t) for t in ids]) for a, ids in m.detection_truth.items()])


def _report_w(m: DetectionReport) -> _DetectionReportW:
    h = m.header
    ids = np.asarray(m.target_ids)
    if ids.dtype.kind not in "iu":
        raise EncodeError(f"target_ids: dtype {ids.dtype}, expected integers")
    m_ = ids.size
    pos = np.asarray(m.positions_m, dtype=np.float64)
    var = np.asarray(m.variances_m2, dtype=np.float64)
    if pos.shape != (m_, 2) or var.shape != (m_,) or ids.shape != (m_,):
        raise EncodeError(f"positions_m {pos.shape}, variances_m2 {var.shape}, target_ids {ids.shape}: "
                          f"expected (m, 2), (m,), (m,)")
    return _DetectionReportW(h.version, h.sender, h.step, h.t_s, m.frame,
                             [_ReportDetectionW(x, y, v, t) for (x, y), v, t in
                              zip(pos.tolist(), var.tolist(), ids.tolist())])


def _weights_w(m: MissionWeights) -> _MissionWeightsW:
    h = m.header
    return _MissionWeightsW(h.version, h.sender, h.step, h.t_s, dict(m.weights))


def _fault_change_w(m: FaultChange) -> _FaultChangeW:
    h = m.header
    return _FaultChangeW(h.version, h.sender, h.step, h.t_s, m.loss, dict(m.links), dict(m.params),
                         {p: dict(v) for p, v in m.link_params.items()},
                         None if m.partition is None else [list(g) for g in m.partition])


def _map_w(m: MapSnapshot) -> _MapW:
    h = m.header
    return _MapW(h.version, h.sender, h.step, h.t_s, m.region, m.map_step, _digest_w(m.digest, "digest"),
                 _grid_w(m.knowledge, "f8", "knowledge"),
                 {k: _grid_w(v, "f4", f"cost_terms[{k!r}]") for k, v in m.cost_terms.items()},
                 _vec(m.waypoint_m, 2, "waypoint_m"), {k: _stats_w(v) for k, v in m.link_stats.items()})


_TO_WIRE = {
    "sense": _sense_w, "share": _share_w, "cmd": _cmd_w, "truth": _truth_w,
    "mission_weights": _weights_w, "fault_change": _fault_change_w, "map": _map_w,
    "detections": _report_w,
}


# ---------------------------------------------------------------- encode-time checks

# The wire Structs with their id lists left packed (msgspec.Raw), so that encode checks an id
# list it has checked before (the roster the world sends to every agent, each step) by a lookup
# of its bytes: the schema and post-check of a field are a function of its bytes alone.
class _SenseSentW(_SenseW, tag="sense"):
    roster: msgspec.Raw


class _TruthSentW(_TruthW, tag="truth"):
    roster: msgspec.Raw
    silent: msgspec.Raw
    lost: msgspec.Raw


_SENSE_SENT = msgspec.msgpack.Decoder(_SenseSentW)
_TRUTH_SENT = msgspec.msgpack.Decoder(_TruthSentW)
_ID_LIST = msgspec.msgpack.Decoder(list[Id])
_ID_LISTS_CAP = 64
_id_lists_seen: dict[bytes, None] = {}  # packed id lists found valid (cleared when full)


def _sent_ids(raw: msgspec.Raw, what: str) -> None:
    """Check a packed id list as a receiver does (``list[Id]``, then sorted and unique)."""
    key = bytes(raw)
    if key in _id_lists_seen:
        return
    try:
        ids = _ID_LIST.decode(key)
    except msgspec.DecodeError as e:
        raise DecodeError(f"{what}: {e}") from None
    _sorted_ids(ids, what)
    if len(_id_lists_seen) >= _ID_LISTS_CAP:
        _id_lists_seen.clear()
    _id_lists_seen[key] = None


def _sent_sense(payload: bytes, _: None) -> None:
    w = _SENSE_SENT.decode(payload)
    _sent_ids(w.roster, "roster")
    why = _duplicate_keys(w.det) or _proximity_refusal(w)
    if why is not None:
        raise DecodeError(why)


def _sent_share(payload: bytes, parts: tuple[np.ndarray, np.ndarray]) -> None:
    """:func:`_check_share` of a payload :func:`_share_parts` made, on the arrays it packed
    (``parts``: the same values decode unpacks), without building the table: the same decisions."""
    w = _DECODER.decode(payload)
    why = _share_refusal(w)
    rows, summary = parts
    t = w.trk
    if why is None and t.ids:
        step = w.step
        # the last detection step, header step - age - since, of every track >= 0 (as _tracks)
        if any(step - a - d < 0 for a, d in zip(t.age, t.since)):
            why = "trk: a track or last detection step < 0"
        else:
            # _track_rows of the bytes of these float32 rows
            why = _rows_valid(rows.take(_ROW_FROM_WIRE, axis=1).astype(np.float64))
    # the summary's dtype and size are _summary_parts' own; its values finite as in _grid
    if why is None and not np.isfinite(summary).all():
        why = "summary: contains NaN or inf"
    if why is not None:
        raise DecodeError(why)


def _sent_truth(payload: bytes, _: None) -> None:
    _check_truth(_TRUTH_SENT.decode(payload), _sent_ids)


def _sent_by_decoding(kind: str) -> Any:
    """The check of a kind whose post-check costs little next to its schema: decode's own."""
    check = _CHECKS[kind]
    return lambda payload, _: check(_DECODER.decode(payload))


# per kind, what encode runs on a packed payload: raises DecodeError or msgspec.DecodeError
# exactly when decode would refuse it
_SENT_CHECKS = {kind: _sent_by_decoding(kind) for kind in _WIRE}
_SENT_CHECKS.update(sense=_sent_sense, share=_sent_share, truth=_sent_truth)
_SENT_PARTS = {"share": _share_parts}


# ---------------------------------------------------------------- encode / decode

def encode(msg: Any) -> bytes:
    """The payload of one message (a dataclass of ``common.messages``).

    Raises EncodeError (a ValueError) naming the field when a receiver would reject the
    payload: the receiver's schema runs on the packed bytes, then the kind's post-check
    (:data:`_SENT_CHECKS`: what :data:`_CHECKS` decides, without building the message).
    """
    kind = kind_of(msg)
    payload, parts = _packed(kind, msg, _SENT_PARTS.get(kind))
    try:
        _SENT_CHECKS[kind](payload, parts)
    except (DecodeError, msgspec.DecodeError) as e:
        raise EncodeError(f"cannot encode {kind}: a receiver would reject it: {e}") from None
    return payload


def pack_unchecked(msg: Any) -> bytes:
    """The payload of ``msg`` packed within its kind's cap, without the receiver's checks that
    :func:`encode` runs before it returns: for tools and tests that build a payload a receiver
    may refuse (and for checking :func:`encode`'s decisions against the receiver's own)."""
    return _packed(kind_of(msg), msg)[0]


def _packed(kind: str, msg: Any, to_parts: Any = None) -> tuple[bytes, Any]:
    """The packed wire Struct of ``msg`` of ``kind``, within its kind's cap (not yet checked),
    and what ``to_parts`` (a function of the message: the wire Struct and arrays it carries)
    gives besides the Struct (None without it)."""
    if not isinstance(msg.header, Header):
        raise EncodeError(f"cannot encode {kind}: header is a {type(msg.header).__name__}, not a Header")
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow to float32/16 is caught below
            if to_parts is None:
                wire, parts = _TO_WIRE[kind](msg), None
            else:
                wire, parts = to_parts(msg)
            payload = _ENCODER.encode(wire)
    except EncodeError as e:
        raise EncodeError(f"cannot encode {kind}: {e}") from None
    except Exception as e:  # noqa: BLE001 - conversions of whatever the fields hold
        raise EncodeError(f"cannot encode {kind}: {type(e).__name__}: {e}") from None
    if len(payload) > SIZE_CAPS[kind]:
        raise EncodeError(f"cannot encode {kind}: {len(payload)} bytes exceed its cap of "
                          f"{SIZE_CAPS[kind]} bytes")
    return payload, parts


def decode(payload: bytes, expected_kind: str | None = None) -> Any:
    """The message in ``payload``; raises :class:`DecodeError` (only) when it is not valid.

    ``expected_kind`` (one of :data:`KINDS`) also rejects valid messages of another kind and
    applies that kind's size cap before unpacking.
    """
    try:
        if expected_kind is None:
            cap = MAX_PAYLOAD
        elif isinstance(expected_kind, str) and expected_kind in SIZE_CAPS:
            cap = SIZE_CAPS[expected_kind]
        else:
            raise DecodeError(f"expected_kind {expected_kind!r} is not one of {sorted(KINDS)}")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise DecodeError(f"payload is a {type(payload).__name__}, not bytes")
        size = len(payload)
        if size > cap:
            raise DecodeError(f"payload of {size} bytes exceeds the cap of {cap}")
        return _message_of(_DECODER.decode(payload), size, expected_kind)
    except DecodeError:
        raise
    except Exception as e:  # noqa: BLE001 - the contract: nothing but DecodeError escapes
        raise _decode_error(e) from None


def _message_of(w: _MessageW, size: int, expected_kind: str | None) -> Any:
    """The message of an unpacked payload of ``size`` bytes (decode after the unpacking)."""
    kind = _KIND_OF_WIRE[type(w)]
    if expected_kind is not None and kind != expected_kind:
        raise DecodeError(f"kind {kind!r}, expected {expected_kind!r}")
    if size > SIZE_CAPS[kind]:
        raise DecodeError(f"{kind} payload of {size} bytes exceeds its cap of {SIZE_CAPS[kind]}")
    return _BUILD[kind](w, _CHECKS[kind](w))


def _decode_error(e: Exception) -> DecodeError:
    """What :func:`decode` raises for an exception ``e`` of its unpacking or checks."""
    if isinstance(e, DecodeError):
        return e
    if isinstance(e, msgspec.DecodeError):  # and its ValidationError
        return DecodeError(f"invalid payload: {e}")
    return DecodeError(f"invalid payload: {type(e).__name__}: {e}")


def _decoded(payload: Any, expected_kind: str | None) -> Any:
    """``decode(payload, expected_kind)``, or the DecodeError it raises."""
    try:
        return decode(payload, expected_kind)
    except DecodeError as e:
        return e


def decode_many(payloads: Sequence[bytes], expected_kind: str | None = None) -> list:
    """For each payload, what :func:`decode` gives: the message, or the DecodeError it raises
    (returned, not raised; nothing else escapes).

    The same messages and errors as ``[decode(p, expected_kind) for p in payloads]``, but the
    Shares' track columns and value checks (:func:`_share_values`, decode's own: finite track
    rows and summaries, positive definite covariances, track steps >= 0) run once over the
    whole batch, one array of every track, and their unique ids on the packed columns. A Share
    that fails any other check takes :func:`decode`'s path, alone; a batch whose rows fail is
    bisected to find whose: one malformed payload changes nothing for the others. A Share's
    table owns its arrays as with :func:`decode` (copied out of the batch's).
    """
    if not (expected_kind is None or (isinstance(expected_kind, str) and expected_kind == "share")):
        return [_decoded(p, expected_kind) for p in payloads]
    out: list = [None] * len(payloads)
    cap = SIZE_CAPS["share"]
    packed = []  # (index, wire share, ids, ages, since: the packed bytes of lists of fixints)
    listed = []  # (index, wire share): shares with larger ints in their track columns
    for i, payload in enumerate(payloads):
        # a Share within its cap that passes every check but those of its values and its ids'
        # uniqueness is batched; anything else goes decode's way (which also says why)
        w = None
        if isinstance(payload, (bytes, bytearray, memoryview)) and len(payload) <= cap:
            try:
                w = _BATCH_DECODER.decode(payload)
            except Exception:  # noqa: BLE001 - decode says why
                pass
        if type(w) is _ShareBatchW and _share_head_refusal(w) is None:
            t = w.trk
            ids, age, since = _fixints(t.ids), _fixints(t.age), _fixints(t.since)
            if ids is not None and age is not None and since is not None:
                n = len(ids)
                if len(age) == n and len(since) == n and len(t.xp) == 56 * n:
                    packed.append((i, w, ids, age, since))
                    continue
            else:
                listed.append(i)
                continue
        out[i] = _decoded(payload, expected_kind)
    if packed:
        # the batch's columns, ids then ages then since: a (3, total) array of the packed bytes;
        # each byte of a list of positive fixints is < 0x80 (one byte >= 0x80: a list of other
        # values, as many bytes as values, which takes the lists' path)
        columns = _packed_columns(packed)
        if columns.size and columns.max() >= 0x80:
            starts = np.cumsum([0] + [len(p[2]) for p in packed])
            other = set(np.searchsorted(starts, np.flatnonzero((columns >= 0x80).any(axis=0)),
                                        side="right").tolist())
            listed += [p[0] for m, p in enumerate(packed, 1) if m in other]
            packed = [p for m, p in enumerate(packed, 1) if m not in other]
            columns = _packed_columns(packed)
        if packed:
            shares = [p[1] for p in packed]
            counts = [len(p[2]) for p in packed]
            duplicated = _duplicate_ids(columns[0], counts, [p[2] for p in packed])
            _place(out, payloads, expected_kind, [p[0] for p in packed], shares,
                   _share_values(shares, counts, columns.astype(np.int64), duplicated))
    if listed:
        listed.sort()
        indices, shares = [], []
        for i in listed:
            w = None
            try:
                w = _DECODER.decode(payloads[i])
            except Exception:  # noqa: BLE001 - decode says why
                pass
            if type(w) is _ShareW and _track_shape(w.trk) is None:
                indices.append(i)
                shares.append(w)
            else:
                out[i] = _decoded(payloads[i], expected_kind)
        if shares:
            counts = [len(w.trk.ids) for w in shares]
            columns = np.array(([v for w in shares for v in w.trk.ids], [v for w in shares for v in w.trk.age],
                                [v for w in shares for v in w.trk.since]), dtype=np.int64).reshape(3, -1)
            _place(out, payloads, expected_kind, indices, shares, _share_values(shares, counts, columns))
    return out


class _TracksBatchW(_Record):
    """:class:`_TracksW` with its int columns left packed (checked by decode_many)."""

    ids: msgspec.Raw
    age: msgspec.Raw
    since: msgspec.Raw
    xp: bytes


class _ShareBatchW(_ShareW, tag="share"):
    trk: _TracksBatchW


_BATCH_DECODER = msgspec.msgpack.Decoder(Union[tuple(_ShareBatchW if w is _ShareW else w for w in _WIRE.values())])


def _fixints(raw: msgspec.Raw) -> bytes | None:
    """The values of a packed list, as bytes, when it holds as many bytes as values past its
    header (then they are positive fixints 0..127 iff every byte is < 0x80), else None."""
    b = bytes(raw)
    head = b[0]
    if 0x90 <= head <= 0x9F:  # fixarray
        return b[1:] if len(b) - 1 == head - 0x90 else None
    if head == 0xDC:  # array 16
        return b[3:] if len(b) - 3 == b[1] << 8 | b[2] else None
    return None


def _packed_columns(packed: list) -> np.ndarray:
    """The packed ids, ages and since of ``(index, share, ids, age, since)`` rows, one after
    the other per column, as a ``(3, total)`` uint8 array."""
    return np.frombuffer(b"".join([p[k] for k in (2, 3, 4) for p in packed]), np.uint8).reshape(3, -1)


def _duplicate_ids(ids: np.ndarray, counts: list, packed_ids: list) -> set:
    """The positions of the shares (``counts`` tracks each, ids one after the other in
    ``ids``) with a target id twice: only those whose ids are not increasing are looked at."""
    if ids.size < 2:
        return set()
    increasing = np.empty(ids.size, dtype=bool)
    np.greater(ids[1:], ids[:-1], out=increasing[1:])
    starts = np.cumsum([0] + counts)
    increasing[starts[:-1][np.array(counts) > 0]] = True
    if increasing.all():
        return set()
    suspects = set(np.searchsorted(starts, np.flatnonzero(~increasing), side="right").tolist())
    return {m - 1 for m in suspects if len(set(packed_ids[m - 1])) != counts[m - 1]}


def _place(out: list, payloads: Sequence, expected_kind: str | None, indices: list, shares: list,
           values: list) -> None:
    """Fill ``out`` at ``indices`` with the shares of their :func:`_share_values`: the message,
    the DecodeError of its refusal, or decode's own outcome (None: values not checked)."""
    for i, w, v in zip(indices, shares, values):
        if v is None:
            out[i] = _decoded(payloads[i], expected_kind)
        elif isinstance(v, str):
            out[i] = DecodeError(v)
        else:
            out[i] = _share_of(w, v)


class _StepOnly(Struct):
    step: int


_STEP_DECODER = msgspec.msgpack.Decoder(_StepOnly)


def peek_step(payload: bytes) -> int | None:
    """The header step of a payload without validating the rest (for counters in callbacks);
    None when the payload is not a map with an integer ``step`` (never raises)."""
    try:
        if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > MAX_PAYLOAD:
            return None
        return _STEP_DECODER.decode(payload).step
    except Exception:  # noqa: BLE001
        return None


class _SenderOnly(Struct):
    sender: str


_SENDER_DECODER = msgspec.msgpack.Decoder(_SenderOnly)


def peek_sender(payload: bytes) -> str | None:
    """The header sender of a payload without validating the rest (to queue it by sender in a
    callback); None when the payload is not a map with a valid id as ``sender`` (never raises).
    Call it only on payloads within their kind's cap."""
    try:
        if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > MAX_PAYLOAD:
            return None
        sender = _SENDER_DECODER.decode(payload).sender
        return sender if _ID_RE.fullmatch(sender) is not None and len(sender) <= MAX_ID_LEN else None
    except Exception:  # noqa: BLE001
        return None


_ID_RE = re.compile(r"[A-Za-z0-9_.\-]+")


# ---------------------------------------------------------------- small dict payloads

def _json_like(obj: Any, path: str, depth: int = 0) -> None:
    if depth > 32:
        raise ValueError(f"{path}: nested too deeply")
    if obj is None or isinstance(obj, (bool, int, str, bytes)):
        return
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"{path}: not finite ({obj})")
        return
    if isinstance(obj, (list, tuple)):
        for i, x in enumerate(obj):
            _json_like(x, f"{path}[{i}]", depth + 1)
        return
    if isinstance(obj, dict):
        for k, x in obj.items():
            if not isinstance(k, str):
                raise ValueError(f"{path}: key {k!r} is not a string")
            _json_like(x, f"{path}.{k}", depth + 1)
        return
    raise ValueError(f"{path}: {type(obj).__name__} is not JSON-like")


def pack_json_like(obj: Any) -> bytes:
    """msgpack of a small JSON-like value (dict/list/str/int/float/bool/None/bytes, finite floats)."""
    _json_like(obj, "value")
    payload = msgpack.packb(obj, use_bin_type=True)
    if len(payload) > JSON_LIKE_CAP:
        raise ValueError(f"value packs to {len(payload)} bytes, more than {JSON_LIKE_CAP}")
    return payload


def unpack_json_like(payload: bytes) -> Any:
    """Inverse of :func:`pack_json_like` (tuples come back as lists); raises DecodeError only."""
    try:
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise DecodeError(f"payload is a {type(payload).__name__}, not bytes")
        if len(payload) > JSON_LIKE_CAP:
            raise DecodeError(f"payload of {len(payload)} bytes exceeds the cap of {JSON_LIKE_CAP}")
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
        _json_like(obj, "value")
        return obj
    except DecodeError:
        raise
    except Exception as e:  # noqa: BLE001
        raise DecodeError(f"invalid JSON-like payload: {type(e).__name__}: {e}") from None


# ---------------------------------------------------------------- records of a recording file

def pack_record(recv_time_s: float, key: str, payload: bytes) -> bytes:
    """One record of a recording file (:mod:`common.recording`): msgpack ``[recv_time_s, key, payload]``."""
    return msgpack.packb([float(recv_time_s), key, bytes(payload)], use_bin_type=True)


def unpack_stream(file: BinaryIO, max_buffer_size: int) -> Iterator[Any]:
    """The msgpack values of an open binary file, in file order (arrays as lists, strings as
    str, maps with str keys only), none of more than ``max_buffer_size`` bytes.

    Stops at the end and at a truncated last value; raises :class:`DecodeError` for corrupt data.
    """
    unpacker = msgpack.Unpacker(file, raw=False, strict_map_key=True, use_list=True,
                                max_buffer_size=max_buffer_size)
    while True:
        try:
            value = next(unpacker)
        except (StopIteration, msgpack.OutOfData):
            return
        except Exception as e:  # noqa: BLE001
            raise DecodeError(f"{type(e).__name__}: {e}") from None
        yield value
