"""Wire format of every mesh message, and the recording file. The only module importing msgpack.

Message payloads
----------------
A payload is one msgpack map::

    {"v": SCHEMA_VERSION, "kind": "<kind>", "sender": id, "step": int, "t_s": float, ...body}

Kinds: ``sense``, ``share``, ``cmd``, ``truth``, ``mission_weights``, ``fault_change``,
``map`` (MapSnapshot; see :data:`KINDS`). Sub-records are positional arrays to stay small:

- footprint: ``[sender, step, cx, cy, hx, hy, sigma_disc_m, sigma_lens]``
- detection: ``[sender, step, target_id, x, y, variance_m2]``
- link stats: ``[delivered, dropped, malformed, late]``
- fixed-shape vectors (states ``(4,)``, inputs/waypoints ``(2,)``): raw little-endian float64 bytes
- tracks (columnar): ``{"id": [int], "step": [int], "last": [int], "x": bytes, "P": bytes}`` with
  ``step`` = header step - track step, ``last`` = track step - last detection step (small ints),
  ``x`` the ``(n, 4)`` states and ``P`` the 10 upper-triangle values (row-major) of each ``(4, 4)``
  covariance, both little-endian **float32** (a Share with 20 tracks must fit in 2 KiB)
- variable-shape arrays: ``[dtype, rows, cols, bytes]`` with dtype ``"f2"``, ``"f4"`` or ``"f8"``
- map digests: bytes when lowercase hex of even length (decoded back to that hex text), else text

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

Decoding is strict: anything unexpected raises :class:`DecodeError` (and nothing else):
malformed msgpack, trailing bytes, wrong or missing version, unknown or unexpected kind,
missing, extra or wrong-typed fields, wrong array sizes, NaN or inf anywhere, negative
variances, covariances that violate ``|P_ij| <= sqrt(P_ii P_jj)``, oversized payloads
(:data:`SIZE_CAPS`), invalid ids. :func:`encode` runs the same validation and raises
:class:`EncodeError` instead of ever sending what a receiver would reject.

Validation has two paths with one verdict. The *reference* path checks field by field and
names the first problem. The *fast* path handles the per-step kinds (sense, share, cmd,
truth) in their plain form -- exact msgpack types, values in range -- with a few comparisons
per field and one finiteness test per float buffer; it accepts only what the reference
accepts and builds the same message, and hands everything else (all invalid payloads, and
valid oddities such as an integer ``t_s`` or a track whose last detection is after its step)
to the reference. :func:`encode` checks an outgoing Share on the values as they are sent,
the other kinds on their wire objects, the same two ways. Decoded arrays are writable
float64 and own their data, except that a Share's track states and covariances are
(disjoint) views into one array per message.

Recording file
--------------
A stream of msgpack arrays ``[recv_time_s: float, key: str, payload: bytes]``
(:class:`RecordWriter`, :func:`iter_records`); a truncated tail (killed run) is ignored.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import re
import struct
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import msgpack
import numpy as np

from common.faults import parse_link
from common.keys import is_valid_id
from common.messages import (SCHEMA_VERSION, Cmd, Detection, FaultChange, Footprint, Header,
                             LinkStats, MapSnapshot, MissionWeights, Sense, Share, TrackEstimate,
                             Truth)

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
}
MAX_PAYLOAD = max(SIZE_CAPS.values())
JSON_LIKE_CAP = 1 * MIB

_HEADER_FIELDS = ("v", "kind", "sender", "step", "t_s")
_MAX_INT = 2 ** 62
_MAX_DIM = 1 << 20
_DIGEST = re.compile(r"[0-9A-Fa-f]{1,128}")
_LOWER_HEX = re.compile(r"[0-9a-f]{2,128}")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")
_TRIU = np.triu_indices(4)
_F4 = np.dtype("<f4")
_F8 = np.dtype("<f8")
# index maps between a (4, 4) matrix flattened row-major and its 10 upper-triangle values
_UPPER_OF = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(*_TRIU))}
_UPPER_IJ = _TRIU[0] * 4 + _TRIU[1]  # flat index of P_ij of each upper P_ij
_UPPER_JI = _TRIU[1] * 4 + _TRIU[0]  # flat index of P_ji of each upper P_ij
_UPPER_II = np.array([_UPPER_OF[int(i), int(i)] for i in _TRIU[0]])  # P_ii of each upper P_ij
_UPPER_JJ = np.array([_UPPER_OF[int(j), int(j)] for j in _TRIU[1]])  # P_jj of each upper P_ij
# upper index of each P_ij, shape (4, 4) (P symmetric)
_SYM_FROM_UPPER = np.array([[_UPPER_OF[min(i, j), max(i, j)] for j in range(4)] for i in range(4)])
_F16_MAX = float(np.finfo(np.float16).max)
_INT_ONLY = {int}
_DTYPES = {"f2": np.dtype("<f2"), "f4": np.dtype("<f4"), "f8": np.dtype("<f8")}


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


# ---------------------------------------------------------------- encoding: Python -> wire objects

def _plain(v: Any) -> Any:
    """numpy scalars as Python numbers (msgpack packs only the latter)."""
    return v.item() if isinstance(v, np.generic) else v


def _f8(a: Any, n: int) -> bytes:
    return np.asarray(a, dtype=_F8).reshape(n).tobytes()


def _grid_array(a: Any, dtype: str) -> list:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2:
        raise EncodeError(f"expected a 2-d array, got shape {arr.shape}")
    return [dtype, int(arr.shape[0]), int(arr.shape[1]), arr.astype(_DTYPES[dtype], copy=False).tobytes()]


def _summary_dtype(a: Any) -> str:
    arr = np.asarray(a, dtype=np.float64)
    finite = arr[np.isfinite(arr)]
    return "f2" if finite.size == 0 or float(np.max(np.abs(finite))) <= _F16_MAX else "f4"


def _enc_summary(a: Any) -> tuple[list, bool]:
    """The map summary as a grid array (float16 when every value fits, else float32) and
    whether every value fitted float16 (then all are finite too)."""
    arr = np.asarray(a, dtype=np.float64)
    fits = _all(np.abs(arr) <= _F16_MAX)
    return _grid_array(arr, "f2" if fits else _summary_dtype(arr)), fits


def _enc_digest(digest: Any) -> Any:
    """A lowercase even-length hex digest travels as its bytes (half the size), others as text."""
    if isinstance(digest, str) and len(digest) % 2 == 0 and _LOWER_HEX.fullmatch(digest):
        return bytes.fromhex(digest)
    return digest


def _enc_footprint(fp: Footprint) -> list:
    c, hw = fp.center_m, fp.half_width_m
    return [fp.sender, int(fp.step), float(c[0]), float(c[1]), float(hw[0]), float(hw[1]),
            float(fp.sigma_disc_m), float(fp.sigma_lens)]


def _enc_detection(d: Detection) -> list:
    p = d.position_m
    return [d.sender, int(d.step), int(d.target_id), float(p[0]), float(p[1]), float(d.variance_m2)]


def _enc_stats(s: LinkStats) -> list:
    return [int(s.delivered), int(s.dropped), int(s.malformed), int(s.late)]


_TRACK_FIELDS = operator.attrgetter("target_id", "step", "last_detection_step", "state", "covariance")


def _track_arrays(states: tuple, covariances: tuple) -> tuple[np.ndarray, np.ndarray]:
    """States ``(n, 4)`` and covariances ``(n, 4, 4)`` of the tracks, float64.

    Stacks them in one go; anything but plain ``(4,)`` / ``(4, 4)`` arrays goes track by
    track, where each is reshaped (so a ``(4, 1)`` state still encodes, a wrong size fails).
    """
    n = len(states)
    try:
        return (np.array(states, dtype=np.float64).reshape(n, 4),
                np.array(covariances, dtype=np.float64).reshape(n, 4, 4))
    except (TypeError, ValueError):
        pass
    x = np.zeros((n, 4))
    cov = np.zeros((n, 4, 4))
    for i, (s, c) in enumerate(zip(states, covariances)):
        x[i] = np.asarray(s, dtype=np.float64).reshape(4)
        cov[i] = np.asarray(c, dtype=np.float64).reshape(4, 4)
    return x, cov


def _enc_tracks(tracks: tuple[TrackEstimate, ...], step: int) -> tuple[dict, list[int], list[int]]:
    """The columnar wire form of the tracks, their steps and their last detection steps."""
    n = len(tracks)
    ids, steps, lasts, states, covariances = zip(*map(_TRACK_FIELDS, tracks)) if n else ((),) * 5
    ids, steps, lasts = list(ids), list(steps), list(lasts)
    if n and set(map(type, ids + steps + lasts)) != _INT_ONLY:
        ids, steps, lasts = [int(v) for v in ids], [int(v) for v in steps], [int(v) for v in lasts]
    x, cov = _track_arrays(states, covariances)
    flat = cov.reshape(n, 16)
    # P_sym = (P + P^T) / 2, sent as its upper triangle
    upper = 0.5 * (flat.take(_UPPER_IJ, 1) + flat.take(_UPPER_JI, 1))
    # steps as small deltas: header step - track step, track step - last detection step
    wire = {"id": ids, "step": [step - s for s in steps], "last": list(map(operator.sub, steps, lasts)),
            "x": x.astype(_F4).tobytes(), "P": upper.astype(_F4).tobytes()}
    return wire, steps, lasts


def _enc_body(msg: Any) -> dict:
    if isinstance(msg, Sense):
        return {"agent": msg.agent, "state": _f8(msg.state, 4), "fp": _enc_footprint(msg.footprint),
                "det": [_enc_detection(d) for d in msg.detections], "roster": list(msg.roster),
                "final": bool(msg.final)}
    if isinstance(msg, Share):
        return {"region": msg.region, "state": _f8(msg.state, 4), "wp": _f8(msg.waypoint_m, 2),
                "fp": _enc_footprint(msg.footprint), "det": [_enc_detection(d) for d in msg.detections],
                "trk": _enc_tracks(msg.tracks, int(msg.header.step))[0], "mstep": int(msg.map_step),
                "digest": _enc_digest(msg.map_digest), "summary": _enc_summary(msg.map_summary)[0],
                "ma": float(msg.mission_achievement), "stats": _enc_stats(msg.stats)}
    if isinstance(msg, Cmd):
        return {"u": _f8(msg.u_mps2, 2), "wp": _f8(msg.waypoint_m, 2)}
    if isinstance(msg, Truth):
        agents = list(msg.agent_states)
        targets = list(msg.target_states)
        return {"agents": [agents, b"".join(_f8(msg.agent_states[a], 4) for a in agents)],
                "targets": [[int(t) for t in targets],
                            b"".join(_f8(msg.target_states[t], 4) for t in targets)],
                "fps": [_enc_footprint(fp) for fp in msg.footprints], "roster": list(msg.roster),
                "silent": list(msg.silent), "lost": list(msg.lost)}
    if isinstance(msg, MissionWeights):
        return {"weights": {k: float(v) for k, v in msg.weights.items()}}
    if isinstance(msg, FaultChange):
        return {"loss": None if msg.loss is None else float(msg.loss),
                "links": {k: float(v) for k, v in msg.links.items()}}
    if isinstance(msg, MapSnapshot):
        return {"region": msg.region, "mstep": int(msg.map_step), "digest": _enc_digest(msg.digest),
                "knowledge": _grid_array(msg.knowledge, "f8"),
                "cost": {k: _grid_array(v, "f4") for k, v in msg.cost_terms.items()},
                "wp": _f8(msg.waypoint_m, 2),
                "stats": {k: _enc_stats(v) for k, v in msg.link_stats.items()}}
    raise EncodeError(f"cannot encode a {type(msg).__name__}")


def encode(msg: Any) -> bytes:
    """The payload of one message (a dataclass of ``common.messages``).

    Raises EncodeError (a ValueError) naming the field when the message would not decode:
    invalid ids, NaN/inf, wrong shapes, negative variances, too large for its kind.
    """
    kind = kind_of(msg)
    h = msg.header
    if not isinstance(h, Header):
        raise EncodeError(f"cannot encode {kind}: header is a {type(h).__name__}, not a Header")
    try:
        t_s = _plain(h.t_s)
        wire = {"v": _plain(h.version), "kind": kind, "sender": h.sender, "step": _plain(h.step),
                "t_s": float(t_s) if type(t_s) is int else t_s}
        body = _share_body_checked(msg, wire) if kind == "share" else None
        if body is None:
            wire.update(_enc_body(msg))
            # the receiver's checks on exactly these wire objects: the fast ones, else the reference
            if not _fast_valid(wire, kind):
                _check_wire_reference(wire, None, 0)
        else:
            wire.update(body)
        payload = msgpack.packb(wire, use_bin_type=True)
    except EncodeError:
        raise
    except DecodeError as e:
        raise EncodeError(f"cannot encode {kind}: {e.reason}") from None
    except Exception as e:  # noqa: BLE001 - reshape/convert failures of user objects
        raise EncodeError(f"cannot encode {kind}: {type(e).__name__}: {e}") from None
    if len(payload) > SIZE_CAPS[kind]:
        raise EncodeError(f"cannot encode {kind}: {len(payload)} bytes exceed its cap of "
                          f"{SIZE_CAPS[kind]} bytes")
    return payload


# ---------------------------------------------------------------- decoding: wire objects -> Python

def _fields(obj: Any, path: str, required: tuple[str, ...]) -> dict:
    if not isinstance(obj, dict):
        raise DecodeError(f"{path}: expected a map, got {type(obj).__name__}")
    keys = set(obj)
    missing = [k for k in required if k not in keys]
    if missing:
        raise DecodeError(f"{path}: missing field(s) {', '.join(missing)}")
    extra = sorted(str(k) for k in keys - set(required))
    if extra:
        raise DecodeError(f"{path}: unexpected field(s) {', '.join(extra)}")
    return obj


def _int(v: Any, path: str, lo: int = -_MAX_INT, hi: int = _MAX_INT) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise DecodeError(f"{path}: expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise DecodeError(f"{path}: {v} outside [{lo}, {hi}]")
    return v


def _float(v: Any, path: str, nonneg: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DecodeError(f"{path}: expected a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise DecodeError(f"{path}: not finite ({f})")
    if nonneg and f < 0.0:
        raise DecodeError(f"{path}: negative ({f})")
    return f


def _prob(v: Any, path: str) -> float:
    f = _float(v, path, nonneg=True)
    if f > 1.0:
        raise DecodeError(f"{path}: probability {f} > 1")
    return f


def _id(v: Any, path: str) -> str:
    if not is_valid_id(v):
        raise DecodeError(f"{path}: invalid id {v!r}")
    return v


def _list(v: Any, path: str, n: int | None = None) -> list:
    if not isinstance(v, list):
        raise DecodeError(f"{path}: expected an array, got {type(v).__name__}")
    if n is not None and len(v) != n:
        raise DecodeError(f"{path}: expected {n} elements, got {len(v)}")
    return v


def _ids(v: Any, path: str) -> tuple[str, ...]:
    return tuple(_id(x, f"{path}[{i}]") for i, x in enumerate(_list(v, path)))


def _finite(arr: np.ndarray, path: str) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        raise DecodeError(f"{path}: contains NaN or inf")
    return arr


def _raw(v: Any, path: str, dtype: np.dtype, count: int) -> np.ndarray:
    if not isinstance(v, bytes):
        raise DecodeError(f"{path}: expected binary, got {type(v).__name__}")
    if len(v) != count * dtype.itemsize:
        raise DecodeError(f"{path}: {len(v)} bytes, expected {count} x {dtype.itemsize}")
    return _finite(np.frombuffer(v, dtype=dtype).astype(np.float64), path)


def _vec(v: Any, path: str, n: int) -> np.ndarray:
    return _raw(v, path, _DTYPES["f8"], n)


def _grid(v: Any, path: str, dtypes: tuple[str, ...], shape: tuple[int, int] | None = None) -> np.ndarray:
    dt, rows, cols, data = _list(v, path, 4)
    if dt not in dtypes:
        raise DecodeError(f"{path}: dtype {dt!r} not one of {dtypes}")
    rows = _int(rows, f"{path}.rows", 1, _MAX_DIM)
    cols = _int(cols, f"{path}.cols", 1, _MAX_DIM)
    if shape is not None and (rows, cols) != shape:
        raise DecodeError(f"{path}: shape {(rows, cols)}, expected {shape}")
    return _raw(data, path, _DTYPES[dt], rows * cols).reshape(rows, cols)


def _digest(v: Any, path: str) -> str:
    if isinstance(v, bytes) and 1 <= len(v) <= 64:
        return v.hex()
    if not isinstance(v, str) or _DIGEST.fullmatch(v) is None:
        raise DecodeError(f"{path}: expected a hex digest of 1-128 digits, got {v!r}")
    return v


def _name(v: Any, path: str) -> str:
    if not isinstance(v, str) or _NAME.fullmatch(v) is None:
        raise DecodeError(f"{path}: invalid name {v!r}")
    return v


def _dec_footprint(v: Any, path: str) -> Footprint:
    sender, step, cx, cy, hx, hy, sd, sl = _list(v, path, 8)
    return Footprint(sender=_id(sender, f"{path}.sender"), step=_int(step, f"{path}.step", -1),
                     center_m=(_float(cx, f"{path}.center_m"), _float(cy, f"{path}.center_m")),
                     half_width_m=(_float(hx, f"{path}.half_width_m", True),
                                   _float(hy, f"{path}.half_width_m", True)),
                     sigma_disc_m=_float(sd, f"{path}.sigma_disc_m", True),
                     sigma_lens=_float(sl, f"{path}.sigma_lens", True))


def _dec_detection(v: Any, path: str) -> Detection:
    sender, step, tid, x, y, var = _list(v, path, 6)
    return Detection(sender=_id(sender, f"{path}.sender"), step=_int(step, f"{path}.step", -1),
                     target_id=_int(tid, f"{path}.target_id", 0),
                     position_m=(_float(x, f"{path}.position_m"), _float(y, f"{path}.position_m")),
                     variance_m2=_float(var, f"{path}.variance_m2", True))


def _dec_detections(v: Any, path: str) -> tuple[Detection, ...]:
    return tuple(_dec_detection(d, f"{path}[{i}]") for i, d in enumerate(_list(v, path)))


def _dec_stats(v: Any, path: str) -> LinkStats:
    d, dr, m, late = _list(v, path, 4)
    return LinkStats(delivered=_int(d, f"{path}.delivered", 0), dropped=_int(dr, f"{path}.dropped", 0),
                     malformed=_int(m, f"{path}.malformed", 0), late=_int(late, f"{path}.late", 0))


def _dec_tracks(v: Any, path: str, step: int) -> tuple[TrackEstimate, ...]:
    t = _fields(v, path, ("id", "step", "last", "x", "P"))
    ids = [_int(x, f"{path}.id[{i}]", 0) for i, x in enumerate(_list(t["id"], f"{path}.id"))]
    n = len(ids)
    steps = [_int(step - _int(x, f"{path}.step[{i}]"), f"{path}.step[{i}]", -1)
             for i, x in enumerate(_list(t["step"], f"{path}.step", n))]
    last = [_int(steps[i] - _int(x, f"{path}.last[{i}]"), f"{path}.last[{i}]", -1)
            for i, x in enumerate(_list(t["last"], f"{path}.last", n))]
    states = _raw(t["x"], f"{path}.x", _DTYPES["f4"], 4 * n).reshape(n, 4)
    upper = _raw(t["P"], f"{path}.P", _DTYPES["f4"], 10 * n).reshape(n, 10)
    cov = np.zeros((n, 4, 4))
    cov[:, _TRIU[0], _TRIU[1]] = upper
    cov[:, _TRIU[1], _TRIU[0]] = upper
    diag = np.diagonal(cov, axis1=1, axis2=2)
    if np.any(diag < 0.0):
        raise DecodeError(f"{path}.P: negative variance")
    # PSD needs |P_ij| <= sqrt(P_ii P_jj); slack for the float32 rounding
    bound = np.sqrt(diag[:, :, None] * diag[:, None, :]) * (1.0 + 1e-5) + 1e-30
    if np.any(np.abs(cov) > bound):
        raise DecodeError(f"{path}.P: covariance not positive semidefinite (|P_ij| > sqrt(P_ii P_jj))")
    return tuple(TrackEstimate(target_id=ids[i], step=steps[i], state=states[i].copy(),
                               covariance=cov[i].copy(), last_detection_step=last[i]) for i in range(n))


def _dec_body(kind: str, header: Header, w: dict) -> Any:
    if kind == "sense":
        return Sense(header=header, agent=_id(w["agent"], "agent"), state=_vec(w["state"], "state", 4),
                     footprint=_dec_footprint(w["fp"], "footprint"),
                     detections=_dec_detections(w["det"], "detections"), roster=_ids(w["roster"], "roster"),
                     final=_bool(w["final"], "final"))
    if kind == "share":
        return Share(header=header, region=_id(w["region"], "region"), state=_vec(w["state"], "state", 4),
                     waypoint_m=_vec(w["wp"], "waypoint_m", 2),
                     footprint=_dec_footprint(w["fp"], "footprint"),
                     detections=_dec_detections(w["det"], "detections"),
                     tracks=_dec_tracks(w["trk"], "tracks", header.step),
                     map_step=_int(w["mstep"], "map_step", -1), map_digest=_digest(w["digest"], "map_digest"),
                     map_summary=_grid(w["summary"], "map_summary", ("f2", "f4")),
                     mission_achievement=_float(w["ma"], "mission_achievement"),
                     stats=_dec_stats(w["stats"], "stats"))
    if kind == "cmd":
        return Cmd(header=header, u_mps2=_vec(w["u"], "u_mps2", 2), waypoint_m=_vec(w["wp"], "waypoint_m", 2))
    if kind == "truth":
        a_ids, a_x = _list(w["agents"], "agent_states", 2)
        a_ids = _ids(a_ids, "agent_states.ids")
        a_x = _vec(a_x, "agent_states", 4 * len(a_ids)).reshape(-1, 4)
        t_ids, t_x = _list(w["targets"], "target_states", 2)
        t_ids = [_int(t, f"target_states.ids[{i}]", 0)
                 for i, t in enumerate(_list(t_ids, "target_states.ids"))]
        t_x = _vec(t_x, "target_states", 4 * len(t_ids)).reshape(-1, 4)
        if len(set(a_ids)) != len(a_ids) or len(set(t_ids)) != len(t_ids):
            raise DecodeError("truth: duplicate agent or target id")
        return Truth(header=header, agent_states={a: a_x[i].copy() for i, a in enumerate(a_ids)},
                     target_states={t: t_x[i].copy() for i, t in enumerate(t_ids)},
                     footprints=tuple(_dec_footprint(f, f"footprints[{i}]")
                                      for i, f in enumerate(_list(w["fps"], "footprints"))),
                     roster=_ids(w["roster"], "roster"), silent=_ids(w["silent"], "silent"),
                     lost=_ids(w["lost"], "lost"))
    if kind == "mission_weights":
        weights = _map_of(w["weights"], "weights")
        return MissionWeights(header=header, weights={_name(k, "weights key"): _float(v, f"weights[{k}]")
                                                      for k, v in weights.items()})
    if kind == "fault_change":
        links = {}
        for k, v in _map_of(w["links"], "links").items():
            try:
                parse_link(k)
            except ValueError as e:
                raise DecodeError(f"links: {e}") from None
            links[k] = _prob(v, f"links[{k}]")
        loss = None if w["loss"] is None else _prob(w["loss"], "loss")
        return FaultChange(header=header, loss=loss, links=links)
    if kind == "map":
        knowledge = _grid(w["knowledge"], "knowledge", ("f8",))
        cost = {_name(k, "cost_terms key"): _grid(v, f"cost_terms[{k}]", ("f4",), knowledge.shape)
                for k, v in _map_of(w["cost"], "cost_terms").items()}
        return MapSnapshot(header=header, region=_id(w["region"], "region"),
                           map_step=_int(w["mstep"], "map_step", -1),
                           digest=_digest(w["digest"], "digest"), knowledge=knowledge, cost_terms=cost,
                           waypoint_m=_vec(w["wp"], "waypoint_m", 2),
                           link_stats={_id(k, "link_stats key"): _dec_stats(v, f"link_stats[{k}]")
                                       for k, v in _map_of(w["stats"], "link_stats").items()})
    raise DecodeError(f"unknown kind {kind!r}")


def _bool(v: Any, path: str) -> bool:
    if not isinstance(v, bool):
        raise DecodeError(f"{path}: expected a boolean, got {type(v).__name__}")
    return v


def _map_of(v: Any, path: str) -> dict:
    if not isinstance(v, dict):
        raise DecodeError(f"{path}: expected a map, got {type(v).__name__}")
    return v


_BODY_FIELDS: dict[str, tuple[str, ...]] = {
    "sense": ("agent", "state", "fp", "det", "roster", "final"),
    "share": ("region", "state", "wp", "fp", "det", "trk", "mstep", "digest", "summary", "ma", "stats"),
    "cmd": ("u", "wp"),
    "truth": ("agents", "targets", "fps", "roster", "silent", "lost"),
    "mission_weights": ("weights",),
    "fault_change": ("loss", "links"),
    "map": ("region", "mstep", "digest", "knowledge", "cost", "wp", "stats"),
}

def _check_wire_reference(obj: Any, expected_kind: str | None, size: int) -> Any:
    """Validate one unpacked wire object and build its message, naming the first problem found."""
    if not isinstance(obj, dict):
        raise DecodeError(f"payload is a msgpack {type(obj).__name__}, not a map")
    if "v" not in obj:
        raise DecodeError("missing schema version 'v'")
    if isinstance(obj["v"], bool) or obj["v"] != SCHEMA_VERSION:
        raise DecodeError(f"schema version {obj['v']!r}, expected {SCHEMA_VERSION}")
    kind = obj.get("kind")
    if not isinstance(kind, str) or kind not in KINDS:
        raise DecodeError(f"unknown kind {kind!r}")
    if expected_kind is not None and kind != expected_kind:
        raise DecodeError(f"kind {kind!r}, expected {expected_kind!r}")
    if size > SIZE_CAPS[kind]:
        raise DecodeError(f"{kind} payload of {size} bytes exceeds its cap of {SIZE_CAPS[kind]}")
    w = _fields(obj, kind, _HEADER_FIELDS + _BODY_FIELDS[kind])
    header = Header(sender=_id(w["sender"], "sender"), step=_int(w["step"], "step", -1),
                    t_s=_float(w["t_s"], "t_s"), version=SCHEMA_VERSION)
    return _dec_body(kind, header, w)

# ---------------------------------------------------------------- fast path: the plain valid case
#
# The reference validator above formats a path for every element it looks at; here the messages
# of the per-step hot loop (sense, share, cmd, truth) are checked with a few comparisons per
# field and one finiteness test per float buffer. The fast path accepts a subset of what the
# reference accepts (exact msgpack types: str, int, float, bytes, list) and builds the same
# message; anything else -- every invalid payload, and valid oddities such as an integer t_s --
# makes it give up, and the reference decides. So error texts come from one place and are only
# ever formatted when raised.

class _Fallback(Exception):
    """The fast path cannot vouch for this wire object; the reference path decides."""


_ID_CACHE: set[str] = set()
_ID_CACHE_MAX = 4096
_FAST_INT = _MAX_INT // 2  # fast-path range of the step arithmetic in tracks
_SUMMARY_DTYPES = {"f2": _DTYPES["f2"], "f4": _DTYPES["f4"]}
_VEC_UNPACK = {n: struct.Struct(f"<{n}d").unpack for n in (2, 4)}
_TRACK_KEYS = frozenset(("id", "step", "last", "x", "P"))


def _ok_id(v: Any) -> bool:
    """True for a str that :func:`common.keys.is_valid_id` accepts (False also for str
    subclasses). Ids repeat every step, so up to :data:`_ID_CACHE_MAX` valid ones are remembered."""
    if type(v) is not str:
        return False
    if v in _ID_CACHE:
        return True
    if not is_valid_id(v):
        return False
    if len(_ID_CACHE) < _ID_CACHE_MAX:
        _ID_CACHE.add(v)
    return True


def _ok_ids(v: Any) -> bool:
    return type(v) is list and all(map(_ok_id, v))


def _ok_int(v: Any, lo: int) -> bool:
    return type(v) is int and lo <= v <= _MAX_INT


def _ok_ints(v: Any, lo: int) -> bool:
    """A list of plain ints (no bools), all in ``[lo, _MAX_INT]``."""
    return type(v) is list and (not v or (set(map(type, v)) == _INT_ONLY
                                          and lo <= min(v) and max(v) <= _MAX_INT))


def _ok_float(v: Any) -> bool:
    return type(v) is float and math.isfinite(v)


def _ok_footprint(v: Any) -> bool:
    if type(v) is not list or len(v) != 8:
        return False
    sender, step, cx, cy, hx, hy, sd, sl = v
    # a sum of floats is finite only if every term is (an overflow merely means the long way)
    return (type(step) is int and -1 <= step <= _MAX_INT
            and type(cx) is type(cy) is type(hx) is type(hy) is type(sd) is type(sl) is float
            and math.isfinite(cx + cy + hx + hy + sd + sl)
            and hx >= 0.0 and hy >= 0.0 and sd >= 0.0 and sl >= 0.0 and _ok_id(sender))


def _ok_detection(v: Any) -> bool:
    if type(v) is not list or len(v) != 6:
        return False
    sender, step, tid, x, y, var = v
    return (type(step) is int and type(tid) is int and -1 <= step <= _MAX_INT and 0 <= tid <= _MAX_INT
            and type(x) is type(y) is type(var) is float and math.isfinite(x + y + var) and var >= 0.0
            and _ok_id(sender))


def _ok_stats(v: Any) -> bool:
    if type(v) is not list or len(v) != 4:
        return False
    a, b, c, d = v
    return type(a) is type(b) is type(c) is type(d) is int and min(v) >= 0 and max(v) <= _MAX_INT


def _all(mask: np.ndarray) -> bool:
    """``mask.all()`` of a boolean array from a ufunc, without a ufunc reduction (about 1 us
    on the tiny arrays of a message): its bytes are 0 exactly where it is False."""
    return 0 not in mask.tobytes()


def _ok_vec(v: Any, n: int) -> bool:
    """``n`` finite little-endian float64 (``n`` in :data:`_VEC_UNPACK`)."""
    return type(v) is bytes and len(v) == 8 * n and math.isfinite(sum(_VEC_UNPACK[n](v)))


def _fast_vec(v: Any, n: int) -> np.ndarray:
    """``n`` finite little-endian float64 as a writable array of its own."""
    if not _ok_vec(v, n):
        raise _Fallback
    return np.frombuffer(bytearray(v), _F8)


def _fast_rows(v: Any, n: int) -> np.ndarray:
    """``n`` rows of 4 finite little-endian float64, shape ``(n, 4)``."""
    if type(v) is not bytes or len(v) != 32 * n:
        raise _Fallback
    flat = np.frombuffer(v, _F8).copy()
    if not _all(np.isfinite(flat)):
        raise _Fallback
    return flat.reshape(n, 4)


def _fast_digest(v: Any) -> str:
    if type(v) is bytes and 1 <= len(v) <= 64:
        return v.hex()
    if type(v) is str and _DIGEST.fullmatch(v) is not None:
        return v
    raise _Fallback


def _fast_grid(v: Any, dtypes: dict[str, np.dtype]) -> np.ndarray:
    """``[dtype, rows, cols, bytes]`` as a finite float64 ``(rows, cols)`` array."""
    if type(v) is not list or len(v) != 4:
        raise _Fallback
    dt, rows, cols, data = v
    dtype = dtypes.get(dt) if type(dt) is str else None
    if (dtype is None or type(rows) is not int or type(cols) is not int or not 1 <= rows <= _MAX_DIM
            or not 1 <= cols <= _MAX_DIM or type(data) is not bytes
            or len(data) != rows * cols * dtype.itemsize):
        raise _Fallback
    arr = np.frombuffer(data, dtype).astype(np.float64)
    if not _all(np.isfinite(arr)):
        raise _Fallback
    return arr.reshape(rows, cols)


def _track_ranges_ok(ids: list, dlast: list, steps: list, lasts: list, step: int) -> bool:
    """The reference's integer ranges for ``n >= 1`` tracks of a message at ``step``, in few passes.

    With 0 <= id, dl and -1 <= last <= step <= _FAST_INT (the tracker keeps last <= step; other
    tracks take the long way) all of them hold: 0 <= id; -1 <= step, last <= _MAX_INT; and the
    wire deltas d = header step - step and dl = step - last within +-_MAX_INT.
    """
    nonneg = ids + dlast
    return (step <= _FAST_INT and min(nonneg) >= 0 and max(nonneg) <= _FAST_INT and max(steps) <= _FAST_INT
            and min(lasts) >= -1)


def _track_upper(a: np.ndarray, n: int) -> np.ndarray | None:
    """The ``(n, 10)`` covariance upper triangles in ``a`` (float64 of the wire's float32: ``n``
    states then ``n`` upper triangles) when every value is finite and every covariance passes
    the reference's test, else None."""
    upper = a[4 * n:].reshape(n, 10)
    # P_ij^2 <= P_ii |P_jj| for all i <= j: the diagonal terms (i = j) fail for a negative
    # variance, the others imply the reference's |P_ij| <= sqrt(P_ii P_jj) (1 + 1e-5)
    bound = upper.take(_UPPER_II, 1) * np.abs(upper.take(_UPPER_JJ, 1))
    return upper if _all(np.isfinite(a)) and _all(upper * upper <= bound) else None


