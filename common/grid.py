"""Regular grids over a rectangular region (thesis 3.1).

Convention used everywhere in swarmtrack: a map over a region is a numpy array of
shape ``(ny, nx)``; row ``i`` is the y index, column ``j`` is the x index, and the
centre of cell ``(i, j)`` is ``(x0 + (j + 0.5) * dx, y0 + (i + 0.5) * dy)`` where
``(x0, y0)`` is the region's lower-left corner. A 160 x 100 grid therefore has
``nx = 160`` columns and ``ny = 100`` rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Grid:
    """A region's cell layout.

    Parameters
    ----------
    x0_m, y0_m : float
        Lower-left corner of the region.
    dx_m, dy_m : float
        Cell sizes along x and y.
    nx, ny : int
        Number of columns (x) and rows (y).
    """

    x0_m: float
    y0_m: float
    dx_m: float
    dy_m: float
    nx: int
    ny: int

    @classmethod
    def from_region(cls, center_m: tuple[float, float], size_m: tuple[float, float],
                    shape_xy: tuple[int, int]) -> "Grid":
        """Grid of ``shape_xy = (nx, ny)`` cells covering a region given by centre and size."""
        nx, ny = int(shape_xy[0]), int(shape_xy[1])
        return cls(x0_m=center_m[0] - size_m[0] / 2.0, y0_m=center_m[1] - size_m[1] / 2.0,
                   dx_m=size_m[0] / nx, dy_m=size_m[1] / ny, nx=nx, ny=ny)

    @property
    def shape(self) -> tuple[int, int]:
        """Array shape ``(ny, nx)``."""
        return (self.ny, self.nx)

    @property
    def x1_m(self) -> float:
        return self.x0_m + self.nx * self.dx_m

    @property
    def y1_m(self) -> float:
        return self.y0_m + self.ny * self.dy_m

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the region."""
        return (self.x0_m, self.x1_m, self.y0_m, self.y1_m)

    @property
    def center_m(self) -> tuple[float, float]:
        return ((self.x0_m + self.x1_m) / 2.0, (self.y0_m + self.y1_m) / 2.0)

    @cached_property
    def x_centers_m(self) -> np.ndarray:
        """Cell-centre x coordinates, shape ``(nx,)``."""
        return self.x0_m + (np.arange(self.nx) + 0.5) * self.dx_m

    @cached_property
    def y_centers_m(self) -> np.ndarray:
        """Cell-centre y coordinates, shape ``(ny,)``."""
        return self.y0_m + (np.arange(self.ny) + 0.5) * self.dy_m

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates ``(X, Y)``, each of shape ``(ny, nx)``."""
        return np.meshgrid(self.x_centers_m, self.y_centers_m)

    def contains(self, x_m: float, y_m: float) -> bool:
        return self.x0_m <= x_m <= self.x1_m and self.y0_m <= y_m <= self.y1_m

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """Index ``(i, j)`` of the cell holding a point, clipped to the grid."""
        j = int(np.clip(np.floor((x_m - self.x0_m) / self.dx_m), 0, self.nx - 1))
        i = int(np.clip(np.floor((y_m - self.y0_m) / self.dy_m), 0, self.ny - 1))
        return i, j

    def window(self, x_lo_m: float, x_hi_m: float, y_lo_m: float, y_hi_m: float
               ) -> tuple[slice, slice]:
        """Row and column slices of the cells whose centres lie in a closed rectangle.

        Returns ``(rows, cols)`` such that ``array[rows, cols]`` is the (possibly empty)
        sub-array; the slices never run outside the grid.
        """
        j0 = int(np.ceil((x_lo_m - self.x0_m) / self.dx_m - 0.5))
        j1 = int(np.floor((x_hi_m - self.x0_m) / self.dx_m - 0.5)) + 1
        i0 = int(np.ceil((y_lo_m - self.y0_m) / self.dy_m - 0.5))
        i1 = int(np.floor((y_hi_m - self.y0_m) / self.dy_m - 0.5)) + 1
        j0, j1 = max(j0, 0), min(j1, self.nx)
        i0, i1 = max(i0, 0), min(i1, self.ny)
        return slice(i0, max(i0, i1)), slice(j0, max(j0, j1))


def points_in_polygon(x: np.ndarray, y: np.ndarray, vertices_m: np.ndarray) -> np.ndarray:
    """Even-odd rule point-in-polygon test.

    Parameters
    ----------
    x, y : ndarray
        Query coordinates, any equal shapes.
    vertices_m : ndarray, shape (k, 2)
        Polygon vertices in order (closing edge implied).

    Returns
    -------
    ndarray of bool, the shape of ``x``.
    """
    inside = np.zeros(np.shape(x), dtype=bool)
    xs, ys = vertices_m[:, 0], vertices_m[:, 1]
    k = len(vertices_m)
    for a in range(k):
        b = (a + 1) % k
        xa, ya, xb, yb = xs[a], ys[a], xs[b], ys[b]
        crosses = (ya > y) != (yb > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = xa + (y - ya) * (xb - xa) / (yb - ya)
        inside ^= crosses & (x < x_cross)
    return inside


def zone_clearance_m(x: np.ndarray, y: np.ndarray, vertices_m: np.ndarray) -> np.ndarray:
    """Distance from points to a polygon's boundary, negative inside (even-odd rule).

    Parameters
    ----------
    x, y : ndarray, any equal shapes
    vertices_m : array-like, shape (k, 2), the polygon's corners in order

    Returns
    -------
    ndarray, the shape of ``x``
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    a = np.asarray(vertices_m, dtype=float)
    ab = np.roll(a, -1, axis=0) - a
    px, py = x.reshape(-1, 1), y.reshape(-1, 1)
    # foot of the perpendicular on each edge, clipped to the edge: t in [0, 1]
    t = np.clip(((px - a[:, 0]) * ab[:, 0] + (py - a[:, 1]) * ab[:, 1]) / np.maximum((ab ** 2).sum(1), 1e-300),
                0.0, 1.0)
    d = np.min(np.hypot(a[:, 0] + t * ab[:, 0] - px, a[:, 1] + t * ab[:, 1] - py), axis=1).reshape(x.shape)
    return np.where(points_in_polygon(x, y, a), -d, d)


