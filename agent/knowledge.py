"""Knowledge map of one region (thesis 3.7, eq. 3.13-3.15).

The knowledge map ``K`` holds, per grid cell, how well the region is known. Each step it
fades and blurs (targets may move from unknown into known cells) and every camera
footprint adds its gain, the inverse of the sensor variance (eq. 3.12/3.13)::

    K_k = alpha_fading * blur(K_{k-1}) + sum over footprints of 1 / Var_sensor   (3.15)

Modelling choices
-----------------
- Footprint: a cell gains knowledge when its *centre* lies in the closed rectangle
  ``|x - cx| <= hx`` and ``|y - cy| <= hy``; footprints outside the map's region add nothing,
  footprints partly outside add their overlap.
- Blur (eq. 3.14): a Gaussian kernel of standard deviation ``blur_sigma_m`` metres, i.e.
  ``blur_sigma_m / dx_m`` cells along x and ``blur_sigma_m / dy_m`` cells along y (cells need
  not be square), truncated at 4 standard deviations as ``scipy.ndimage.gaussian_filter``
  does. ``blur_sigma_m == 0`` means no blur.
- Edges: mode ``'reflect'`` (half-sample symmetric, ``d c b a | a b c d | d c b a``). Knowledge
  that would blur out of the region is mirrored back in, so the blur conserves the map's
  total mass exactly; this matches targets that bounce off the region's walls (they never
  come from outside). Mass then changes only by fading and by footprints.
- Order: footprints are applied sorted by :attr:`Footprint.order_key` ``(step, sender)``, so
  agents that receive the same footprints in any order hold bit-identical maps. Two
  footprints with the same key are an error (a camera looks once per step).
- Several regions: a map belongs to one region; :func:`change_region` gives a fresh map of
  the new region: knowledge does not transfer between regions.

Fast path and precision
-----------------------
:func:`advance` stores the map as float32 and folds the fading factor into the separable
blur kernel, with one of three implementations of the same reflect-mode operator chosen
by kernel width: shifted whole-array adds (radius <= 2 cells, the default 160 x 100 case),
two ``scipy.ndimage.correlate1d`` passes, or, for wide kernels (``taps_x + taps_y >= 25``),
a DCT-II diagonalisation, exact for reflect-mode symmetric convolution
(``alpha K_blur = IDCT(DCT(K) * alpha Hy Hx^T)``, ``H`` the kernels' cosine transfer
functions). After each fade-and-blur, values below ``FLUSH_BELOW = 1e-30`` are set to 0
(removes the DCT's rounding negatives and keeps far blur tails out of the slow subnormal
range). Footprint gains are computed on their windows only: one vectorised pass over all
footprints when their windows are small, a loop of windowed adds otherwise; both give
bit-identical maps.

Tolerance: the result agrees with the float64 step written the obvious way (full grid,
``scipy.ndimage.gaussian_filter``; the tests' reference) to within
``KNOWLEDGE_RTOL = 1e-5`` times the map's maximum (measured about 1e-6 after 30 steps).
float32 rounding is about 6e-8 relative per operation and is damped by ``alpha < 1``; with
``alpha = 1`` the error can grow linearly with the number of steps. Bit-exactness holds
between runs of :func:`advance` itself: identical inputs give identical bits.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Iterable, Sequence

import numpy as np

from common.config import KnowledgeConfig, RegionConfig
from common.grid import Grid
from common.messages import Footprint

# Documented agreement of the fast path with the float64 reference, relative to max |K|.
KNOWLEDGE_RTOL = 1e-5

DTYPE = np.float32
# Knowledge below this is set to 0 after each fade-and-blur (no gain is anywhere near it).
FLUSH_BELOW = 1e-30
_TRUNCATE = 4.0          # kernel radius in standard deviations (scipy's default)
_DCT_MIN_TAPS = 25       # blur by DCT when taps_x + taps_y reaches this
_VECTOR_MAX_CELLS = 60_000  # footprint cells (padded) up to which all are done in one pass


@dataclass(frozen=True, eq=False)
class KnowledgeMap:
    """One region's knowledge map.

    Attributes
    ----------
    region : str
        Name of the region the map covers.
    grid : Grid
        The region's cell layout.
    values : ndarray, shape (ny, nx)
        Knowledge per cell, non-negative (float32 from :func:`advance`). Do not mutate.
    step : int
        Last step whose footprints the map holds; -1 for a new map.
    """

    region: str
    grid: Grid
    values: np.ndarray
    step: int

    def __post_init__(self) -> None:
        shape = np.shape(self.values)
        if shape != self.grid.shape:
            raise ValueError(f"knowledge map of region {self.region!r}: values have shape {shape}, "
                             f"grid needs (ny, nx) = {self.grid.shape}")


def new_map(region: RegionConfig) -> KnowledgeMap:
    """A map of ``region`` that knows nothing yet (zeros, step -1)."""
    grid = region.to_grid()
    return KnowledgeMap(region=region.name, grid=grid, values=np.zeros(grid.shape, dtype=DTYPE), step=-1)


def change_region(kmap: KnowledgeMap, region: RegionConfig) -> KnowledgeMap:
    """The map an agent holds after moving to ``region``.

    Knowledge does not transfer between regions: the result is a fresh (zero) map of the new
    region that keeps ``kmap.step``, so the step count stays monotone. Changing to the region
    the map already covers (same name and grid) returns ``kmap`` unchanged.
    """
    grid = region.to_grid()
    if region.name == kmap.region and grid == kmap.grid:
        return kmap
    return KnowledgeMap(region=region.name, grid=grid, values=np.zeros(grid.shape, dtype=DTYPE),
                        step=kmap.step)


# --------------------------------------------------------------------------- footprints


def _footprint_params(fp: Footprint) -> tuple[float, float, float, float, float, float]:
    """``(cx, cy, hx, hy, sigma_disc^2, sigma_lens^2)`` of a footprint.

    Footprints are trusted: they come from ``common.codec.decode`` (finite, ``half_width_m > 0``,
    ``sigma_disc_m > 0``, ``sigma_lens >= 0``) or from the world's camera.
    """
    (cx, cy), (hx, hy) = fp.center_m, fp.half_width_m
    sd, sl = float(fp.sigma_disc_m), float(fp.sigma_lens)
    return float(cx), float(cy), float(hx), float(hy), sd * sd, sl * sl


def _exact_span(centres: list[float], c: float, h: float, lo: int, hi: int) -> tuple[int, int]:
    """Adjust a guessed index range ``[lo, hi)`` to exactly the centres with ``|x - c| <= h``.

    The guess comes from :meth:`Grid.window`; the exact float test here is the one the
    float64 reference (the tests') uses, so both pick the same cells even at the boundary.
    """
    n = len(centres)
    lo, hi = min(max(lo, 0), n), min(max(hi, 0), n)
    hi = max(hi, lo)
    while lo > 0 and abs(centres[lo - 1] - c) <= h:
        lo -= 1
    while lo < hi and abs(centres[lo] - c) > h:
        lo += 1
    hi = max(hi, lo)
    while hi < n and abs(centres[hi] - c) <= h:
        hi += 1
    while hi > lo and abs(centres[hi - 1] - c) > h:
        hi -= 1
    return lo, hi


@lru_cache(maxsize=16)
def _centre_lists(grid: Grid) -> tuple[list[float], list[float]]:
    return grid.x_centers_m.tolist(), grid.y_centers_m.tolist()


def _window_of(grid: Grid, cx: float, cy: float, hx: float, hy: float) -> tuple[slice, slice]:
    xs, ys = _centre_lists(grid)
    rows, cols = grid.window(cx - hx, cx + hx, cy - hy, cy + hy)
    j0, j1 = _exact_span(xs, cx, hx, cols.start, cols.stop)
    i0, i1 = _exact_span(ys, cy, hy, rows.start, rows.stop)
    return slice(i0, i1), slice(j0, j1)


def footprint_gain(grid: Grid, fp: Footprint) -> tuple[slice, slice, np.ndarray]:
    """Knowledge gain of one footprint on its window (eq. 3.12/3.13).

    Public API for one footprint (analysis, tests): :func:`advance` adds the gains of all its
    footprints at once, on the same windows.

    Returns
    -------
    rows, cols : slice
        The window: ``map[rows, cols]`` are the cells whose centres lie in the footprint
        (possibly empty when the footprint misses the region).
    gain : ndarray, shape (rows, cols) extent, float64
        ``1 / (sigma_disc^2 + sigma_lens^2 |r - r_center|^2)`` at the cell centres.
    """
    cx, cy, hx, hy, s2, l2 = _footprint_params(fp)
    rows, cols = _window_of(grid, cx, cy, hx, hy)
    dx = grid.x_centers_m[cols] - cx
    dy = grid.y_centers_m[rows] - cy
    # Var = (sigma_disc^2 + sigma_lens^2 dx^2) + sigma_lens^2 dy^2 (3.12)
    var = (s2 + l2 * (dx * dx))[None, :] + (l2 * (dy * dy))[:, None]
    # gain = 1 / Var (3.13)
    return rows, cols, 1.0 / var


def _sorted_footprints(footprints: Iterable[Footprint], step: int) -> list[Footprint]:
    fps = sorted(footprints, key=lambda f: f.order_key)
    for a, b in zip(fps, fps[1:]):
        if a.order_key == b.order_key:
            raise ValueError(f"two footprints with the same (step, sender) {a.order_key!r}")
    if fps and fps[-1].step > step:
        raise ValueError(f"footprint {fps[-1].order_key!r} is from after the map's new step {step}")
    return fps


def _add_gains_loop(values: np.ndarray, grid: Grid, params: list[tuple]) -> None:
    """Add each footprint's gain on its window, in order (large windows)."""
    xc, yc = grid.x_centers_m, grid.y_centers_m
    for cx, cy, hx, hy, s2, l2 in params:
        rows, cols = _window_of(grid, cx, cy, hx, hy)
        if rows.start == rows.stop or cols.start == cols.stop:
            continue
        dx = xc[cols] - cx
        dy = yc[rows] - cy
        # Var = (sigma_disc^2 + sigma_lens^2 dx^2) + sigma_lens^2 dy^2 (3.12)
        var = (s2 + l2 * (dx * dx))[None, :] + (l2 * (dy * dy))[:, None]
        # K += 1 / Var (3.13, 3.15)
        values[rows, cols] += (1.0 / var).astype(DTYPE)


@lru_cache(maxsize=16)
def _origin_cell(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    return np.array([grid.x0_m, grid.y0_m]), np.array([grid.dx_m, grid.dy_m])


@lru_cache(maxsize=16)
def _guarded_centres(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres with a NaN before and after, so out-of-grid indices fail every test."""
    return (np.concatenate(([np.nan], grid.x_centers_m, [np.nan])),
            np.concatenate(([np.nan], grid.y_centers_m, [np.nan])))


def _add_gains_vector(values: np.ndarray, grid: Grid, p: np.ndarray) -> None:
    """Add all footprints' gains in one vectorised pass (small windows).

    Each footprint is evaluated on its window widened by one cell per side and masked with
    the exact test; ``np.add.at`` adds in footprint order, so the result is bit-identical to
    :func:`_add_gains_loop`.

    Parameters
    ----------
    p : ndarray, shape (F, 6)
        ``(cx, cy, hx, hy, sigma_disc^2, sigma_lens^2)`` per footprint, in order.
    """
    ny, nx = grid.shape
    xg, yg = _guarded_centres(grid)
    origin, cell = _origin_cell(grid)
    # index of the first and last cell centre in each rectangle, widened by one
    q = (p[:, 0:2] - origin) / cell - 0.5
    h = p[:, 2:4] / cell
    lo = np.floor(q - h)
    width = (np.floor(q + h) - lo).max(axis=0).astype(np.int64) + 2
    lo = lo.astype(np.int64)
    jj = lo[:, 0:1] + np.arange(width[0])  # (F, W) column indices
    ii = lo[:, 1:2] + np.arange(width[1])  # (F, H) row indices
    dx = xg.take(jj + 1, mode="clip") - p[:, 0:1]
    dy = yg.take(ii + 1, mode="clip") - p[:, 1:2]
    mask = (np.abs(dy) <= p[:, 3:4])[:, :, None] & (np.abs(dx) <= p[:, 2:3])[:, None, :]
    # Var = (sigma_disc^2 + sigma_lens^2 dx^2) + sigma_lens^2 dy^2 (3.12)
    var = (p[:, 4:5] + p[:, 5:6] * (dx * dx))[:, None, :] + (p[:, 5:6] * (dy * dy))[:, :, None]
    flat = (ii * nx)[:, :, None] + jj[:, None, :]
    if not values.flags.c_contiguous:
        raise ValueError("knowledge values must be C-contiguous to be updated in place")
    # K += 1 / Var (3.13, 3.15), in footprint order
    np.add.at(values.reshape(-1), flat[mask], (1.0 / var[mask]).astype(DTYPE))


def _add_gains(values: np.ndarray, grid: Grid, fps: Sequence[Footprint], vector: bool | None = None) -> None:
    if not fps:
        return
    params = [_footprint_params(fp) for fp in fps]
    p = np.array(params, dtype=np.float64)
    if vector is None:
        # padded cells the vectorised pass would evaluate
        span = (2.0 * p[:, 2:4] / _origin_cell(grid)[1] + 3.0).max(axis=0)
        vector = len(params) * span[0] * span[1] <= _VECTOR_MAX_CELLS
    if vector:
        _add_gains_vector(values, grid, p)
    else:
        _add_gains_loop(values, grid, params)


# --------------------------------------------------------------------------- fading and blur


@lru_cache(maxsize=32)
@lru_cache(maxsize=16)
def _kernel(sigma_cells: float) -> np.ndarray:
    """Normalised 1-D Gaussian weights, the same as scipy.ndimage.gaussian_filter's (read-only,
    cached: every step asks for the same two)."""
    if sigma_cells == 0.0:
        return np.ones(1)
    radius = int(_TRUNCATE * sigma_cells + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 / (sigma_cells * sigma_cells) * x * x)
    w /= w.sum()
    w.flags.writeable = False
    return w


@lru_cache(maxsize=4)
def _dct_transfer64(grid: Grid, sigma_m: float, alpha: float) -> np.ndarray:
    """``alpha * Hy Hx^T`` in float64: the DCT-II eigenvalues of reflect-mode blur with fading.

    For a symmetric kernel ``w`` on ``n`` samples, ``H_k = sum_m w_m cos(pi k m / n)``.
    """
    def transfer(w: np.ndarray, n: int) -> np.ndarray:
        m = np.arange(len(w)) - len(w) // 2
        return np.cos(np.pi * np.arange(n)[:, None] * m[None, :] / n) @ w

    hy = transfer(_kernel(sigma_m / grid.dy_m), grid.ny)
    hx = transfer(_kernel(sigma_m / grid.dx_m), grid.nx)
    h = alpha * hy[:, None] * hx[None, :]
    h.flags.writeable = False
    return h


@lru_cache(maxsize=4)
def _dct_transfer(grid: Grid, sigma_m: float, alpha: float) -> np.ndarray:
    """:func:`_dct_transfer64` as float32, for the per-step decay."""
    h = np.array(_dct_transfer64(grid, sigma_m, alpha))
    # eigenvalues below 1e-12 change K by less than float32 resolution; 0 avoids subnormals
    h[np.abs(h) < 1e-12] = 0.0
    h = h.astype(DTYPE)
    h.flags.writeable = False
    return h


def _blur_shift_add(values: np.ndarray, wx: np.ndarray, wy: np.ndarray) -> np.ndarray:
    """Separable reflect-mode correlation as shifted adds (kernels of radius <= 2).

    For such short kernels a few whole-array operations beat ``correlate1d``'s per-line
    buffering. Needs the kernel radius to be at most the axis length.
    """
    ny, nx = values.shape
    rx, ry = len(wx) // 2, len(wy) // 2
    tmp = np.empty((ny, nx), dtype=DTYPE)
    # x pass over a copy padded by reflection: ... b a | a b ... y z | z y ...
    px = np.empty((ny, nx + 2 * rx), dtype=DTYPE)
    px[:, rx:rx + nx] = values
    px[:, :rx] = values[:, rx - 1::-1] if rx else values[:, :0]
    px[:, rx + nx:] = values[:, :nx - rx - 1:-1] if rx else values[:, :0]
    py = np.empty((ny + 2 * ry, nx), dtype=DTYPE)
    mid = py[ry:ry + ny]
    np.multiply(px[:, rx:rx + nx], wx[rx], out=mid)
    for m in range(1, rx + 1):
        np.add(px[:, rx - m:rx - m + nx], px[:, rx + m:rx + m + nx], out=tmp)
        tmp *= wx[rx + m]
        mid += tmp
    # y pass, the same along rows
    py[:ry] = mid[ry - 1::-1] if ry else mid[:0]
    py[ry + ny:] = mid[:ny - ry - 1:-1] if ry else mid[:0]
    out = np.multiply(mid, wy[ry])
    for m in range(1, ry + 1):
        np.add(py[ry - m:ry - m + ny], py[ry + m:ry + m + ny], out=tmp)
        tmp *= wy[ry + m]
        out += tmp
    return out


def decay_method(grid: Grid, cfg: KnowledgeConfig) -> str:
    """Which of the exact implementations of the fade-and-blur (eq. 3.14) :func:`advance` uses on
    ``grid``: ``"fade"`` (no blur), ``"shift"`` (shifted adds, kernel radius <= 2 cells),
    ``"correlate"`` (two ``correlate1d`` passes) or ``"dct"`` (``taps_x + taps_y >= 25``)."""
    sigma_m = float(cfg.blur_sigma_m)
    if sigma_m == 0.0:
        return "fade"
    wy, wx = _kernel(sigma_m / grid.dy_m), _kernel(sigma_m / grid.dx_m)
    if len(wx) + len(wy) >= _DCT_MIN_TAPS:
        return "dct"
    if len(wx) <= 5 and len(wy) <= 5 and len(wx) // 2 < grid.nx and len(wy) // 2 < grid.ny:
        return "shift"
    return "correlate"


def decay_imports(grid: Grid, cfg: KnowledgeConfig) -> tuple[str, ...]:
    """The modules :func:`_decay` imports on first use on ``grid`` (for a warm-up)."""
    return {"dct": ("scipy.fft",), "correlate": ("scipy.ndimage",)}.get(decay_method(grid, cfg), ())


def _decay(values: np.ndarray, grid: Grid, cfg: KnowledgeConfig) -> np.ndarray:
    """``alpha * blur(K)`` as a new C-contiguous float32 array (never aliases ``values``).

    Three exact implementations of the same operator, picked by kernel width: shifted adds
    (radius <= 2), two ``correlate1d`` passes, or the DCT (``taps_x + taps_y >= 25``).
    Values below ``FLUSH_BELOW`` become 0: that keeps the map non-negative after the DCT's
    rounding and keeps the blur's far tails out of the (very slow) float32 subnormal range.
    """
    alpha, sigma_m = float(cfg.alpha_fading), float(cfg.blur_sigma_m)
    method = decay_method(grid, cfg)
    wy, wx = _kernel(sigma_m / grid.dy_m), _kernel(sigma_m / grid.dx_m)
    if method == "fade":
        # K_fade = alpha K
        out = np.multiply(values, DTYPE(alpha), dtype=DTYPE)
    elif method == "dct":
        # alpha * blur(K) = IDCT(DCT(K) * alpha Hy Hx^T): exact for reflect-mode blur
        import scipy.fft
        c = scipy.fft.dctn(values, type=2, norm="ortho")
        c *= _dct_transfer(grid, sigma_m, alpha)
        out = np.ascontiguousarray(scipy.fft.idctn(c, type=2, norm="ortho", overwrite_x=True))
    elif method == "shift":
        # alpha * blur(K) = (alpha w_x) along x, then w_y along y (3.14, separable)
        out = _blur_shift_add(values, (wx * alpha).astype(DTYPE), wy.astype(DTYPE))
    else:
        from scipy import ndimage
        tmp = np.empty(grid.shape, dtype=DTYPE)
        out = np.empty(grid.shape, dtype=DTYPE)
        # alpha * blur(K) = (alpha w_x) along x, then w_y along y (3.14, separable)
        ndimage.correlate1d(values, wx * alpha, axis=1, output=tmp, mode="reflect")
        ndimage.correlate1d(tmp, wy, axis=0, output=out, mode="reflect")
    _flush(out)
    return out


_FLUSH_BITS = int(np.array(FLUSH_BELOW, dtype=DTYPE).view(np.int32))


def _flush(out: np.ndarray) -> None:
    """``out[out < FLUSH_BELOW] = 0`` in place (float32, C-contiguous), bit for bit, without the
    masked store (slower on a large map where many of the cells are below).

    On the float32 bit patterns read as int32 the order of non-negative floats is that of the
    integers and every negative float (``-0.0`` too) is a negative integer, so ``x < FLUSH_BELOW``
    is ``bits(x) < bits(FLUSH_BELOW)``; multiplying those bits by 0 stores ``+0.0``.
    """
    bits = out.view(np.int32)
    np.multiply(bits, bits >= _FLUSH_BITS, out=bits)


def _decays(kmap: KnowledgeMap, step: int) -> int:
    """How many fade-and-blur steps take ``kmap`` to ``step`` (0 for a new map)."""
    if kmap.step < 0:
        return 0
    if step <= kmap.step:
        raise ValueError(f"knowledge map of region {kmap.region!r} is at step {kmap.step}; "
                         f"cannot advance it to step {step}")
    return int(step) - kmap.step


def advance(kmap: KnowledgeMap, footprints: Iterable[Footprint], cfg: KnowledgeConfig,
            step: int) -> KnowledgeMap:
    """The map at ``step``: fade and blur, then add the footprints' gains (eq. 3.15).

    ``K_step = alpha * blur(K_prev) + sum of 1/Var over footprints sorted by (step, sender)``.
    Fading and blur are applied ``step - kmap.step`` times (not at all for a new map, which is
    zero). Footprints outside the map's region add nothing.

    Parameters
    ----------
    kmap : KnowledgeMap
    footprints : iterable of Footprint
        Any order; none may be from after ``step``; no two with the same (step, sender).
    cfg : KnowledgeConfig
    step : int
        The new map step, greater than ``kmap.step``.

    Returns
    -------
    KnowledgeMap with float32 values of shape (ny, nx); ``kmap`` is not modified.
    """
    n = _decays(kmap, step)
    fps = _sorted_footprints(footprints, step)
    values = np.ascontiguousarray(kmap.values, dtype=DTYPE)
    if n == 0 and np.shares_memory(values, kmap.values):
        values = values.copy()
    for _ in range(n):
        values = _decay(values, kmap.grid, cfg)
    _add_gains(values, kmap.grid, fps)
    return KnowledgeMap(region=kmap.region, grid=kmap.grid, values=values, step=int(step))


def add_late(kmap: KnowledgeMap, footprints: Iterable[Footprint], cfg: KnowledgeConfig) -> KnowledgeMap:
    """The map with footprints of steps it already holds added exactly, as if on time.

    The map is linear in its footprints, ``K_m = sum_j alpha^(m-j) B^(m-j) F_j`` (eq. 3.15
    unrolled, ``B`` the reflect-mode blur, ``F_j`` a step's gains), and the DCT-II
    diagonalises ``B`` (see :func:`_decay`), so a footprint of step ``j <= m`` that arrives
    late adds ``alpha^(m-j) B^(m-j) F_j = IDCT(DCT(F_j) (alpha Hy Hx^T)^(m-j))`` exactly for
    any ``m - j``. Footprints of one age are summed first, so the cost is one DCT per distinct
    age and one inverse DCT. The result agrees with a map that had them on time to within
    float32 rounding (about 1e-7 of its maximum; tests use ``KNOWLEDGE_RTOL``), not bit for bit.

    Parameters
    ----------
    kmap : KnowledgeMap
    footprints : iterable of Footprint
        Each of a step ``<= kmap.step``, none the map already holds (the caller keeps track),
        no two with the same (step, sender).
    cfg : KnowledgeConfig

    Returns
    -------
    KnowledgeMap at the same step, float32 values (float64 for a float64 map).
    """
    fps = _sorted_footprints(footprints, kmap.step)
    if not fps:
        return kmap
    grid = kmap.grid
    alpha, sigma_m = float(cfg.alpha_fading), float(cfg.blur_sigma_m)
    by_age: dict[int, list[Footprint]] = {}
    for fp in fps:
        by_age.setdefault(kmap.step - int(fp.step), []).append(fp)
    import scipy.fft
    late = np.zeros(grid.shape, dtype=np.float64)
    spectrum = None
    for age, group in sorted(by_age.items()):
        gains = np.zeros(grid.shape, dtype=DTYPE)
        _add_gains(gains, grid, group)
        if age == 0:
            late += gains
        elif sigma_m == 0.0:
            # alpha^n F (no blur)
            late += alpha ** age * gains.astype(np.float64)
        else:
            # DCT(alpha^n B^n F) = DCT(F) (alpha Hy Hx^T)^n
            part = scipy.fft.dctn(gains.astype(np.float64), type=2, norm="ortho") * _dct_transfer64(
                grid, sigma_m, alpha) ** age
            spectrum = part if spectrum is None else spectrum + part
    if spectrum is not None:
        late += scipy.fft.idctn(spectrum, type=2, norm="ortho", overwrite_x=True)
    # the DCT's rounding leaves tiny negatives: no footprint takes knowledge away
    late[late < FLUSH_BELOW] = 0.0
    dtype = np.float64 if np.asarray(kmap.values).dtype == np.float64 else DTYPE  # a float64 map stays float64
    values = (np.asarray(kmap.values, dtype=np.float64) + late).astype(dtype)
    return KnowledgeMap(region=kmap.region, grid=grid, values=values, step=kmap.step)


# --------------------------------------------------------------------------- digests, summaries


def digest(kmap: KnowledgeMap) -> str:
    """Hex SHA-1 (first 16 bytes) of the map's shape and float32 value bytes.

    Equal digests mean bit-identical float32 maps. Values are hashed as float32, the map's
    dtype, so a map that travelled as float64 (the snapshot wire form) keeps its digest.
    SHA-1 rather than blake2b: the fastest of the standard library's hashes on large maps
    (docs/benchmarks.md), and the digest only has to tell maps apart, not resist an adversary.
    """
    v = np.ascontiguousarray(kmap.values, dtype=DTYPE)
    h = hashlib.sha1(repr(v.shape).encode("ascii"))
    h.update(memoryview(v).cast("B"))
    return h.hexdigest()[:32]


def summary(kmap: KnowledgeMap, blocks: tuple[int, int] = (16, 10)) -> np.ndarray:
    """Block means of the map.

    Parameters
    ----------
    blocks : (bx, by)
        Number of blocks along x and y. When the grid does not divide evenly, block edges are
        ``floor(b * n / count)``, so block sizes differ by at most one cell.

    Returns
    -------
    ndarray, shape (by, bx), float64
    """
    bx, by = (int(b) for b in blocks)
    ny, nx = kmap.grid.shape
    if not (1 <= bx <= nx and 1 <= by <= ny):
        raise ValueError(f"summary blocks (bx, by) = {blocks!r} must be between 1 and the grid's "
                         f"(nx, ny) = ({nx}, {ny})")
    ex = (np.arange(bx + 1) * nx) // bx
    ey = (np.arange(by + 1) * ny) // by
    # accumulate in float64 without first copying the whole float32 map; a reduce per band
    # of rows is faster than one reduceat over the map (the sums agree to float64 rounding,
    # far below the float16 the summary travels as)
    values = np.asarray(kmap.values)
    if ny % by == 0 and values.flags.c_contiguous:
        # bands of equal height: one reduce over the middle axis, the same sequential sums
        rows = np.add.reduce(values.reshape(by, ny // by, nx), axis=1, dtype=np.float64)
    else:
        rows = np.empty((by, nx))
        for b in range(by):
            np.add.reduce(values[ey[b]:ey[b + 1]], axis=0, dtype=np.float64, out=rows[b])
    sums = np.add.reduceat(rows, ex[:-1], axis=1)
    return sums / (np.diff(ey)[:, None] * np.diff(ex)[None, :])