def _fast_tracks(t: Any, step: int) -> tuple[list, list, list, np.ndarray, np.ndarray]:
    """Columnar tracks as ``(ids, steps, last_detection_steps, states (n, 4), upper (n, 10))``."""
    if type(t) is not dict or t.keys() != _TRACK_KEYS:
        raise _Fallback
    ids, dsteps, dlast, xb, pb = t["id"], t["step"], t["last"], t["x"], t["P"]
    if not (type(ids) is type(dsteps) is type(dlast) is list and type(xb) is type(pb) is bytes):
        raise _Fallback
    n = len(ids)
    if len(dsteps) != n or len(dlast) != n or len(xb) != 16 * n or len(pb) != 40 * n:
        raise _Fallback
    if n == 0:
        return [], [], [], np.zeros((0, 4)), np.zeros((0, 10))
    if set(map(type, ids + dsteps + dlast)) != _INT_ONLY:
        raise _Fallback
    steps = [step - d for d in dsteps]
    lasts = list(map(operator.sub, steps, dlast))
    # states and covariance upper triangles of all tracks in one float64 buffer
    a = np.frombuffer(xb + pb, _F4).astype(np.float64)
    upper = _track_upper(a, n) if _track_ranges_ok(ids, dlast, steps, lasts, step) else None
    if upper is None:
        raise _Fallback
    return ids, steps, lasts, a[:4 * n].reshape(n, 4), upper


