"""Reference paths and the one Frenet projection used everywhere.

A reference path is a polyline resampled every `spacing_m` of arc length and
extended straight at both ends. Frenet coordinates of a point p are

    s = arc length of the foot point of p on the path (metres, s = 0 at the
        start of the original, un-extended polyline, so the start extension
        has s < 0),
    d = signed distance from the foot point, positive to the left of travel.

The foot point is the nearest point on the polyline; the first and last
segments are treated as rays, so s and d stay defined (and linear) past the
ends. Where a path passes close to itself (a roundabout U-turn), nearest is
ambiguous: `project` takes an arc-length hint and only considers foot points
within `window_m` of it, and `project_trajectory` derives such hints from the
distance travelled along a trajectory, so consecutive points never jump to a
far part of the path.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray

PATH_SPACING_M: Final = 0.5
PATH_EXTENSION_M: Final = 60.0  # 3 s at 20 m/s: a planner overshoot stays on the path
TRACK_SMOOTHING_M: Final = 2.0
HINT_WINDOW_M: Final = 6.0


def wrap_angle_rad(angle_rad: FloatArray | float) -> FloatArray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def _dedupe(xy_m: FloatArray, min_step_m: float = 1e-6) -> FloatArray:
    """Drop vertices that repeat the previous one (zero-length segments)."""
    keep = np.r_[True, np.hypot(*np.diff(xy_m, axis=0).T) > min_step_m]
    return xy_m[keep]


def arc_length_m(xy_m: FloatArray) -> FloatArray:
    """(P,) cumulative arc length of a (P, 2) polyline, starting at 0."""
    return np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy_m, axis=0).T))]


def resample_polyline(xy_m: FloatArray, spacing_m: float = PATH_SPACING_M) -> FloatArray:
    """(Q, 2) points every `spacing_m` of arc length (the last at the end point)."""
    xy_m = _dedupe(np.asarray(xy_m, dtype=np.float64))
    if len(xy_m) < 2:
        raise ValueError("a polyline needs at least two distinct points")
    s = arc_length_m(xy_m)
    n = max(int(np.ceil(s[-1] / spacing_m)), 1)
    s_new = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(s_new, s, xy_m[:, 0]), np.interp(s_new, s, xy_m[:, 1])], axis=1)


def smooth_polyline(
    xy_m: FloatArray, window_m: float = TRACK_SMOOTHING_M, spacing_m: float = PATH_SPACING_M
) -> FloatArray:
    """Gaussian smoothing along arc length (sigma = window_m / 2), ends kept in place.

    The polyline is padded by point reflection through each end point, which
    leaves straight lines and the end points themselves unchanged.
    """
    pts = resample_polyline(xy_m, spacing_m)
    sigma = max(window_m / 2.0 / spacing_m, 1e-9)
    half = int(np.ceil(3 * sigma))
    if half == 0 or len(pts) < 3:
        return pts
    pad = min(half, len(pts) - 1)
    head = 2 * pts[0] - pts[pad:0:-1]
    tail = 2 * pts[-1] - pts[-2 : -pad - 2 : -1]
    padded = np.concatenate([head, pts, tail])
    k = np.arange(-half, half + 1)
    kernel = np.exp(-0.5 * (k / sigma) ** 2)
    kernel /= kernel.sum()
    out = np.stack([np.convolve(padded[:, i], kernel, mode="same") for i in range(2)], axis=1)[
        pad : pad + len(pts)
    ]
    # Near the ends the kernel is wider than the padding on short paths: pin the ends.
    out[0], out[-1] = pts[0], pts[-1]
    return out


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """A path an agent follows. P vertices, roughly `spacing_m` apart.

    xy_m (P, 2) vertices; s_m (P,) their arc length, 0 at the start of the
    original polyline (negative on the start extension); speed_limit_mps (P,);
    stop_s_m ascending arc lengths of stop lines on this path.
    """

    path_id: str
    xy_m: FloatArray
    s_m: FloatArray
    speed_limit_mps: FloatArray
    stop_s_m: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        p = self.xy_m.shape[0]
        if self.xy_m.shape != (p, 2) or p < 2:
            raise ValueError(
                f"path {self.path_id}: xy_m must be (P >= 2, 2), got {self.xy_m.shape}"
            )
        if self.s_m.shape != (p,) or self.speed_limit_mps.shape != (p,):
            raise ValueError(f"path {self.path_id}: s_m and speed_limit_mps must be ({p},)")
        if np.any(np.diff(self.s_m) <= 0):
            raise ValueError(f"path {self.path_id}: vertices must be distinct")
        if not np.all(np.isfinite(self.xy_m)) or not np.all(self.speed_limit_mps > 0):
            raise ValueError(f"path {self.path_id}: non-finite vertex or non-positive speed limit")

    @classmethod
    def from_polyline(
        cls,
        path_id: str,
        xy_m: FloatArray,
        speed_limit_mps: float | FloatArray,
        stop_s_m: tuple[float, ...] = (),
        spacing_m: float = PATH_SPACING_M,
        extension_m: float = PATH_EXTENSION_M,
    ) -> ReferencePath:
        """Resample a (Q, 2) polyline and extend it straight by `extension_m` at both
        ends. `speed_limit_mps` is a scalar or (Q,) per input vertex; stop lines
        are arc lengths along the input polyline."""
        xy = np.asarray(xy_m, dtype=np.float64)
        limit_in = np.broadcast_to(np.asarray(speed_limit_mps, dtype=np.float64), (len(xy),))
        keep = np.r_[True, np.hypot(*np.diff(xy, axis=0).T) > 1e-6]
        xy, limit_in = xy[keep], limit_in[keep]
        s_in = arc_length_m(xy)
        pts = resample_polyline(xy, spacing_m)
        s_pts = arc_length_m(pts)
        n_ext = int(np.ceil(extension_m / spacing_m)) if extension_m > 0 else 0
        steps = np.arange(n_ext, 0, -1)[:, None] * spacing_m
        start_dir = (pts[1] - pts[0]) / np.hypot(*(pts[1] - pts[0]))
        end_dir = (pts[-1] - pts[-2]) / np.hypot(*(pts[-1] - pts[-2]))
        head = pts[0] - steps * start_dir
        tail = pts[-1] + steps[::-1] * end_dir
        s_all = np.r_[-steps[:, 0], s_pts, s_pts[-1] + steps[::-1, 0]]
        limit = np.asarray(np.interp(s_all, s_in * (s_pts[-1] / s_in[-1]), limit_in))
        return cls(
            path_id=path_id,
            xy_m=np.concatenate([head, pts, tail]),
            s_m=s_all,
            speed_limit_mps=limit,
            stop_s_m=tuple(sorted(float(s) for s in stop_s_m)),
        )

    @classmethod
    def from_track(
        cls,
        path_id: str,
        xy_m: FloatArray,
        heading_rad: float,
        speed_limit_mps: float,
        smoothing_m: float = TRACK_SMOOTHING_M,
        spacing_m: float = PATH_SPACING_M,
        extension_m: float = PATH_EXTENSION_M,
    ) -> ReferencePath:
        """An agent's own full track as its reference path (real files without a
        map): smoothed, resampled every `spacing_m`, extended straight at both
        ends. A track that moves less than one spacing (a parked car) becomes a
        straight line through its mean position along `heading_rad`."""
        xy = np.asarray(xy_m, dtype=np.float64)
        if arc_length_m(_dedupe(xy))[-1] < max(spacing_m, smoothing_m):
            centre = xy.mean(axis=0)
            direction = np.array([np.cos(heading_rad), np.sin(heading_rad)])
            line = np.stack([centre - spacing_m * direction, centre + spacing_m * direction])
            return cls.from_polyline(path_id, line, speed_limit_mps, (), spacing_m, extension_m)
        smooth = smooth_polyline(xy, smoothing_m, spacing_m)
        return cls.from_polyline(path_id, smooth, speed_limit_mps, (), spacing_m, extension_m)

    # ---- derived views --------------------------------------------------------

    @property
    def start_s_m(self) -> float:
        return float(self.s_m[0])

    @property
    def end_s_m(self) -> float:
        return float(self.s_m[-1])

    @cached_property
    def _segment_tangent(self) -> FloatArray:
        """(P-1, 2) unit tangents of the segments (computed once per path)."""
        seg = np.diff(self.xy_m, axis=0)
        return seg / np.hypot(seg[:, 0], seg[:, 1])[:, None]

    def _segment_index(self, s_m: FloatArray) -> IntArray:
        return np.clip(np.searchsorted(self.s_m, s_m, side="right") - 1, 0, len(self.s_m) - 2)

    def point(self, s_m: FloatArray | float, d_m: FloatArray | float = 0.0) -> FloatArray:
        """(..., 2) world position at arc length s and lateral offset d (left +).
        Past the ends the end segments are extrapolated as rays."""
        s = np.asarray(s_m, dtype=np.float64)
        d = np.asarray(d_m, dtype=np.float64)
        j = self._segment_index(s)
        t = self._segment_tangent[j]
        foot = self.xy_m[j] + (s - self.s_m[j])[..., None] * t
        normal = np.stack([-t[..., 1], t[..., 0]], axis=-1)
        return foot + d[..., None] * normal

    def heading_rad(self, s_m: FloatArray | float) -> FloatArray:
        """Heading of the path at s (the segment's direction)."""
        t = self._segment_tangent[self._segment_index(np.asarray(s_m, dtype=np.float64))]
        return np.arctan2(t[..., 1], t[..., 0])

    def curvature_per_m(self, s_m: FloatArray | float) -> FloatArray:
        """Signed curvature (1/m, left turn positive) at s, interpolated between vertices."""
        t = self._segment_tangent
        theta = np.arctan2(t[:, 1], t[:, 0])
        seg_len = np.diff(self.s_m)
        kappa_inner = wrap_angle_rad(np.diff(theta)) / (0.5 * (seg_len[1:] + seg_len[:-1]))
        kappa = np.r_[0.0, kappa_inner, 0.0]
        return np.interp(np.asarray(s_m, dtype=np.float64), self.s_m, kappa)

    def speed_limit_at(self, s_m: FloatArray | float) -> FloatArray:
        return np.interp(np.asarray(s_m, dtype=np.float64), self.s_m, self.speed_limit_mps)

    def next_stop_s_m(self, s_m: float) -> float | None:
        """The first stop line at or ahead of s, or None."""
        for stop in self.stop_s_m:
            if stop >= s_m:
                return stop
        return None

    # ---- projection -----------------------------------------------------------

    def project(
        self,
        xy_m: FloatArray,
        s_hint_m: FloatArray | float | None = None,
        window_m: FloatArray | float = HINT_WINDOW_M,
        heading_hint_rad: float | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Frenet (s, d) of (..., 2) points, each shaped (...).

        Without hints the nearest foot point on the whole path wins. With an arc
        length hint (scalar or shaped like the points) only foot points with
        |s - hint| <= window are considered; with a heading hint only segments
        running within 90 degrees of it. A point left with no candidate falls
        back to the nearest overall.
        """
        pts = np.asarray(xy_m, dtype=np.float64)
        shape = pts.shape[:-1]
        p = pts.reshape(-1, 2)
        first, stop = 0, len(self.s_m) - 1  # the segments searched: [first, stop)
        hint = win = None
        if s_hint_m is not None:
            hint = np.broadcast_to(np.asarray(s_hint_m, dtype=np.float64), shape).reshape(-1, 1)
            win = np.broadcast_to(np.asarray(window_m, dtype=np.float64), shape).reshape(-1, 1)
            if len(p):  # only segments that can hold a candidate within a window
                reach_lo, reach_hi = float((hint - win).min()), float((hint + win).max())
                first = max(int(np.searchsorted(self.s_m, reach_lo, side="right")) - 1, 0)
                stop = min(int(np.searchsorted(self.s_m, reach_hi, side="left")) + 1, stop)
                if stop <= first:
                    first, stop = 0, len(self.s_m) - 1
        a = self.xy_m[first:stop]
        t = self._segment_tangent[first:stop]
        seg_len = np.diff(self.s_m[first : stop + 1])
        w = p[:, None, :] - a[None, :, :]  # (N, S, 2)
        tau = np.einsum("nsk,sk->ns", w, t)
        lo = np.zeros_like(seg_len)
        hi = seg_len.copy()
        if first == 0:
            lo[0] = -np.inf  # the end segments are rays
        if stop == len(self.s_m) - 1:
            hi[-1] = np.inf
        tau = np.clip(tau, lo, hi)
        offset = w - tau[..., None] * t[None]
        dist2 = np.einsum("nsk,nsk->ns", offset, offset)
        s_cand = self.s_m[first:stop][None, :] + tau
        excluded = np.zeros(dist2.shape, dtype=bool)
        if hint is not None:
            excluded |= np.abs(s_cand - hint) > win
        if heading_hint_rad is not None:
            direction = np.array([np.cos(heading_hint_rad), np.sin(heading_hint_rad)])
            excluded |= (t @ direction <= 0.0)[None, :]
        none_left: BoolArray = np.asarray(excluded.all(axis=1))
        if excluded.any():
            dist2 = np.where(excluded & ~none_left[:, None], np.inf, dist2)
        best = np.argmin(dist2, axis=1)
        rows = np.arange(len(p))
        s = s_cand[rows, best]
        cross = t[best, 0] * w[rows, best, 1] - t[best, 1] * w[rows, best, 0]
        d = np.sign(cross) * np.sqrt(dist2[rows, best])
        if (first > 0 or stop < len(self.s_m) - 1) and none_left.any():
            # no candidate within the hints: the nearest on the whole path, as documented
            s[none_left], d[none_left] = self.project(p[none_left])
        return s.reshape(shape), d.reshape(shape)

    def project_trajectory(
        self, xy_m: FloatArray, s_start_hint_m: float | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Frenet (s, d), each (T,), of a (T, 2) trajectory travelled along the path.

        The first point is projected near `s_start_hint_m` if given, else onto a
        segment running the way the trajectory sets off (its first metre of
        travel), which tells apart the two legs of a U-turn; every later point is
        searched near s0 + distance travelled so far, within a window that grows
        with that distance, so the result is continuous along paths that pass
        close to themselves.
        """
        xy = np.asarray(xy_m, dtype=np.float64)
        travelled = arc_length_m(xy) if len(xy) > 1 else np.zeros(1)
        heading = None
        away = np.flatnonzero(np.hypot(*(xy - xy[0]).T) >= 1.0)
        if s_start_hint_m is None and len(away):
            step = xy[away[0]] - xy[0]
            heading = float(np.arctan2(step[1], step[0]))
        s0, _ = self.project(xy[:1], s_start_hint_m, heading_hint_rad=heading)
        hint = s0[0] + travelled
        window = HINT_WINDOW_M + 0.5 * travelled
        return self.project(xy, hint, window)
