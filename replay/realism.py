"""Motion statistics that compare a track file with real recordings.

Measured the way the reference figures for real INTERACTION roundabouts and
intersections were: positions smoothed by a 3-frame centred moving
average, speed and its derivatives by finite differences at 10 Hz, longitudinal
acceleration and jerk along the direction of travel, yaw rate from the heading
of the smoothed displacement and only while moving faster than 2 m/s.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Final

import numpy as np

from replay.arrays import FloatArray
from replay.geometry import wrap_angle_rad
from replay.types import FRAME_PERIOD_S, Track

QUANTILES: Final = (5, 25, 50, 75, 95)
YAW_MIN_SPEED_MPS: Final = 2.0

# 5/25/50/75/95 % quantiles measured on the vehicles of real INTERACTION
# roundabout and intersection recordings: the range (low, high) over those
# recordings.
REFERENCE: Final[dict[str, tuple[tuple[float, float], ...]]] = {
    "speed_mps": ((0, 0), (2.6, 4.4), (5.0, 5.9), (6.7, 7.2), (8.6, 9.4)),
    "accel_mps2": ((-1.2, -1.2), (-0.3, -0.3), (0.0, 0.0), (0.5, 0.5), (1.2, 1.2)),
    "jerk_mps3": ((-1.3, -1.3), (-0.4, -0.4), (0.0, 0.0), (0.4, 0.4), (1.3, 1.3)),
    "yaw_rate_radps": ((-0.2, -0.2), (-0.1, -0.1), (0.0, 0.0), (0.1, 0.1), (0.4, 0.4)),
}


def track_motion(xy_m: FloatArray, dt_s: float = FRAME_PERIOD_S) -> dict[str, FloatArray]:
    """Speed, longitudinal acceleration, jerk and yaw rate of one contiguous (T, 2) run."""
    if len(xy_m) < 3:
        smooth = xy_m
    else:
        kernel = np.ones(3) / 3.0
        smooth = np.stack([np.convolve(xy_m[:, i], kernel, mode="valid") for i in range(2)], 1)
    step = np.diff(smooth, axis=0)
    speed = np.hypot(step[:, 0], step[:, 1]) / dt_s
    accel = np.diff(speed) / dt_s
    jerk = np.diff(accel) / dt_s
    heading = np.arctan2(step[:, 1], step[:, 0])
    moving = (speed[1:] > YAW_MIN_SPEED_MPS) & (speed[:-1] > YAW_MIN_SPEED_MPS)
    yaw_rate = wrap_angle_rad(np.diff(heading))[moving] / dt_s
    return {"speed_mps": speed, "accel_mps2": accel, "jerk_mps3": jerk, "yaw_rate_radps": yaw_rate}


def motion_quantiles(tracks: Iterable[Track]) -> dict[str, dict[str, float]]:
    """{quantity: {"p5": .., "p25": .., "p50": .., "p75": .., "p95": .., "n": count}}
    over every contiguous run of every track."""
    pools: dict[str, list[FloatArray]] = {k: [] for k in REFERENCE}
    for track in tracks:
        for run in track.runs:
            for name, values in track_motion(track.xy_m[run]).items():
                pools[name].append(values)
    out: dict[str, dict[str, float]] = {}
    for name, parts in pools.items():
        values = np.concatenate(parts) if parts else np.zeros(0)
        row = {
            f"p{q}": (float(np.percentile(values, q)) if len(values) else float("nan"))
            for q in QUANTILES
        }
        row["n"] = float(len(values))
        out[name] = row
    return out


def format_quantile_table(
    stats: dict[str, dict[str, float]], title: str, reference: bool = True
) -> str:
    """A text table: measured quantiles with the real-recording reference (the
    vehicles' of real recordings) beside them unless `reference` is False."""
    lines = [title, f"{'quantity':<16}" + "".join(f"{'p' + str(q):>16}" for q in QUANTILES)]
    for name, row in stats.items():
        measured = "".join(f"{row[f'p{q}']:>16.2f}" for q in QUANTILES)
        lines.append(f"{name:<16}{measured}")
        if reference:
            ref = "".join(
                f"{(f'{lo:g}' if lo == hi else f'{lo:g}..{hi:g}'):>16}"
                for lo, hi in REFERENCE[name]
            )
            lines.append(f"{'  real':<16}{ref}")
    return "\n".join(lines)