# Message objects straight from their field values: the frozen dataclasses' __init__ sets each
# field through object.__setattr__, several times slower than filling the instance dict at once,
# which matters for the many small records of a Share. The builders below write the layouts in
# _RAW_LAYOUTS; should common.messages ever differ (fields, __post_init__, slots), the fast
# decode path switches itself off.

_new = object.__new__
_setattr = object.__setattr__

_RAW_LAYOUTS = {
    Header: ("sender", "step", "t_s", "version"),
    Footprint: ("sender", "step", "center_m", "half_width_m", "sigma_disc_m", "sigma_lens"),
    Detection: ("sender", "step", "target_id", "position_m", "variance_m2"),
    TrackEstimate: ("target_id", "step", "state", "covariance", "last_detection_step"),
    LinkStats: ("delivered", "dropped", "malformed", "late"),
    Share: ("header", "region", "state", "waypoint_m", "footprint", "detections", "tracks", "map_step",
            "map_digest", "map_summary", "mission_achievement", "stats"),
    Sense: ("header", "agent", "state", "footprint", "detections", "roster", "final"),
    Cmd: ("header", "u_mps2", "waypoint_m"),
}


def _layout_is(cls: type, names: tuple[str, ...]) -> bool:
    return (tuple(f.name for f in dataclasses.fields(cls)) == names and not hasattr(cls, "__post_init__")
            and not hasattr(cls, "__slots__"))


