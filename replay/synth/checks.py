"""Invariants of a generated recording, measured on the written data alone (the
track file, the map and the track -> route assignment), so they hold for what a
reader gets, not just for the simulator's internal state.

- no two vehicle boxes overlap in any frame (separating-axis test on oriented
  rectangles);
- speed stays below `SPEED_LIMIT_FACTOR` x the local speed limit of the route;
- |acceleration| <= `MAX_ACCEL_MPS2`, from 10 Hz finite differences of the
  written speed (|(vx, vy)|), and of the speed from positions smoothed over 3
  frames (`replay.realism.track_motion`);
- positions, velocities and headings agree: the central difference of positions
  is within `VELOCITY_TOLERANCE_MPS` of the written velocity (it differs from the
  instantaneous one by dt/4 x the change of acceleration within a frame, up to
  7.6 m/s^2 when a driver brakes as hard as it can; 1 mm rounding adds little),
  and while faster than 1 m/s the heading is within `HEADING_TOLERANCE_RAD` of
  the velocity's;
- every vehicle whose route has a stop line comes to a full stop (written speed
  < `STOP_SPEED_MPS`) with its front within [-`STOP_WINDOW_M`, +0.5 m] of it;
- every track ends at its route's end (the vehicle left the map), and starts at
  the route's start unless it is there from the first frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

from replay.arrays import FloatArray
from replay.maps import RoadMap
from replay.realism import track_motion
from replay.types import FRAME_PERIOD_S, Recording, Track

SPEED_LIMIT_FACTOR: Final = 1.2
MAX_ACCEL_MPS2: Final = 4.0
VELOCITY_TOLERANCE_MPS: Final = 0.2
HEADING_TOLERANCE_RAD: Final = 0.02
STOP_SPEED_MPS: Final = 0.1
STOP_WINDOW_M: Final = 2.0
END_TOLERANCE_M: Final = 2.0


@dataclass
class CheckReport:
    """Violations found, by invariant (empty lists: all hold), and extremes seen."""

    overlaps: list[tuple[int, int, int]] = field(default_factory=list)  # (frame, track, track)
    too_fast: list[tuple[int, float]] = field(default_factory=list)  # (track, speed / limit)
    too_hard: list[tuple[int, float]] = field(default_factory=list)  # (track, |a|)
    inconsistent: list[tuple[int, str]] = field(default_factory=list)
    no_stop: list[int] = field(default_factory=list)
    not_through: list[tuple[int, str]] = field(default_factory=list)
    max_speed_ratio: float = 0.0
    max_abs_accel_mps2: float = 0.0

    @property
    def ok(self) -> bool:
        return not (
            self.overlaps
            or self.too_fast
            or self.too_hard
            or self.inconsistent
            or self.no_stop
            or self.not_through
        )


def _corners(
    xy: FloatArray, heading: FloatArray, length: FloatArray, width: FloatArray
) -> FloatArray:
    """(N, 4, 2) corners of oriented boxes."""
    c, s = np.cos(heading), np.sin(heading)
    ax = np.stack([c, s], axis=-1) * (length / 2)[:, None]
    ay = np.stack([-s, c], axis=-1) * (width / 2)[:, None]
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
    return (
        xy[:, None, :]
        + signs[None, :, 0, None] * ax[:, None, :]
        + signs[None, :, 1, None] * ay[:, None, :]
    )


def boxes_overlap(
    xy: FloatArray,
    heading: FloatArray,
    length: FloatArray,
    width: FloatArray,
    i: np.ndarray,
    j: np.ndarray,
) -> np.ndarray:
    """For pairs (i[k], j[k]) of boxes, whether they overlap: no separating axis
    among the four edge normals (separating-axis theorem for convex polygons)."""
    corners = _corners(xy, heading, length, width)
    ci, cj = corners[i], corners[j]
    axes = np.stack(
        [
            np.stack([np.cos(heading[i]), np.sin(heading[i])], -1),
            np.stack([-np.sin(heading[i]), np.cos(heading[i])], -1),
            np.stack([np.cos(heading[j]), np.sin(heading[j])], -1),
            np.stack([-np.sin(heading[j]), np.cos(heading[j])], -1),
        ],
        axis=1,
    )  # (K, 4, 2)
    pi = np.einsum("kcd,kad->kac", ci, axes)  # (K, 4 axes, 4 corners)
    pj = np.einsum("kcd,kad->kac", cj, axes)
    separated = (pi.max(axis=2) < pj.min(axis=2)) | (pj.max(axis=2) < pi.min(axis=2))
    return ~separated.any(axis=1)


def find_overlaps(recording: Recording) -> list[tuple[int, int, int]]:
    """(frame, track id, track id) for every pair of boxes that overlap."""
    tracks = recording.tracks
    frame = np.concatenate([t.frame_ids for t in tracks])
    owner = np.concatenate([np.full(len(t), k) for k, t in enumerate(tracks)])
    xy = np.concatenate([t.xy_m for t in tracks])
    yaw = np.concatenate([t.yaw_rad for t in tracks])
    length = np.array([t.length_m or 0.0 for t in tracks])[owner]
    width = np.array([t.width_m or 0.0 for t in tracks])[owner]
    order = np.argsort(frame, kind="stable")
    frame, owner = frame[order], owner[order]
    xy, yaw, length, width = (a[order] for a in (xy, yaw, length, width))
    radius = np.hypot(length, width) / 2
    starts = np.flatnonzero(np.r_[True, np.diff(frame) != 0])
    ends = np.r_[starts[1:], len(frame)]
    out = []
    for a, b in zip(starts, ends):
        if b - a < 2:
            continue
        idx = np.arange(a, b)
        ii, jj = np.triu_indices(b - a, 1)
        gi, gj = idx[ii], idx[jj]
        near = np.hypot(*(xy[gi] - xy[gj]).T) < radius[gi] + radius[gj]
        if not near.any():
            continue
        gi, gj = gi[near], gj[near]
        hit = boxes_overlap(xy, yaw, length, width, gi, gj)
        for p, q in zip(gi[hit], gj[hit]):
            out.append(
                (int(frame[p]), tracks[owner[p]].key.track_id, tracks[owner[q]].key.track_id)
            )
    return out


def _speed(track: Track) -> FloatArray:
    return np.hypot(track.velocity_mps[:, 0], track.velocity_mps[:, 1])


def check_recording(
    recording: Recording, road_map: RoadMap, assignment: dict[int, str]
) -> CheckReport:
    """Every invariant of the module docstring on a recording and its assignment."""
    report = CheckReport(overlaps=find_overlaps(recording))
    paths = road_map.reference_paths()
    first_frame = min(t.first_frame for t in recording.tracks)
    dt = FRAME_PERIOD_S
    for track in recording.tracks:
        tid = track.key.track_id
        route = road_map.routes[assignment[tid]]
        path = paths[route.route_id]
        s, _ = path.project_trajectory(track.xy_m)
        speed = _speed(track)
        ratio = speed / path.speed_limit_at(s)
        report.max_speed_ratio = max(report.max_speed_ratio, float(ratio.max()))
        if ratio.max() >= SPEED_LIMIT_FACTOR:
            report.too_fast.append((tid, float(ratio.max())))
        if len(track) > 1:
            accel = np.abs(np.diff(speed)) / dt
            if len(track) > 4:  # and from positions, measured as realism.py does
                accel = np.r_[accel, np.abs(track_motion(track.xy_m)["accel_mps2"])]
            report.max_abs_accel_mps2 = max(report.max_abs_accel_mps2, float(accel.max()))
            if accel.max() > MAX_ACCEL_MPS2:
                report.too_hard.append((tid, float(accel.max())))
        if len(track) > 2:
            fd = (track.xy_m[2:] - track.xy_m[:-2]) / (2 * dt)
            err = np.hypot(*(fd - track.velocity_mps[1:-1]).T)
            if err.max() > VELOCITY_TOLERANCE_MPS:
                report.inconsistent.append(
                    (tid, f"velocity differs from positions by {err.max():.3f} m/s")
                )
        moving = speed > 1.0
        if moving.any():
            direction = np.arctan2(track.velocity_mps[moving, 1], track.velocity_mps[moving, 0])
            diff = np.abs((track.heading_rad[moving] - direction + np.pi) % (2 * np.pi) - np.pi)  # type: ignore[index]
            if diff.max() > HEADING_TOLERANCE_RAD:
                report.inconsistent.append(
                    (tid, f"heading differs from velocity by {diff.max():.3f} rad")
                )
        half = (track.length_m or 0.0) / 2
        front = s + half
        for stop in route.stop_s_m:
            if front[0] > stop - STOP_WINDOW_M:
                continue  # already at or past the line in its first frame
            near = (front >= stop - STOP_WINDOW_M) & (front <= stop + 0.5)
            if not near.any() or speed[near].min() >= STOP_SPEED_MPS:
                report.no_stop.append(tid)
        if front[-1] < route.length_m - END_TOLERANCE_M:
            report.not_through.append((tid, f"ends at s={s[-1]:.1f} m of {route.length_m:.1f} m"))
        if track.first_frame != first_frame and s[0] - half > END_TOLERANCE_M:
            report.not_through.append((tid, f"starts at s={s[0]:.1f} m"))
    return report
