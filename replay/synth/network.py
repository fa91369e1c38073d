"""How the routes of a map relate to each other, worked out from their centrelines.

Every route is resampled on a uniform arc-length grid (step h close to
`GRID_STEP_M`). For every ordered pair of routes (i, j) and every grid point k of
route j, the point is projected onto route i (nearest vertex, refined along its
tangent): `proj_s_m[j, i, k]`, `proj_d_m[j, i, k]` (signed, left of i positive)
and the cosine / sine of the heading of j relative to i. The simulator looks
these tables up to ask "is that vehicle in my lane, and how far ahead?" without
any per-vehicle geometry in the hot loop.

Conflict zones. Along route i, the points whose distance to route j's centreline
is below `ZONE_DISTANCE_M` form runs. A run that begins at the start of both
routes is a shared entry lane (ordinary car following; a later divergence needs
no rule). The first other run is the conflict zone of (i, j): [zone_start,
zone_end] on i. Inside it, the first point where the centrelines run together
(within `SHARED_DISTANCE_M`, in the same direction, for at least `SHARED_MIN_M`)
is the merge point: the paths become one lane there. A zone without one is a
crossing. A vehicle has cleared the zone once its rear passes `clear_s_m` =
zone_end for a crossing, merge point + `MERGE_CLEAR_M` for a merge (after that
it is an ordinary leader in the shared lane).

Priorities. Route i yields to route j at a zone when i has a yield point at most
`PRIORITY_REACH_M` before it and j has none that is closer to its own side of
the zone (a roundabout entry gives way to the circle, whose traffic passed its
own entry further back; a ramp gives way to the main road). Stop lines
(all-way stop) are handled by arrival order instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.geometry import arc_length_m
from replay.maps import RoadMap, Route

GRID_STEP_M: Final = 0.5
ZONE_DISTANCE_M: Final = 3.0  # centrelines closer than this: bodies may touch
SHARED_DISTANCE_M: Final = 0.5  # centrelines closer than this: one lane
SHARED_MIN_M: Final = 4.0  # ... for at least this long, in the same direction
SHARED_MIN_COS: Final = 0.9
MERGE_CLEAR_M: Final = 2.0
PRIORITY_REACH_M: Final = 30.0
CURVATURE_SMOOTHING_M: Final = 1.5
MAX_ZONES: Final = 3  # two U-turns at a roundabout meet twice


def polyline_at(xy_m: FloatArray, s_m: FloatArray) -> FloatArray:
    """(Q, 2) points at arc lengths s (Q,) along a (P, 2) polyline."""
    s_in = arc_length_m(xy_m)
    return np.stack([np.interp(s_m, s_in, xy_m[:, 0]), np.interp(s_m, s_in, xy_m[:, 1])], 1)


def _gauss(values: FloatArray, sigma_samples: float) -> FloatArray:
    """Gaussian smoothing of a 1-D array, edges padded with their end values."""
    half = max(int(np.ceil(3 * sigma_samples)), 1)
    k = np.arange(-half, half + 1)
    kernel = np.exp(-0.5 * (k / max(sigma_samples, 1e-9)) ** 2)
    kernel /= kernel.sum()
    padded = np.r_[np.full(half, values[0]), values, np.full(half, values[-1])]
    return np.convolve(padded, kernel, mode="valid")


@dataclass(frozen=True, eq=False)
class RouteGrid:
    """One route on a uniform grid of n + 1 points, s_k = k * step_m, k = 0..n.

    xy_m (n+1, 2); tangent (n+1, 2) unit; curvature_per_m (n+1,) signed, left
    positive, smoothed over `CURVATURE_SMOOTHING_M`; speed_limit_mps (n+1,).
    """

    route: Route
    step_m: float
    xy_m: FloatArray
    tangent: FloatArray
    curvature_per_m: FloatArray
    speed_limit_mps: FloatArray

    @classmethod
    def of(cls, route: Route, step_m: float = GRID_STEP_M) -> RouteGrid:
        s_in = arc_length_m(route.xy_m)
        n = max(int(np.ceil(s_in[-1] / step_m)), 2)
        h = float(s_in[-1] / n)
        s = np.arange(n + 1, dtype=np.float64) * h
        xy = polyline_at(route.xy_m, s)
        grad = np.gradient(xy, h, axis=0)
        tangent = grad / np.hypot(grad[:, 0], grad[:, 1])[:, None]
        heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        kappa = _gauss(np.gradient(heading, h), CURVATURE_SMOOTHING_M / h)
        limit = np.interp(s, s_in, route.speed_limit_mps)
        return cls(route, h, xy, tangent, kappa, limit)

    @property
    def n_points(self) -> int:
        return int(self.xy_m.shape[0])

    @property
    def length_m(self) -> float:
        return self.step_m * (self.n_points - 1)


@dataclass(frozen=True)
class Zone:
    """The conflict zone of route i with route j, as arc lengths along i."""

    start_s_m: float
    end_s_m: float
    merge_s_m: float | None  # None: a crossing

    @property
    def clear_s_m(self) -> float:
        if self.merge_s_m is None:
            return self.end_s_m
        return min(self.end_s_m, self.merge_s_m + MERGE_CLEAR_M)


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """[(first, last)] index runs where mask is True."""
    edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1))


def project_points(grid: RouteGrid, xy_m: FloatArray) -> tuple[FloatArray, FloatArray, IntArray]:
    """Frenet (s, d) of (Q, 2) points on a grid route (nearest vertex, refined along
    its tangent; s clipped to the route), and the nearest vertex index (Q,)."""
    diff = xy_m[:, None, :] - grid.xy_m[None, :, :]
    nearest = np.argmin(np.einsum("qkc,qkc->qk", diff, diff), axis=1)
    w = xy_m - grid.xy_m[nearest]
    t = grid.tangent[nearest]
    s = nearest * grid.step_m + np.einsum("qc,qc->q", w, t)
    d = t[:, 0] * w[:, 1] - t[:, 1] * w[:, 0]
    return np.clip(s, 0.0, grid.length_m), d, nearest


@dataclass(frozen=True, eq=False)
class RouteNetwork:
    """Every route of a map on its grid, the pairwise projection tables and zones.

    R routes (in `route_ids` order), K = the longest grid. Tables, padded with the
    last point of each route:
    xy_m (R, K, 2), tangent (R, K, 2), curvature_per_m (R, K), speed_limit_mps (R, K);
    step_m (R,), n_points (R,), length_m (R,);
    proj_s_m, proj_d_m, proj_cos, proj_sin (R_from, R_onto, K): grid point k of
    route `from` in Frenet coordinates of route `onto` (proj_d_m = inf where the
    foot point falls outside `onto`);
    zone_start_m, zone_end_m, merge_m, clear_m (R, R, Z): [i, j, z] on route i for
    its z-th zone with j (in order along i), NaN where none (merge_m NaN also for
    crossings); partner (R, R, Z): the index of the same zone among j's zones
    with i (-1 where none); yields (R, R, Z) bool: i gives way to j there;
    yield_s_m, stop_s_m (R,) the first yield point / stop line of each route
    (NaN where none).
    """

    road_map: RoadMap
    route_ids: tuple[str, ...]
    grids: tuple[RouteGrid, ...]
    xy_m: FloatArray
    tangent: FloatArray
    curvature_per_m: FloatArray
    speed_limit_mps: FloatArray
    step_m: FloatArray
    n_points: IntArray
    length_m: FloatArray
    proj_s_m: FloatArray
    proj_d_m: FloatArray
    proj_cos: FloatArray
    proj_sin: FloatArray
    zone_start_m: FloatArray
    zone_end_m: FloatArray
    merge_m: FloatArray
    clear_m: FloatArray
    partner: IntArray
    yields: BoolArray
    yield_s_m: FloatArray
    stop_s_m: FloatArray

    @property
    def n_routes(self) -> int:
        return len(self.route_ids)

    def index(self, route_id: str) -> int:
        return self.route_ids.index(route_id)

    def zones(self, i: int, j: int) -> list[Zone]:
        """Route i's conflict zones with route j, in order along i."""
        out = []
        for z in range(MAX_ZONES):
            if self.partner[i, j, z] < 0:
                continue
            m = self.merge_m[i, j, z]
            out.append(
                Zone(
                    float(self.zone_start_m[i, j, z]),
                    float(self.zone_end_m[i, j, z]),
                    None if np.isnan(m) else float(m),
                )
            )
        return out

    @classmethod
    def build(cls, road_map: RoadMap) -> RouteNetwork:
        ids = tuple(road_map.routes)
        grids = tuple(RouteGrid.of(road_map.routes[r]) for r in ids)
        n_routes = len(ids)
        n_pts = np.array([g.n_points for g in grids])
        k_max = int(n_pts.max())

        def padded(values: list[FloatArray]) -> FloatArray:
            out = np.empty((n_routes, k_max) + values[0].shape[1:])
            for r, v in enumerate(values):
                out[r, : len(v)] = v
                out[r, len(v) :] = v[-1]
            return out

        xy = padded([g.xy_m for g in grids])
        tangent = padded([g.tangent for g in grids])
        kappa = padded([g.curvature_per_m for g in grids])
        limit = padded([g.speed_limit_mps for g in grids])
        step = np.array([g.step_m for g in grids])
        length = np.array([g.length_m for g in grids])

        proj_s = np.zeros((n_routes, n_routes, k_max))
        proj_d = np.full((n_routes, n_routes, k_max), np.inf)
        proj_cos = np.ones((n_routes, n_routes, k_max))
        proj_sin = np.zeros((n_routes, n_routes, k_max))
        for j in range(n_routes):
            for i, gi in enumerate(grids):
                s, d, nearest = project_points(gi, xy[j])
                w = xy[j] - gi.xy_m[nearest]
                along = np.einsum("qc,qc->q", w, gi.tangent[nearest]) + nearest * gi.step_m
                outside = (along < -gi.step_m) | (along > gi.length_m + gi.step_m)
                proj_s[j, i] = s
                proj_d[j, i] = np.where(outside, np.inf, d)
                ti, tj = gi.tangent[nearest], tangent[j]
                proj_cos[j, i] = np.einsum("qc,qc->q", ti, tj)
                proj_sin[j, i] = ti[:, 0] * tj[:, 1] - ti[:, 1] * tj[:, 0]

        runs = [
            [_zone_runs(i, j, grids[i], proj_s, proj_d, proj_cos) for j in range(n_routes)]
            for i in range(n_routes)
        ]
        shape = (n_routes, n_routes, MAX_ZONES)
        zone_start, zone_end, merge = (np.full(shape, np.nan) for _ in range(3))
        partner = np.full(shape, -1, dtype=np.int64)
        for i in range(n_routes):
            for j in range(n_routes):
                mine, theirs = runs[i][j], runs[j][i]
                if len(mine) > MAX_ZONES:
                    raise ValueError(
                        f"routes {ids[i]} and {ids[j]} meet more than {MAX_ZONES} times"
                    )
                for z, (a, b, m) in enumerate(mine):
                    # the zone on j that the points of this one project into
                    s_j = proj_s[i, j, a : b + 1]
                    overlap = [
                        np.count_nonzero(
                            (s_j >= c * grids[j].step_m - 1.0) & (s_j <= e * grids[j].step_m + 1.0)
                        )
                        for c, e, _ in theirs
                    ]
                    if not overlap or max(overlap) == 0:
                        continue  # one-sided near miss: no zone
                    partner[i, j, z] = int(np.argmax(overlap))
                    h = grids[i].step_m
                    zone_start[i, j, z], zone_end[i, j, z] = a * h, b * h
                    merge[i, j, z] = np.nan if m is None else m * h
        clear = np.where(np.isnan(merge), zone_end, np.minimum(zone_end, merge + MERGE_CLEAR_M))

        def first(values: tuple[float, ...]) -> float:
            return float(values[0]) if values else np.nan

        yield_s = np.array([first(road_map.routes[r].yield_s_m) for r in ids])
        stop_s = np.array([first(road_map.routes[r].stop_s_m) for r in ids])
        lead = zone_start - yield_s[:, None, None]  # from i's yield point to its zone
        lead = np.where((lead >= -GRID_STEP_M) & (lead <= PRIORITY_REACH_M), lead, np.inf)
        # the same zone seen from j: lead_other[i, j, z] = lead[j, i, partner[i, j, z]]
        jj, ii = np.meshgrid(np.arange(n_routes), np.arange(n_routes))
        lead_other = lead.transpose(1, 0, 2)[ii[..., None], jj[..., None], np.maximum(partner, 0)]
        yields = (partner >= 0) & np.isfinite(lead) & (lead < lead_other)
        return cls(
            road_map,
            ids,
            grids,
            xy,
            tangent,
            kappa,
            limit,
            step,
            n_pts,
            length,
            proj_s,
            proj_d,
            proj_cos,
            proj_sin,
            zone_start,
            zone_end,
            merge,
            clear,
            partner,
            yields,
            yield_s,
            stop_s,
        )


def _zone_runs(
    i: int, j: int, gi: RouteGrid, proj_s: FloatArray, proj_d: FloatArray, proj_cos: FloatArray
) -> list[tuple[int, int, int | None]]:
    """Conflict zones of route i with route j as grid index runs (first, last,
    merge index or None), in order along i (module docstring)."""
    if i == j:
        return []
    dist = np.abs(proj_d[i, j, : gi.n_points])
    out: list[tuple[int, int, int | None]] = []
    for a, b in _runs(dist < ZONE_DISTANCE_M):
        if a == 0 and proj_s[i, j, 0] < 2 * GRID_STEP_M:
            continue  # a shared entry lane
        shared = (dist[a : b + 1] < SHARED_DISTANCE_M) & (
            proj_cos[i, j, a : b + 1] > SHARED_MIN_COS
        )
        together = [c for c, e in _runs(shared) if (e - c) * gi.step_m >= SHARED_MIN_M]
        out.append((a, b, a + together[0] if together else None))
    return out