_RAW_BUILD = all(_layout_is(cls, names) for cls, names in _RAW_LAYOUTS.items())


def _header_of(w: dict) -> Header:
    obj = _new(Header)
    _setattr(obj, "__dict__", {"sender": w["sender"], "step": w["step"], "t_s": w["t_s"],
                               "version": SCHEMA_VERSION})
    return obj


def _footprint_of(v: list) -> Footprint:
    sender, step, cx, cy, hx, hy, sd, sl = v
    obj = _new(Footprint)
    _setattr(obj, "__dict__", {"sender": sender, "step": step, "center_m": (cx, cy), "half_width_m": (hx, hy),
                               "sigma_disc_m": sd, "sigma_lens": sl})
    return obj


def _detection_of(v: list) -> Detection:
    sender, step, tid, x, y, var = v
    obj = _new(Detection)
    _setattr(obj, "__dict__", {"sender": sender, "step": step, "target_id": tid, "position_m": (x, y),
                               "variance_m2": var})
    return obj


def _track_of(target_id: int, step: int, state: np.ndarray, covariance: np.ndarray,
              last_detection_step: int) -> TrackEstimate:
    obj = _new(TrackEstimate)
    _setattr(obj, "__dict__", {"target_id": target_id, "step": step, "state": state, "covariance": covariance,
                               "last_detection_step": last_detection_step})
    return obj


