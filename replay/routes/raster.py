"""Frenet coordinates by table lookup: a map's routes rasterised once, for the
per-frame route belief.

`RouteIndex.project` finds each (agent, route) foot point by searching the
route's segments; for a frame of 50 agents with ~6 candidates each that is a
few hundred small searches, most of a millisecond in numpy calls alone. The
belief needs every candidate of every agent every frame, so it looks them up
in a table instead:

- the map is cut into square cells of `cell_m` (1 m); for every cell and
  every pass of a route within reach of the candidate gates (|d| up to the
  lateral gate plus half the cell's diagonal, s up to the end margin plus the
  diagonal), the cell centre c is projected exactly once, at build time
  (`RouteIndex.project`, so routes sharing a stretch hold the same bits and
  tie exactly), giving s_c, d_c, the tangent direction h_c and the curvature
  kappa_c there;
- a point p in the cell (|p - c| <= 0.71 m) is then, linear in p - c with
  the curvature's first-order terms,
      ds = (p - c) . t_c,   dd = (p - c) . n_c   (t_c, n_c: tangent, left normal)
      s = s_c + ds / (1 - kappa_c d_c),   d = d_c + dd,
      tangent heading = h_c + kappa_c (s - s_c),
  off the exact projection by at most about 0.13 m in s and 0.03 m in d on
  the built-in maps (p99 4 cm and 1 cm; a test compares them), where the
  belief's lateral sigma is 0.7 m.

A frame is then one gather over the table (a dense grid of cells, each
holding its entries' range) and one einsum over the pairs found: no
per-route search, no arc-length hints to carry from frame to frame. The gates
(`RouteIndex.gate`) are applied by the caller. Memory: one entry per (cell,
route, pass), about 6 routes per cell on a roundabout's shared circle (5 000
to 40 000 entries for the built-in and latency maps, 80 bytes each), and 8
bytes per cell of the map's bounding box.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Callable
from typing import TYPE_CHECKING, Final, TypeVar

import numpy as np

from replay.arrays import FloatArray, IntArray
from replay.geometry import PATH_SPACING_M, wrap_angle_rad

if TYPE_CHECKING:
    from replay.routes.candidates import RouteIndex

RASTER_CELL_M: Final = 1.0
_CURVATURE_STEP_M: Final = 0.5  # kappa from the tangent's turn over +-this
_BUILD_CHUNK: Final = 40_000
T = TypeVar("T")


class FrenetRaster:
    """The table of the module docstring, for one RouteIndex."""

    def __init__(self, index: RouteIndex, cell_m: float = RASTER_CELL_M) -> None:
        if not cell_m > 0:
            raise ValueError(f"FrenetRaster: cell_m must be > 0, got {cell_m}")
        self.cell_m = float(cell_m)
        cfg = index.config
        half_diagonal = self.cell_m * math.sqrt(0.5)
        lateral_reach = cfg.lateral_gate_m + half_diagonal
        # every `stride`-th vertex (about a cell apart): a cell centre within
        # lateral_reach of a centreline is within `radius` of one of them
        stride = max(1, int(self.cell_m / PATH_SPACING_M))
        radius = lateral_reach + 0.5 * stride * PATH_SPACING_M + 1e-6
        reach = int(math.ceil(radius / self.cell_m))
        xy, s, route = [], [], []
        for row, p in enumerate(index.paths):
            margin = cfg.end_margin_m + radius
            kept = np.flatnonzero((p.s_m >= -margin) & (p.s_m <= index.length_m[row] + margin))
            inside = np.zeros(len(p.s_m), dtype=bool)
            inside[kept[::stride]] = True
            inside[kept[-1:]] = True  # the last one too
            xy.append(p.xy_m[inside])
            s.append(p.s_m[inside])
            route.append(np.full(int(inside.sum()), row, dtype=np.int64))
        v_xy, v_s, v_route = np.concatenate(xy), np.concatenate(s), np.concatenate(route)
        self._origin = v_xy.min(axis=0) - (reach + 1) * self.cell_m
        top = v_xy.max(axis=0) + (reach + 1) * self.cell_m
        self._nx = int(np.ceil((top[0] - self._origin[0]) / self.cell_m))
        # (cell, route, pass) near each vertex: the cell centres within radius of it
        k = np.arange(-reach, reach + 1)
        dx, dy = (a.ravel() for a in np.meshgrid(k, k))
        home = np.floor((v_xy - self._origin) / self.cell_m).astype(np.int64)
        ix, iy = home[:, :1] + dx[None, :], home[:, 1:] + dy[None, :]
        cx = self._origin[0] + (ix + 0.5) * self.cell_m
        cy = self._origin[1] + (iy + 0.5) * self.cell_m
        near = np.hypot(cx - v_xy[:, :1], cy - v_xy[:, 1:]) <= radius
        cell = (iy * self._nx + ix)[near]
        r_v = np.broadcast_to(v_route[:, None], near.shape)[near]
        s_v = np.broadcast_to(v_s[:, None], near.shape)[near]
        key = cell * len(index) + r_v
        # vertices come by route, then s: a stable sort by key keeps s rising
        order = np.argsort(key, kind="stable")
        key, s_v = key[order], s_v[order]
        # a route's arc lengths jumping within one cell: a second pass (a loop)
        new = np.r_[True, (key[1:] != key[:-1]) | (np.diff(s_v) > 2 * radius + 1.0)]
        start = np.flatnonzero(new)
        s_lo, s_hi = s_v[start], np.maximum.reduceat(s_v, start)
        e_cell, e_route = key[start] // len(index), key[start] % len(index)
        # projected per cell: the entries of one cell on routes sharing a stretch
        # are one projection (RouteIndex.project groups them)
        cells, cell_of = np.unique(e_cell, return_inverse=True)
        cell_xy = self._origin + self._centre(cells)
        unknown = np.full(len(cells), np.nan)
        e_s, e_d, e_h = np.empty(len(start)), np.empty(len(start)), np.empty(len(start))
        for lo in range(0, len(start), _BUILD_CHUNK):
            part = slice(lo, lo + _BUILD_CHUNK)
            pairs = index.project(
                cell_of[part],
                e_route[part],
                cell_xy,
                unknown,
                0.5 * (s_lo[part] + s_hi[part]),
                0.5 * (s_hi[part] - s_lo[part]) + radius,
            )
            e_s[part], e_d[part] = pairs.s_m, pairs.d_m
            e_h[part] = index.shared_tangent_heading_rad(e_route[part], pairs.s_m)
        keep = (np.abs(e_d) <= lateral_reach) & (
            (e_s >= -cfg.end_margin_m - 2 * half_diagonal)
            & (e_s <= index.length_m[e_route] + cfg.end_margin_m + 2 * half_diagonal)
        )
        e_cell, e_route, e_s, e_d, e_h = (a[keep] for a in (e_cell, e_route, e_s, e_d, e_h))
        ahead = index.shared_tangent_heading_rad(e_route, e_s, _CURVATURE_STEP_M)
        behind = index.shared_tangent_heading_rad(e_route, e_s, -_CURVATURE_STEP_M)
        kappa = wrap_angle_rad(ahead - behind) / (2 * _CURVATURE_STEP_M)
        # 1 / (1 - kappa d): bounded where a centre lies near the centre of curvature
        stretch = 1.0 / np.maximum(1.0 - kappa * e_d, 0.2)
        order = np.argsort(e_cell, kind="stable")  # by cell, then route row
        e_cell, e_route, e_s, e_d, e_h, kappa, stretch = (
            v[order] for v in (e_cell, e_route, e_s, e_d, e_h, kappa, stretch)
        )
        ny = int(e_cell.max()) // self._nx + 2  # the top row of cells stays empty
        counts = np.bincount(e_cell, minlength=self._nx * ny)
        self._last_cell = np.array([self._nx - 1, ny - 1], dtype=np.float64)
        self._cell_stride = np.array([1, self._nx], dtype=np.int64)
        self._cell_start = np.r_[0, np.cumsum(counts)].astype(np.int64)
        self._route: IntArray = np.asarray(e_route, dtype=np.int64)
        # the linear model per entry in coordinates relative to the origin:
        # (s, d, tangent heading) = C @ (1, x, y) (module docstring, expanded)
        cx, cy = self._centre(np.asarray(e_cell, dtype=np.int64)).T
        tx, ty = np.cos(e_h), np.sin(e_h)
        centre_along = (cx * tx + cy * ty) * stretch
        coefficients = np.empty((len(e_cell), 3, 3))
        coefficients[:, 0] = np.stack([e_s - centre_along, tx * stretch, ty * stretch], axis=1)
        coefficients[:, 1] = np.stack([e_d - (cy * tx - cx * ty), -ty, tx], axis=1)
        coefficients[:, 2] = np.stack(
            [e_h - kappa * centre_along, kappa * tx * stretch, kappa * ty * stretch], axis=1
        )
        self._coefficients = coefficients

    def _centre(self, cell: IntArray) -> FloatArray:
        """(C, 2) the cells' centres relative to the grid's origin."""
        return np.stack([cell % self._nx + 0.5, cell // self._nx + 0.5], axis=1) * self.cell_m

    def __len__(self) -> int:
        """Entries: (cell, route, pass)."""
        return len(self._route)

    def lookup(
        self, xy_m: FloatArray, heading_rad: FloatArray
    ) -> tuple[IntArray, IntArray, FloatArray, FloatArray, FloatArray]:
        """Every (agent, route, pass) of the agents' cells, by agent, then route
        row: agent, route (E,), and s_m, d_m, heading error (NaN where the
        heading is) (E,), ungated: the fields of a candidates.Pairs."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2) - self._origin
        # off the grid falls on its empty border, NaN (fmax ignores it) on cell 0
        grid = np.fmin(np.fmax(np.floor(xy / self.cell_m), 0.0), self._last_cell)
        cell = grid.astype(np.int64) @ self._cell_stride
        first = self._cell_start[cell]
        counts = self._cell_start[cell + 1] - first
        agent = np.repeat(np.arange(len(xy)), counts)
        entry = np.repeat(first - np.cumsum(counts) + counts, counts) + np.arange(len(agent))
        point = np.ones((len(agent), 3))
        point[:, 1:] = xy.take(agent, axis=0)
        s, d, tangent = np.einsum("pij,pj->ip", self._coefficients.take(entry, axis=0), point)
        heading = np.asarray(heading_rad, dtype=np.float64).reshape(len(xy)).take(agent)
        error = wrap_angle_rad(heading - tangent)
        return agent, self._route[entry], s, d, np.asarray(error, dtype=np.float64)


def per_index(build: Callable[[RouteIndex], T]) -> Callable[[RouteIndex], T]:
    """`build(index)` kept per RouteIndex: built on the first call and kept
    while the index lives (one per map, whatever number of users it has)."""
    tables: weakref.WeakKeyDictionary[RouteIndex, T] = weakref.WeakKeyDictionary()
    lock = threading.Lock()

    def table(index: RouteIndex) -> T:
        with lock:
            found = tables.get(index)
            if found is None:
                found = tables[index] = build(index)
            return found

    return table


frenet_table: Callable[[RouteIndex], FrenetRaster] = per_index(FrenetRaster)
"""The index's Frenet table (per_index: one per map)."""
