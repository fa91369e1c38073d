"""Many reference paths at once: points on different paths projected and
evaluated in one vectorised call.

`ReferencePath.project` and `.point` work on one path; a frame of the service
has its agents on dozens of paths, and a call per path costs more in Python
than the arithmetic. A bank concatenates the segments of its paths into flat
arrays (path p owns segments [offset_p, offset_p + n_p)), and every method takes
`which` (N,), the bank row of each point's path. The results equal the
per-path methods' (the same formulas, element by element; tests compare them):

- `project`: the nearest foot point among a path's segments, the first and
  last segments being rays; with an arc-length hint only the segments that can
  hold a foot point within the window are searched (as ReferencePath.project
  narrows its search) and only foot points within the window count; with a
  heading hint only segments running within 90 degrees of it; a point left
  with no candidate takes the nearest on its whole path.
- `point_and_heading`: world position (on the centre line, or at a lateral
  offset) and direction at arc lengths, end segments extrapolated.

The segment lookups are one np.searchsorted over every path's vertices at
once: path p's arc lengths shifted by p times a power of two longer than any
of the bank's paths, each query clipped to just outside its path's range and
shifted the same way. The shift rounds arc lengths to the float64 resolution
of the shifted range (1.5e-11 m for 64 paths under 1 km), so a query that
close to a vertex (but not on it) may fall on the vertex's other side, where
both segments give the same point; everything else is one array operation
over all points.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.geometry import ReferencePath


class PathBank:
    """The paths, in bank row order, and their segments as flat arrays."""

    def __init__(self, paths: Sequence[ReferencePath]) -> None:
        self.paths = tuple(paths)
        if not self.paths:
            raise ValueError("a path bank needs at least one path")
        self._row = {id(p): i for i, p in enumerate(self.paths)}
        if len(self._row) != len(self.paths):
            raise ValueError("a path bank holds each path object once")
        count = np.array([len(p.s_m) - 1 for p in self.paths], dtype=np.int64)
        self.segment_count: IntArray = count
        self.segment_offset: IntArray = np.r_[0, np.cumsum(count)[:-1]].astype(np.int64)
        self._start = np.concatenate([p.xy_m[:-1] for p in self.paths])  # (S, 2)
        segment = np.concatenate([np.diff(p.xy_m, axis=0) for p in self.paths])
        # unit tangents, as ReferencePath computes them (the same bits)
        self._tangent = segment / np.hypot(segment[:, 0], segment[:, 1])[:, None]
        self._s_start = np.concatenate([p.s_m[:-1] for p in self.paths])
        length = np.concatenate([np.diff(p.s_m) for p in self.paths])
        self._lo = np.zeros_like(length)
        self._hi = length
        self._lo[self.segment_offset] = -np.inf  # the end segments are rays
        self._hi[self.segment_offset + count - 1] = np.inf
        # every path's vertices in one sorted array (module docstring)
        self._vertex_offset = self.segment_offset + np.arange(len(self.paths))
        self._s_first = np.array([p.s_m[0] for p in self.paths])
        self._s_last = np.array([p.s_m[-1] for p in self.paths])
        spacing_m = 2.0 ** np.ceil(np.log2(np.max(self._s_last - self._s_first) + 4.0))
        self._shift = np.arange(len(self.paths)) * spacing_m - self._s_first + 2.0
        self._shifted_s = np.concatenate([p.s_m + c for p, c in zip(self.paths, self._shift)])

    @classmethod
    def of(cls, paths: Sequence[ReferencePath]) -> tuple[PathBank, IntArray]:
        """A bank of the distinct path objects in `paths` (first-seen order) and
        (len(paths),) the bank row of each entry."""
        distinct: dict[int, ReferencePath] = {}
        for p in paths:
            distinct.setdefault(id(p), p)
        bank = cls(list(distinct.values()))
        return bank, bank.rows(paths)

    def __len__(self) -> int:
        return len(self.paths)

    def rows(self, paths: Sequence[ReferencePath]) -> IntArray:
        """(len(paths),) bank row of each path (they must be in the bank)."""
        try:
            return np.array([self._row[id(p)] for p in paths], dtype=np.int64)
        except KeyError:
            missing = next(p for p in paths if id(p) not in self._row)
            raise ValueError(f"path {missing.path_id!r} is not in the bank") from None

    # ---- segment lookups ----------------------------------------------------------

    def _searchsorted(
        self, which: IntArray, queries: Sequence[tuple[FloatArray, str]]
    ) -> list[IntArray]:
        """np.searchsorted(path.s_m, s, side) of each row's path, for each (s (N,
        ...), side) of `queries`: one search of the shifted vertices (module
        docstring)."""
        out = []
        for s, side in queries:
            shape = (len(which),) + (1,) * (s.ndim - 1)
            first = self._s_first[which].reshape(shape)
            last = self._s_last[which].reshape(shape)
            shifted = self._shift[which].reshape(shape) + np.clip(s, first - 1.0, last + 1.0)
            found = np.searchsorted(self._shifted_s, shifted, side=side)  # type: ignore[call-overload]
            out.append(found - self._vertex_offset[which].reshape(shape))
        return out

    def _segment(self, which: IntArray, s_m: FloatArray) -> IntArray:
        """Flat index of the segment holding each arc length (clipped to the
        path's first and last: ReferencePath._segment_index)."""
        local = self._searchsorted(which, [(s_m, "right")])[0] - 1
        last = (self.segment_count[which] - 1).reshape(which.shape + (1,) * (s_m.ndim - 1))
        offset = self.segment_offset[which].reshape(last.shape)
        return offset + np.clip(local, 0, last)

    # ---- evaluation ---------------------------------------------------------------

    def point_and_heading(
        self, which: IntArray, s_m: FloatArray, d_m: FloatArray | float = 0.0
    ) -> tuple[FloatArray, FloatArray]:
        """(N, ..., 2) world position of each row's path at arc lengths s_m
        (N, ...) and lateral offsets d_m (left +), and (N, ...) the path's
        direction there (its segment's): ReferencePath.point and .heading_rad,
        from one segment lookup."""
        s = np.asarray(s_m, dtype=np.float64)
        d = np.asarray(d_m, dtype=np.float64)
        j = self._segment(np.asarray(which), s)
        t = self._tangent[j]
        point = self._start[j] + (s - self._s_start[j])[..., None] * t
        if d.ndim or d != 0.0:  # off the path: along the left normal
            point = point + d[..., None] * np.stack([-t[..., 1], t[..., 0]], axis=-1)
        return point, np.arctan2(t[..., 1], t[..., 0])

    def carried(
        self,
        which: IntArray,
        xy_m: FloatArray,
        distance_m: FloatArray,
        s_hint_m: FloatArray | None = None,
        window_m: FloatArray | float = 0.0,
    ) -> FloatArray:
        """(N, T, 2) each of the points xy_m (N, 2) carried along its row's path
        by distance_m (N, T) at the lateral offset it has now (its Frenet
        projection, with the optional hints of `project`)."""
        s, d = self.project(which, xy_m, s_hint_m, window_m)
        point, _ = self.point_and_heading(which, s[:, None] + distance_m, d[:, None])
        return point

    # ---- projection ---------------------------------------------------------------

    def project(
        self,
        which: IntArray,
        xy_m: FloatArray,
        s_hint_m: FloatArray | None = None,
        window_m: FloatArray | float = 0.0,
        heading_hint_rad: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Frenet (s, d), each (N,), of (N, 2) points on their rows' paths.
        s_hint_m (N,) with window_m (N,) or scalar, and heading_hint_rad (N,):
        optional, NaN entries meaning no hint (module docstring)."""
        which = np.asarray(which, dtype=np.int64)
        p = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        n = len(p)
        if n == 0:
            return np.empty(0), np.empty(0)
        first = np.zeros(n, dtype=np.int64)  # local segment range searched: [first, stop)
        stop = self.segment_count[which].copy()
        hint = np.full(n, np.nan) if s_hint_m is None else np.asarray(s_hint_m, dtype=np.float64)
        win = np.broadcast_to(np.asarray(window_m, dtype=np.float64), (n,))
        hinted = np.isfinite(hint)
        if hinted.any():
            lo = np.where(hinted, hint - win, 0.0)
            hi = np.where(hinted, hint + win, 0.0)
            after_lo, before_hi = self._searchsorted(which, [(lo, "right"), (hi, "left")])
            narrow_first = np.maximum(after_lo - 1, 0)
            narrow_stop = np.minimum(before_hi + 1, stop)
            narrow = hinted & (narrow_stop > narrow_first)
            first = np.where(narrow, narrow_first, first)
            stop = np.where(narrow, narrow_stop, stop)
        s, d, none_left = self._nearest(which, p, first, stop, hint, win, heading_hint_rad)
        if none_left.any():  # no candidate within the hints: the nearest on the whole path
            rows = np.flatnonzero(none_left)
            whole = self.segment_count[which[rows]]
            s[rows], d[rows], _ = self._nearest(
                which[rows], p[rows], np.zeros(len(rows), dtype=np.int64), whole, None, None, None
            )
        return s, d

    def _nearest(
        self,
        which: IntArray,
        p: FloatArray,
        first: IntArray,
        stop: IntArray,
        hint: FloatArray | None,
        win: FloatArray | None,
        heading_rad: FloatArray | None,
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """The nearest foot point of each point among its local segments
        [first, stop) not excluded by its hints; and where every one of them is
        excluded (none_left), the nearest among them all."""
        width = int((stop - first).max())
        k = np.arange(width)
        present = k[None, :] < (stop - first)[:, None]  # (N, K)
        j = np.where(present, (self.segment_offset[which] + first)[:, None] + k, 0)
        t = self._tangent[j]  # (N, K, 2)
        w = p[:, None, :] - self._start[j]
        tau = np.clip(np.einsum("nsk,nsk->ns", w, t), self._lo[j], self._hi[j])
        offset = w - tau[..., None] * t
        dist2 = np.einsum("nsk,nsk->ns", offset, offset)
        s_cand = self._s_start[j] + tau
        excluded = ~present
        if hint is not None and win is not None:
            excluded |= np.abs(s_cand - hint[:, None]) > win[:, None]
        if heading_rad is not None:
            heading = np.asarray(heading_rad, dtype=np.float64)
            direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (N, 2)
            against = np.einsum("nsk,nk->ns", t, direction) <= 0.0
            excluded |= against & np.isfinite(heading)[:, None]
        none_left: BoolArray = np.asarray(excluded.all(axis=1))
        dist2 = np.where(excluded & ~none_left[:, None] | ~present, np.inf, dist2)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(p))
        s = s_cand[rows, best]
        tb, wb = t[rows, best], w[rows, best]
        cross = tb[:, 0] * wb[:, 1] - tb[:, 1] * wb[:, 0]
        d = np.sign(cross) * np.sqrt(dist2[rows, best])
        return s, d, none_left