def _stats_of(v: list) -> LinkStats:
    delivered, dropped, malformed, late = v
    obj = _new(LinkStats)
    _setattr(obj, "__dict__", {"delivered": delivered, "dropped": dropped, "malformed": malformed,
                               "late": late})
    return obj


def _share_parts(w: dict, step: int) -> tuple:
    det = w["det"]
    if not (_ok_id(w["region"]) and _ok_footprint(w["fp"]) and type(det) is list
            and all(map(_ok_detection, det)) and _ok_int(w["mstep"], -1) and _ok_float(w["ma"])
            and _ok_stats(w["stats"])):
        raise _Fallback
    return (_fast_vec(w["state"], 4), _fast_vec(w["wp"], 2), _fast_tracks(w["trk"], step),
            _fast_digest(w["digest"]), _fast_grid(w["summary"], _SUMMARY_DTYPES))


def _build_share(header: Header, w: dict, parts: tuple) -> Share:
    state, wp, (ids, steps, lasts, x, upper), digest, summary = parts
    cov = upper.take(_SYM_FROM_UPPER, 1)  # (n, 4, 4)
    obj = _new(Share)
    _setattr(obj, "__dict__", {
        "header": header, "region": w["region"], "state": state, "waypoint_m": wp,
        "footprint": _footprint_of(w["fp"]), "detections": tuple(map(_detection_of, w["det"])),
        "tracks": tuple(map(_track_of, ids, steps, x, cov, lasts)), "map_step": w["mstep"],
        "map_digest": digest, "map_summary": summary, "mission_achievement": w["ma"],
        "stats": _stats_of(w["stats"])})
    return obj


