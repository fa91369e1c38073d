"""Constructed scenes for the planner and IRL tests: agents moving with constant
acceleration along ReferencePath.from_polyline paths, built straight into Samples."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from replay.arrays import FloatArray
from replay.geometry import ReferencePath
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES, HISTORY_FRAMES, AgentKey, AgentType, Sample

LIMIT_MPS = 10.0
STRAIGHT = ReferencePath.from_polyline("straight", np.array([[0.0, 0.0], [400.0, 0.0]]), LIMIT_MPS)
CURVED = ReferencePath.from_polyline(
    "curved", np.array([[0.0, 0.0], [60.0, 0.0], [100.0, 20.0], [120.0, 60.0]]), LIMIT_MPS
)
PARALLEL = ReferencePath.from_polyline(
    "parallel", np.array([[0.0, 10.0], [400.0, 10.0]]), LIMIT_MPS
)
CAR_LENGTH_M = 4.5


@dataclass(frozen=True)
class Mover:
    """An agent at s0_m (d0_m) with v0_mps, a0_mps2 now on `path`, constant acceleration
    before and after (the future also at constant speed once it would stop)."""

    path: ReferencePath
    s0_m: float
    v0_mps: float
    a0_mps2: float = 0.0
    d0_m: float = 0.0
    length_m: float = CAR_LENGTH_M

    def s_at(self, t_s: FloatArray) -> FloatArray:
        return self.s0_m + self.v0_mps * t_s + 0.5 * self.a0_mps2 * t_s**2

    def history_xy_m(self) -> FloatArray:
        t = FRAME_PERIOD_S * (np.arange(HISTORY_FRAMES) - (HISTORY_FRAMES - 1))
        return self.path.point(self.s_at(t), np.full(HISTORY_FRAMES, self.d0_m))

    def future_xy_m(self) -> FloatArray:
        t = FRAME_PERIOD_S * np.arange(1, FUTURE_FRAMES + 1)
        return self.path.point(self.s0_m + self.v0_mps * t, np.zeros(FUTURE_FRAMES))


def make_sample(
    target: Mover,
    neighbours: tuple[Mover, ...] = (),
    future_xy_m: FloatArray | None = None,
    frame_id: int = 10,
) -> Sample:
    """A Sample of `target` with `neighbours` fully observed; the future is
    `future_xy_m` or constant speed."""
    t = FRAME_PERIOD_S * (np.arange(HISTORY_FRAMES) - (HISTORY_FRAMES - 1))
    heading = target.path.heading_rad(target.s_at(t))
    speed = target.v0_mps + target.a0_mps2 * t
    velocity = np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1)
    k = len(neighbours)
    n_hist = np.array([n.history_xy_m() for n in neighbours]).reshape(k, HISTORY_FRAMES, 2)
    n_fut = np.array([n.future_xy_m() for n in neighbours]).reshape(k, FUTURE_FRAMES, 2)
    return Sample(
        target=AgentKey(None, 1),
        source="constructed",
        frame_id=frame_id,
        timestamp_ms=100 * frame_id,
        agent_type=AgentType.CAR,
        length_m=target.length_m,
        width_m=1.8,
        history_xy_m=target.history_xy_m(),
        history_velocity_mps=velocity,
        current_heading_rad=float(heading[-1]),
        future_xy_m=target.future_xy_m() if future_xy_m is None else future_xy_m,
        reference_path=target.path,
        neighbour_keys=tuple(AgentKey(None, 2 + j) for j in range(k)),
        neighbour_history_xy_m=n_hist,
        neighbour_history_valid=np.ones((k, HISTORY_FRAMES), bool),
        neighbour_future_xy_m=n_fut,
        neighbour_future_valid=np.ones((k, FUTURE_FRAMES), bool),
        neighbour_length_m=np.array([n.length_m for n in neighbours]),
        neighbour_width_m=np.full(k, 1.8),
        neighbour_paths=tuple(n.path for n in neighbours),
    )


def speeds_mps(s0_m: float, s_m: FloatArray) -> FloatArray:
    """(..., T) finite-difference speeds of arc lengths s_m (..., T) after s0."""
    return (
        np.diff(np.concatenate([np.full(s_m.shape[:-1] + (1,), s0_m), s_m], axis=-1))
        / FRAME_PERIOD_S
    )
