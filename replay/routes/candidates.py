"""Which of a map's routes an agent may be on: route candidates from the map.

A route is a candidate for an agent at (x, y) with heading psi when the
agent's Frenet projection onto the route's centreline (`PathBank.project`)

- lies within `lateral_gate_m` of it (about a lane: |d| <= 2.5 m),
- runs within a heading gate of the centreline's tangent there (wider at low
  speed, where a yaw is noisy; no heading gate when the heading is NaN),
- falls inside the route: s in [-end_margin_m, length + end_margin_m], not on
  the straight extensions a reference path carries beyond its ends.

Routes that share their way so far (the same lanelets up to a fork) are all
candidates: they differ only later.

The search is vectorised over agents and routes. `RouteIndex` rasterises the
map once into square cells: for every cell, the routes passing within the gate
of any point of the cell, with the arc-length range of the route there (one
range per pass: a route that comes back, a U-turn's other leg, gets a second).
A frame's agents look up their cells (one gather over a CSR table), every
(agent, route, range) found is projected in one `PathBank.project` call, the
arc-length hint being the agent's place along the chord of the range (a 1 m
window around it), and the gates keep the candidates. The per-frame route
belief looks its candidates up in a finer table of precomputed projections
instead (raster.py, `frenet_table`) and applies the same gates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.geometry import wrap_angle_rad
from replay.maps import RoadMap
from replay.path_bank import PathBank

CELL_M: Final = 2.0
_FOOT_SLACK_M: Final = 0.5  # a foot point lies within half a vertex spacing of a vertex
_SHARED_M: Final = 0.02  # centrelines this close share a stretch (resampling differs by mm)
_SHARED_RAD: Final = 0.02
_SHARED_JUMP_M: Final = 0.5  # an offset change this large starts a new piece
_SHARED_SPREAD_M: Final = 2.0  # hints on one target further apart: separate projections
_BUILD_CHUNK: Final = 50_000
_GUESS_WINDOW_M: Final = 1.0  # around the chord's guess of s (off by < 0.5 m on the built-in maps)


@dataclass(frozen=True)
class CandidateConfig:
    """The gates. lateral_gate_m: |d| at most (metres; a lane is 3.5 m wide, so
    an agent in the middle of the next lane is no candidate, one changing lanes
    is a candidate of both); heading_gate_rad: |heading - tangent| at most at or
    above slow_speed_mps, heading_gate_slow_rad below it; end_margin_m: how far
    before a route's start or past its end an agent still counts as on it."""

    lateral_gate_m: float = 2.5
    heading_gate_rad: float = 0.8
    heading_gate_slow_rad: float = math.pi / 2
    slow_speed_mps: float = 1.0
    end_margin_m: float = 5.0

    def __post_init__(self) -> None:
        for name in ("lateral_gate_m", "heading_gate_rad", "heading_gate_slow_rad"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CandidateConfig.{name} must be > 0, got {getattr(self, name)}")
        if not (self.slow_speed_mps >= 0 and self.end_margin_m >= 0):
            raise ValueError("CandidateConfig.slow_speed_mps and end_margin_m must be >= 0")


@dataclass(frozen=True, eq=False)
class Pairs:
    """Flat (agent, route) pairs, E of them: agent (E,) the agent's row in the
    query, route (E,) the route's row in the index, s_m / d_m (E,) the Frenet
    projection, heading_error_rad (E,) the agent's heading minus the route's
    tangent at s, wrapped (NaN where the heading is unknown)."""

    agent: IntArray
    route: IntArray
    s_m: FloatArray
    d_m: FloatArray
    heading_error_rad: FloatArray

    def __len__(self) -> int:
        return len(self.agent)

    def take(self, rows: IntArray | BoolArray) -> Pairs:
        return Pairs(
            self.agent[rows],
            self.route[rows],
            self.s_m[rows],
            self.d_m[rows],
            self.heading_error_rad[rows],
        )


def first_per_key(keys: IntArray, cost: FloatArray) -> IntArray:
    """Indices of the lowest-cost entry of each distinct key (ties: the first)."""
    if len(keys) == 0:
        return np.empty(0, dtype=np.int64)
    order = np.lexsort((np.arange(len(keys)), cost, keys))
    sorted_keys = keys[order]
    first = np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]
    return np.asarray(order[first], dtype=np.int64)