def _sense_parts(w: dict, step: int) -> np.ndarray:
    det = w["det"]
    if not (_ok_id(w["agent"]) and _ok_footprint(w["fp"]) and type(det) is list
            and all(map(_ok_detection, det)) and _ok_ids(w["roster"]) and type(w["final"]) is bool):
        raise _Fallback
    return _fast_vec(w["state"], 4)


def _build_sense(header: Header, w: dict, state: np.ndarray) -> Sense:
    obj = _new(Sense)
    _setattr(obj, "__dict__", {
        "header": header, "agent": w["agent"], "state": state, "footprint": _footprint_of(w["fp"]),
        "detections": tuple(map(_detection_of, w["det"])), "roster": tuple(w["roster"]), "final": w["final"]})
    return obj


def _cmd_parts(w: dict, step: int) -> tuple[np.ndarray, np.ndarray]:
    return _fast_vec(w["u"], 2), _fast_vec(w["wp"], 2)


def _build_cmd(header: Header, w: dict, parts: tuple[np.ndarray, np.ndarray]) -> Cmd:
    obj = _new(Cmd)
    _setattr(obj, "__dict__", {"header": header, "u_mps2": parts[0], "waypoint_m": parts[1]})
    return obj


def _truth_parts(w: dict, step: int) -> tuple[np.ndarray, np.ndarray]:
    agents, targets, fps = w["agents"], w["targets"], w["fps"]
    if not (type(agents) is list and len(agents) == 2 and type(targets) is list and len(targets) == 2
            and _ok_ids(agents[0]) and _ok_ints(targets[0], 0) and type(fps) is list
            and all(map(_ok_footprint, fps)) and _ok_ids(w["roster"]) and _ok_ids(w["silent"])
            and _ok_ids(w["lost"])
            and len(set(agents[0])) == len(agents[0]) and len(set(targets[0])) == len(targets[0])):
        raise _Fallback
    return _fast_rows(agents[1], len(agents[0])), _fast_rows(targets[1], len(targets[0]))


