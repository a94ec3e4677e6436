"""The decisions of ``common.codec``'s fast paths, computed the plain way."""

import math

import numpy as np

from common import codec

# the least eigenvalue a covariance may have, relative to the mean one (common.codec's contract)
PD_MARGIN = 1e-9


def rows_valid_lapack(rows: np.ndarray) -> str | None:
    """Why track rows ``(n, 20)`` ``[x (4), P row-major (16)]`` are refused, or None, as
    ``common.codec._rows_valid`` decides: a value not finite, or a covariance whose
    ``P - 1e-9 (tr P / 4) I`` LAPACK's Cholesky refuses, with LAPACK run on every row."""
    if not math.isfinite(np.add.reduce(rows, None)):
        return "trk.xp: contains NaN or inf"
    cov = rows[:, 4:].reshape(-1, 4, 4)
    margin = PD_MARGIN * np.trace(cov, axis1=1, axis2=2) / 4.0
    try:
        np.linalg.cholesky(cov - margin[:, None, None] * np.eye(4))
    except np.linalg.LinAlgError:
        return "trk.xp: a covariance is not positive definite"
    return None


def encode_checked(msg) -> bytes:
    """``common.codec.encode`` by the receiver's own path: the packed bytes, then the full
    decode of their kind; a payload the receiver refuses is an EncodeError."""
    kind = codec.kind_of(msg)
    payload = codec.pack_unchecked(msg)
    try:
        codec.decode(payload, kind)
    except codec.DecodeError as e:
        raise codec.EncodeError(f"cannot encode {kind}: a receiver would reject it: {e}") from None
    return payload