def polygon_overlaps_rect(vertices_m: np.ndarray, bounds_m: tuple[float, float, float, float]) -> bool:
    """Whether a polygon and a closed rectangle share area (touching edges or corners do not count).

    Parameters
    ----------
    vertices_m : array-like, shape (k, 2), the polygon's corners in order (even-odd rule)
    bounds_m : ``(x_min, x_max, y_min, y_max)`` of the rectangle

    Returns
    -------
    bool
    """
    x0, x1, y0, y1 = bounds_m
    a = np.asarray(vertices_m, dtype=float)
    for (px, py), (qx, qy) in zip(a.tolist(), np.roll(a, -1, axis=0).tolist()):
        # Liang-Barsky: the part t0..t1 of the edge p + t (q - p) inside the rectangle
        t0, t1, dx, dy = 0.0, 1.0, qx - px, qy - py
        for p, q in ((-dx, px - x0), (dx, x1 - px), (-dy, py - y0), (dy, y1 - py)):
            if p == 0.0:
                if q < 0.0:
                    t0, t1 = 1.0, 0.0
            elif p < 0.0:
                t0 = max(t0, q / p)
            else:
                t1 = min(t1, q / p)
        if t0 < t1:
            # a chord of the rectangle is in its interior iff its midpoint is
            mx, my = px + 0.5 * (t0 + t1) * dx, py + 0.5 * (t0 + t1) * dy
            if x0 < mx < x1 and y0 < my < y1:
                return True
    # no edge crosses the open rectangle: it lies wholly inside the polygon or wholly outside
    return bool(points_in_polygon(np.array([(x0 + x1) / 2]), np.array([(y0 + y1) / 2]), a)[0])