def _build_truth(header: Header, w: dict, parts: tuple[np.ndarray, np.ndarray]) -> Truth:
    return Truth(header=header, agent_states=dict(zip(w["agents"][0], parts[0])),
                 target_states=dict(zip(w["targets"][0], parts[1])),
                 footprints=tuple(map(_footprint_of, w["fps"])), roster=tuple(w["roster"]),
                 silent=tuple(w["silent"]), lost=tuple(w["lost"]))


# kind -> (check the body and parse its arrays, build the message from the wire and those)
_FAST: dict[str, tuple[Any, Any]] = {
    "share": (_share_parts, _build_share),
    "sense": (_sense_parts, _build_sense),
    "cmd": (_cmd_parts, _build_cmd),
    "truth": (_truth_parts, _build_truth),
}
_KEYSETS = {kind: frozenset(_HEADER_FIELDS + _BODY_FIELDS[kind]) for kind in _FAST}


def _fast_head(obj: Any, expected_kind: str | None, size: int) -> tuple[Any, Any] | None:
    """The fast-path pair of a plain wire map of a hot kind with a plain valid header, else None."""
    if type(obj) is not dict:
        return None
    kind = obj.get("kind")
    fast = _FAST.get(kind) if type(kind) is str else None
    if (fast is None or (expected_kind is not None and kind != expected_kind) or size > SIZE_CAPS[kind]
            or obj.keys() != _KEYSETS[kind]):
        return None
    return fast if _fast_header_ok(obj) else None


