"""Samples: 40-frame windows (10 history + 30 future) of a target agent, with its
neighbours and its reference path."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from replay.types import FUTURE_FRAMES, HISTORY_FRAMES, Recording

DEFAULT_STRIDE_FRAMES: Final = 5
NEIGHBOUR_RADIUS_M: Final = 30.0


@dataclass(frozen=True)
class SampleConfig:
    """How windows are cut. A target must be observed in every one of the
    history + future frames; neighbours may enter or leave mid-window."""

    history_frames: int = HISTORY_FRAMES
    future_frames: int = FUTURE_FRAMES
    stride_frames: int = DEFAULT_STRIDE_FRAMES
    neighbour_radius_m: float = NEIGHBOUR_RADIUS_M

    def __post_init__(self) -> None:
        for name in ("history_frames", "future_frames", "stride_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"SampleConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.neighbour_radius_m > 0:
            raise ValueError(f"SampleConfig.neighbour_radius_m must be > 0, got {self.neighbour_radius_m}")

    @property
    def window_frames(self) -> int:
        return self.history_frames + self.future_frames


def count_windows(recording: Recording, config: SampleConfig = SampleConfig()) -> int:
    """How many samples `build_samples` cuts from a recording: per track, per
    contiguous run of L frames, floor((L - window) / stride) + 1 when L >= window."""
    total = 0
    for track in recording.tracks:
        breaks = np.flatnonzero(np.diff(track.frame_ids) != 1) + 1
        edges = np.r_[0, breaks, len(track)]
        runs = np.diff(edges)
        long_runs = runs[runs >= config.window_frames]
        total += int(np.sum((long_runs - config.window_frames) // config.stride_frames + 1))
    return total
