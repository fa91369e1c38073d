"""Where a map's routes run together: a table built once per map, so that
grouping an agent's routes into ways (ways.py) is a lookup per frame.

For every route q, points every SAMPLE_STEP_M along its centreline (from
end_margin_m before its start to end_margin_m past its end, the span of the
route belief's candidates) are looked up in the map's Frenet table
(raster.py, `frenet_table`): every other route r whose centreline passes
within WAY_TOLERANCE_M of the point, running within HEADING_TOLERANCE_RAD of
q's direction there, is *with* q at that point. The consecutive points at
which r is with q make one stretch [lo, hi] of q's arc length; the table
keeps, per ordered pair (q, r), its stretches, sorted by (pair, lo), as one
array of keys for a single searchsorted per query.

`RunTogether.runs_with(q, r, s_m, until_m)`: route r is with q at every
sample of q's arc lengths [s_m, until_m] (the span clipped to q's sampled
end: past an exit there is nothing to compare). Two lanes side by side (3.5
m apart) are never together; routes sharing lanelets are, up to their fork,
to within a sample step (about 0.4 m of it at a 1 m step: where the
centrelines part by WAY_TOLERANCE_M). The Frenet table's d is off the exact
projection by a few centimetres (raster.py).

Size: one key per stretch; a roundabout of 16 routes has a few hundred.
Building it looks up every route's samples once (a fraction of the Frenet
table's own build), in chunks of routes so that a map of thousands of routes
needs no more memory than a chunk's lookups.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.routes.raster import frenet_table, per_index

if TYPE_CHECKING:
    from replay.routes.candidates import RouteIndex

WAY_TOLERANCE_M: Final = 1.0
HEADING_TOLERANCE_RAD: Final = math.pi / 4
SAMPLE_STEP_M: Final = 1.0
_CHUNK_POINTS: Final = 20_000  # route samples looked up at once


class RunTogether:
    """The table of the module docstring for one RouteIndex."""

    def __init__(self, index: RouteIndex, step_m: float = SAMPLE_STEP_M) -> None:
        if not step_m > 0:
            raise ValueError(f"RunTogether: step_m must be > 0, got {step_m}")
        self.step_m = float(step_m)
        self.routes = len(index)
        margin = index.config.end_margin_m
        raster = frenet_table(index)
        self._first_s = -margin  # every route's first sample
        samples = [np.arange(-margin, length + margin + 1e-9, step_m) for length in index.length_m]
        self._last_s: FloatArray = np.array([s[-1] for s in samples])  # each route's last
        pair_parts, lo_parts, hi_parts = [], [], []
        q = 0
        while q < self.routes:
            # a chunk of whole routes, about _CHUNK_POINTS samples
            stop, points = q, 0
            while stop < self.routes and (
                stop == q or points + len(samples[stop]) <= _CHUNK_POINTS
            ):
                points += len(samples[stop])
                stop += 1
            s = np.concatenate(samples[q:stop])
            route = np.repeat(np.arange(q, stop), [len(samples[i]) for i in range(q, stop)])
            xy, heading = index.bank.point_and_heading(route, s)
            point, other, _, d, error = raster.lookup(xy, heading)
            with_q = (
                (other != route[point])
                & (np.abs(d) <= WAY_TOLERANCE_M)
                & (np.abs(error) <= HEADING_TOLERANCE_RAD)
            )
            point, other = point[with_q], other[with_q]
            # one (point, other) per pair: a route passing twice keeps one
            key = np.unique(point * self.routes + other)
            point, other = key // self.routes, key % self.routes
            pair = route[point] * self.routes + other
            order = np.lexsort((point, pair))  # by pair, then along q
            pair, point = pair[order], point[order]
            new = np.ones(len(pair), dtype=bool)  # a stretch starts here
            new[1:] = (pair[1:] != pair[:-1]) | (np.diff(point) != 1)
            start = np.flatnonzero(new)
            end = np.append(start[1:], len(point))[: len(start)] - 1
            pair_parts.append(pair[start])
            lo_parts.append(s[point[start]])
            hi_parts.append(s[point[end]])
            q = stop
        self._pair: IntArray = np.concatenate(pair_parts).astype(np.int64)
        self._hi: FloatArray = np.concatenate(hi_parts)
        # keys: pair x offset + (lo - the first sample), rising: the chunks come
        # by q, each sorted by (pair = q x routes + r, lo)
        span = float(np.max(self._last_s - self._first_s, initial=0.0)) + 2 * step_m
        self._offset = float(10 ** math.ceil(math.log10(span + 1.0)))
        self._key: FloatArray = self._pair * self._offset + (
            np.concatenate(lo_parts) - self._first_s
        )

    def __len__(self) -> int:
        """Stretches."""
        return len(self._key)

    def runs_with(
        self, q: IntArray, r: IntArray, s_m: FloatArray, until_m: FloatArray
    ) -> BoolArray:
        """(E,) route r[e] is with route q[e] at every sample of q's arc lengths
        [s_m, until_m] (module docstring), each clipped to q's samples; r == q
        runs with itself."""
        q = np.asarray(q, dtype=np.int64)
        r = np.asarray(r, dtype=np.int64)
        if not len(self._key):
            return np.asarray(q == r, dtype=bool)
        half = 0.5 * self.step_m
        last = self._last_s[q]
        s = np.clip(np.asarray(s_m, dtype=np.float64), self._first_s, last)
        until = np.clip(np.asarray(until_m, dtype=np.float64), s, last)
        pair = q * self.routes + r
        # the stretch of the pair starting last at or before s (to within a half step)
        key = pair * self._offset + (s - self._first_s) + half
        j = np.maximum(np.searchsorted(self._key, key, side="right") - 1, 0)
        found = (self._pair[j] == pair) & (self._hi[j] + half >= until)
        return np.asarray(found | (q == r), dtype=bool)


together_table: Callable[[RouteIndex], RunTogether] = per_index(RunTogether)
"""The index's table of where its routes run together (raster.per_index: one per map)."""