def _fast_header_ok(w: dict) -> bool:
    v = w["v"]
    return (type(v) is int and v == SCHEMA_VERSION and _ok_int(w["step"], -1) and _ok_float(w["t_s"])
            and _ok_id(w["sender"]))


def _decode_fast(obj: Any, expected_kind: str | None, size: int) -> Any:
    """The message of a plain valid wire object of a hot kind, else None (never raises)."""
    try:
        fast = _fast_head(obj, expected_kind, size) if _RAW_BUILD else None
        if fast is None:
            return None
        return fast[1](_header_of(obj), obj, fast[0](obj, obj["step"]))
    except Exception:  # noqa: BLE001 - _Fallback, or any surprise: the reference path decides
        return None


def _fast_valid(wire: dict, kind: str) -> bool:
    """True when an outgoing wire object passes the fast checks (False: ask the reference)."""
    try:
        fast = _fast_head(wire, kind, 0)
        if fast is None:
            return False
        fast[0](wire, wire["step"])
        return True
    except Exception:  # noqa: BLE001 - as in _decode_fast
        return False


def _share_body_checked(msg: Share, wire: dict) -> dict | None:
    """The wire body of a Share when it and the header already in ``wire`` pass the fast
    checks, run on the values as they will be sent; None otherwise (encode then builds the
    generic way and asks the reference, which names the problem)."""
    try:
        if not _fast_header_ok(wire):
            return None
        step = wire["step"]
        fp = _enc_footprint(msg.footprint)
        det = [_enc_detection(d) for d in msg.detections]
        trk, steps, lasts = _enc_tracks(msg.tracks, step)
        summary, fits = _enc_summary(msg.map_summary)
        body = {"region": msg.region, "state": _f8(msg.state, 4), "wp": _f8(msg.waypoint_m, 2), "fp": fp,
                "det": det, "trk": trk, "mstep": int(msg.map_step), "digest": _enc_digest(msg.map_digest),
                "summary": summary, "ma": float(msg.mission_achievement), "stats": _enc_stats(msg.stats)}
        n = len(steps)
        ok = (_ok_id(body["region"]) and _ok_vec(body["state"], 4) and _ok_vec(body["wp"], 2)
              and _ok_footprint(fp) and all(map(_ok_detection, det)) and _ok_int(body["mstep"], -1)
              and _ok_float(body["ma"]) and _ok_stats(body["stats"])
              and (n == 0 or (_track_ranges_ok(trk["id"], trk["last"], steps, lasts, step)
                              and _track_upper(np.frombuffer(trk["x"] + trk["P"], _F4).astype(np.float64), n)
                              is not None)))
        if fits:  # float16 values that fitted are finite
            ok = ok and 1 <= summary[1] <= _MAX_DIM and 1 <= summary[2] <= _MAX_DIM
        else:
            _fast_grid(summary, _SUMMARY_DTYPES)
        _fast_digest(body["digest"])
        return body if ok else None
    except Exception:  # noqa: BLE001 - _Fallback, or a conversion failure the generic way will name
        return None


def _check_wire(obj: Any, expected_kind: str | None, size: int) -> Any:
    """Validate one unpacked wire object and build its message: fast path, else the reference."""
    msg = _decode_fast(obj, expected_kind, size)
    return _check_wire_reference(obj, expected_kind, size) if msg is None else msg


def decode(payload: bytes, expected_kind: str | None = None) -> Any:
    """The message in ``payload``; raises :class:`DecodeError` (only) when it is not valid.

    ``expected_kind`` (one of :data:`KINDS`) also rejects valid messages of another kind and
    applies that kind's size cap before unpacking.
    """
    try:
        if expected_kind is not None and expected_kind not in KINDS:
            raise DecodeError(f"expected_kind {expected_kind!r} is not one of {sorted(KINDS)}")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise DecodeError(f"payload is a {type(payload).__name__}, not bytes")
        size = len(payload)
        cap = MAX_PAYLOAD if expected_kind is None else SIZE_CAPS[expected_kind]
        if size > cap:
            raise DecodeError(f"payload of {size} bytes exceeds the cap of {cap}")
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
        except Exception as e:  # noqa: BLE001 - every unpack failure is a malformed payload
            raise DecodeError(f"malformed msgpack: {type(e).__name__}: {e}") from None
        return _check_wire(obj, expected_kind, size)
    except DecodeError:
        raise
    except Exception as e:  # noqa: BLE001 - the contract: nothing but DecodeError escapes
        raise DecodeError(f"invalid payload: {type(e).__name__}: {e}") from None


def peek_step(payload: bytes) -> int | None:
    """The header step of a payload without validating the rest (for counters in callbacks);
    None when the payload is not a map with an integer ``step`` (never raises)."""
    try:
        if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > MAX_PAYLOAD:
            return None
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        step = obj.get("step") if isinstance(obj, dict) else None
        return step if isinstance(step, int) and not isinstance(step, bool) else None
    except Exception:  # noqa: BLE001
        return None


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


# ---------------------------------------------------------------- recording file

class RecordError(ValueError):
    """A recording that is corrupt (not merely cut short)."""


class RecordWriter:
    """Append ``[recv_time_s, key, payload]`` records to a recording file.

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
        record = msgpack.packb([float(recv_time_s), key, bytes(payload)], use_bin_type=True)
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
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=True, use_list=True,
                                    max_buffer_size=MAX_PAYLOAD + MIB)
        index = 0
        while True:
            try:
                record = next(unpacker)
            except StopIteration:
                return
            except msgpack.OutOfData:
                return
            except Exception as e:  # noqa: BLE001
                raise RecordError(f"{path}: record {index} is corrupt: {type(e).__name__}: {e}") from None
            if (not isinstance(record, list) or len(record) != 3
                    or isinstance(record[0], bool) or not isinstance(record[0], (int, float))
                    or not isinstance(record[1], str) or not isinstance(record[2], bytes)):
                raise RecordError(f"{path}: record {index} is not [recv_time_s, key, payload]")
            yield float(record[0]), record[1], record[2]
            index += 1