class RouteIndex:
    """A map's routes as one path bank plus the cell table of the module docstring."""

    def __init__(self, road_map: RoadMap, config: CandidateConfig = CandidateConfig()) -> None:
        if not road_map.routes:
            raise ValueError(f"map {road_map.name!r} has no routes")
        self.config = config
        self.map_name = road_map.name
        self.route_ids: tuple[str, ...] = tuple(road_map.routes)
        self.row_of: dict[str, int] = {rid: i for i, rid in enumerate(self.route_ids)}
        routes = [road_map.routes[rid] for rid in self.route_ids]
        self.paths = tuple(r.reference_path() for r in routes)
        self.bank = PathBank(self.paths)
        self.length_m: FloatArray = np.array([r.length_m for r in routes])
        self.entry: tuple[str, ...] = tuple(r.entry for r in routes)
        self.exit: tuple[str, ...] = tuple(r.exit for r in routes)
        self._build_heading_lookup()
        self._build_cells()
        self._build_pieces()

    def __len__(self) -> int:
        return len(self.route_ids)

    # ---- tangent heading at (route, s), all routes in one searchsorted ----------

    def _build_heading_lookup(self) -> None:
        span = max(float(p.s_m[-1] - p.s_m[0]) for p in self.paths)
        lo = min(float(p.s_m[0]) for p in self.paths)
        self._key_offset = float(10 ** math.ceil(math.log10(span + abs(lo) + 1000.0)))
        starts, headings, first, last = [], [], [], []
        for row, p in enumerate(self.paths):
            seg = np.diff(p.xy_m, axis=0)
            starts.append(p.s_m[:-1] + row * self._key_offset)
            headings.append(np.arctan2(seg[:, 1], seg[:, 0]))
            first.append(p.s_m[0])
            last.append(p.s_m[-1])
        self._segment_key = np.concatenate(starts)
        self._segment_heading = np.concatenate(headings)
        self._s_first = np.array(first)
        self._s_last = np.array(last)

    def tangent_heading_rad(self, route: IntArray, s_m: FloatArray) -> FloatArray:
        """(E,) direction of each route's centreline at arc length s (the
        extensions' beyond the ends)."""
        s = np.clip(s_m, self._s_first[route], self._s_last[route])
        j = np.searchsorted(self._segment_key, route * self._key_offset + s, side="right") - 1
        return np.asarray(self._segment_heading[j])

    # ---- the cell table -----------------------------------------------------------

    def _build_cells(self) -> None:
        c = self.config
        radius = c.lateral_gate_m + _FOOT_SLACK_M + CELL_M * math.sqrt(0.5)
        reach = int(math.ceil(radius / CELL_M))
        pts, rows, ss = [], [], []
        for row, p in enumerate(self.paths):
            inside = (p.s_m >= -c.end_margin_m) & (p.s_m <= self.length_m[row] + c.end_margin_m)
            pts.append(p.xy_m[inside])
            ss.append(p.s_m[inside])
            rows.append(np.full(int(inside.sum()), row, dtype=np.int64))
        xy = np.concatenate(pts)
        s = np.concatenate(ss)
        route = np.concatenate(rows)
        self._vertex_xy, self._vertex_s, self._vertex_route = xy, s, route
        self._origin = xy.min(axis=0) - (reach + 1) * CELL_M
        top = xy.max(axis=0) + (reach + 1) * CELL_M
        self._nx, self._ny = (int(v) for v in np.ceil((top - self._origin) / CELL_M))
        # every (vertex, cell) with the cell's centre within `radius` of the vertex
        k = np.arange(-reach, reach + 1)
        dx, dy = (a.ravel() for a in np.meshgrid(k, k))
        home = np.floor((xy - self._origin) / CELL_M).astype(np.int64)  # (V, 2)
        ix = home[:, :1] + dx[None, :]
        iy = home[:, 1:] + dy[None, :]
        centre_x = self._origin[0] + (ix + 0.5) * CELL_M
        centre_y = self._origin[1] + (iy + 0.5) * CELL_M
        near = np.hypot(centre_x - xy[:, :1], centre_y - xy[:, 1:]) <= radius
        cell = (iy * self._nx + ix)[near]
        route_v = np.broadcast_to(route[:, None], near.shape)[near]
        s_v = np.broadcast_to(s[:, None], near.shape)[near]
        # one entry per (cell, route, pass): split a route's arc lengths in a cell
        # where they jump by more than a cell's worth of travel (a second pass)
        key = cell * len(self.paths) + route_v
        order = np.lexsort((s_v, key))
        key, s_v = key[order], s_v[order]
        new = np.r_[True, (key[1:] != key[:-1]) | (np.diff(s_v) > 2 * radius + 1.0)]
        start = np.flatnonzero(new)
        entry_key = key[start]
        self._entry_route = np.asarray(entry_key % len(self.paths), dtype=np.int64)
        self._entry_s_lo = s_v[start]
        self._entry_s_hi = np.maximum.reduceat(s_v, start)
        # the chord from the pass's first to its last point: a first guess of s
        lo_xy, _ = self.bank.point_and_heading(self._entry_route, self._entry_s_lo)
        hi_xy, _ = self.bank.point_and_heading(self._entry_route, self._entry_s_hi)
        chord = hi_xy - lo_xy
        self._entry_xy = lo_xy
        self._entry_chord = chord / np.maximum((chord * chord).sum(axis=1), 1e-12)[:, None]
        entry_cell = entry_key // len(self.paths)
        counts = np.bincount(entry_cell, minlength=self._nx * self._ny)
        self._cell_start = np.r_[0, np.cumsum(counts)].astype(np.int64)

    def nearby(self, xy_m: FloatArray) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
        """Every (agent, route, pass) whose cell table entry covers the agent's
        cell: agent (E,), route (E,), s hint (E,) and window (E,) for the projection."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        cell_xy = np.floor((xy - self._origin) / CELL_M)
        inside = np.clip(cell_xy, 0, (self._nx - 1, self._ny - 1))
        ok = (inside == cell_xy).all(axis=1)  # NaN compares unequal: not inside
        cell = np.where(ok, inside[:, 1] * self._nx + inside[:, 0], 0).astype(np.int64)
        first = self._cell_start[cell]
        counts = np.where(ok, self._cell_start[cell + 1] - first, 0)
        total = int(counts.sum())
        agent = np.repeat(np.arange(len(xy)), counts)
        entry = np.repeat(first - np.cumsum(counts) + counts, counts) + np.arange(total)
        lo, hi = self._entry_s_lo[entry], self._entry_s_hi[entry]
        # s guessed on the pass's chord (within 0.5 m of the foot point on the
        # built-in maps), a short window around it
        along = ((xy[agent] - self._entry_xy[entry]) * self._entry_chord[entry]).sum(axis=1)
        hint = lo + np.clip(along, 0.0, 1.0) * (hi - lo)
        return agent, self._entry_route[entry], hint, np.full(total, _GUESS_WINDOW_M)

    # ---- shared stretches ---------------------------------------------------------

    def _build_pieces(self) -> None:
        """Where a route runs on another's centreline (lower row; within
        _SHARED_M and _SHARED_RAD), points on it are projected onto that one:
        one projection per (agent, stretch) instead of one per route. Per route,
        pieces [start, next start) of arc length, each with the route to project
        on and the arc-length offset to it."""
        xy, s, route = self._vertex_xy, self._vertex_s, self._vertex_route
        vertex, other, hint, window = self.nearby(xy)
        lower = other < route[vertex]
        vertex, other, hint, window = vertex[lower], other[lower], hint[lower], window[lower]
        coincide = np.zeros(len(vertex), dtype=bool)
        s_other = np.zeros(len(vertex))
        own_heading = self.tangent_heading_rad(route, s + 1e-9)
        for lo in range(0, len(vertex), _BUILD_CHUNK):
            part = slice(lo, lo + _BUILD_CHUNK)
            sq, dq = self.bank.project(other[part], xy[vertex[part]], hint[part], window[part])
            err = wrap_angle_rad(
                own_heading[vertex[part]] - self.tangent_heading_rad(other[part], sq)
            )
            inside = (sq >= -self.config.end_margin_m) & (
                sq <= self.length_m[other[part]] + self.config.end_margin_m
            )
            coincide[part] = (np.abs(dq) <= _SHARED_M) & (np.abs(err) <= _SHARED_RAD) & inside
            s_other[part] = sq
        # per vertex: the lowest coinciding route, else itself
        target = route.copy()
        offset = np.zeros(len(route))
        pick = first_per_key(vertex[coincide], other[coincide].astype(np.float64))
        chosen = np.flatnonzero(coincide)[pick]
        target[vertex[chosen]] = other[chosen]
        offset[vertex[chosen]] = s_other[chosen] - s[vertex[chosen]]
        # pieces: runs of vertices of a route with one target and offset
        same_route = np.r_[False, route[1:] == route[:-1]]
        same = (
            same_route
            & np.r_[False, target[1:] == target[:-1]]
            & np.r_[False, np.abs(np.diff(offset)) < _SHARED_JUMP_M]
        )
        start = np.flatnonzero(~same)
        piece_s = s[start].copy()
        piece_s[~same_route[start]] = -np.inf  # a route's first piece reaches back
        self._piece_key = np.where(
            np.isfinite(piece_s), route[start] * self._key_offset + piece_s,
            route[start] * self._key_offset - 0.5 * self._key_offset,
        )  # fmt: skip
        self._piece_target = target[start]
        self._piece_offset = np.add.reduceat(offset, start) / np.diff(np.r_[start, len(route)])
        self.shared_share = float(np.mean(target != route))  # of route vertices, for reports

    def _piece(self, route: IntArray, s_m: FloatArray) -> tuple[IntArray, FloatArray]:
        """The route to project on and the arc length on it, per (route, s)."""
        s = np.clip(s_m, self._s_first[route], self._s_last[route])
        j = np.searchsorted(self._piece_key, route * self._key_offset + s, side="right") - 1
        return self._piece_target[j], self._piece_offset[j]

    def shared_tangent_heading_rad(
        self, route: IntArray, s_m: FloatArray, ahead_m: float = 0.0
    ) -> FloatArray:
        """(E,) the centreline's direction ahead_m past (route, s) on the stretch's
        lowest route (`_build_pieces`): what `project` measures heading errors
        against, so routes sharing the stretch get the same value."""
        target, offset = self._piece(route, s_m)
        return self.tangent_heading_rad(target, s_m + offset + ahead_m)

    # ---- projection and gates -------------------------------------------------------

    def project(
        self,
        agent: IntArray,
        route: IntArray,
        xy_m: FloatArray,
        heading_rad: FloatArray,
        s_hint_m: FloatArray,
        window_m: FloatArray,
    ) -> Pairs:
        """The pairs' Frenet coordinates and heading errors (xy_m and heading_rad
        are per agent: (N, 2) and (N,)). Pairs of one agent on routes that share
        the stretch there are projected once, onto the stretch's lowest route;
        all in one PathBank.project call."""
        if len(agent) == 0:
            empty = np.empty(0)
            return Pairs(agent, route, empty, empty.copy(), empty.copy())
        target, offset = self._piece(route, s_hint_m)
        hint = s_hint_m + offset
        # one projection per (agent, target, place): sorted by key, then hint
        key = agent * len(self) + target
        order = np.lexsort((hint, key))
        k, h = key[order], hint[order]
        lead = np.empty(len(k), dtype=bool)
        lead[0] = True
        lead[1:] = (k[1:] != k[:-1]) | (h[1:] - h[:-1] > _SHARED_SPREAD_M)
        group = np.cumsum(lead) - 1
        rep = order[lead]
        spread = np.maximum.reduceat(h, np.flatnonzero(lead)) - h[lead]
        win = np.maximum.reduceat(window_m[order], np.flatnonzero(lead)) + spread
        s_rep, d_rep = self.bank.project(target[rep], xy_m[agent[rep]], h[lead], win)
        err_rep = wrap_angle_rad(
            heading_rad[agent[rep]] - self.tangent_heading_rad(target[rep], s_rep)
        )
        of = np.empty(len(agent), dtype=np.int64)
        of[order] = group
        s = s_rep[of] - offset
        return Pairs(agent, route, s, d_rep[of], np.asarray(err_rep, dtype=np.float64)[of])

    def gate(self, pairs: Pairs, speed_mps: FloatArray) -> BoolArray:
        """(E,) which pairs pass the gates (module docstring); speed_mps per agent."""
        c = self.config
        slow = ~(speed_mps[pairs.agent] >= c.slow_speed_mps)  # NaN: slow
        heading_gate = np.where(slow, c.heading_gate_slow_rad, c.heading_gate_rad)
        err = pairs.heading_error_rad
        heading_ok = np.isnan(err) | (np.abs(err) <= heading_gate)
        inside = (pairs.s_m >= -c.end_margin_m) & (
            pairs.s_m <= self.length_m[pairs.route] + c.end_margin_m
        )
        return np.asarray((np.abs(pairs.d_m) <= c.lateral_gate_m) & heading_ok & inside)

    def candidates(
        self,
        xy_m: FloatArray,
        heading_rad: FloatArray | None = None,
        speed_mps: FloatArray | None = None,
    ) -> Pairs:
        """Every agent's candidate routes, without history: (agent, route) pairs
        ordered by agent, then route row; one per (agent, route) (the nearest
        pass where a route comes by twice). heading_rad (N,) NaN or None:
        unknown; speed_mps (N,) None: moving."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        n = len(xy)
        heading = np.full(n, np.nan) if heading_rad is None else np.asarray(heading_rad, float)
        speed = np.full(n, np.inf) if speed_mps is None else np.asarray(speed_mps, float)
        agent, route, hint, window = self.nearby(xy)
        pairs = self.project(agent, route, xy, heading, hint, window)
        pairs = pairs.take(self.gate(pairs, speed))
        keep = first_per_key(pairs.agent * len(self) + pairs.route, np.abs(pairs.d_m))
        return pairs.take(np.sort(keep))

    def candidate_ids(
        self,
        xy_m: FloatArray,
        heading_rad: FloatArray | None = None,
        speed_mps: FloatArray | None = None,
    ) -> list[list[str]]:
        """Per agent, the ids of its candidate routes (map order)."""
        pairs = self.candidates(xy_m, heading_rad, speed_mps)
        out: list[list[str]] = [[] for _ in range(len(np.asarray(xy_m).reshape(-1, 2)))]
        for a, r in zip(pairs.agent.tolist(), pairs.route.tolist()):
            out[a].append(self.route_ids[r])
        return out
