"""Samples: 40-frame windows (10 history + 30 future) of a target agent, with its
neighbours and its reference path."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from replay.arrays import BoolArray, IntArray
from replay.geometry import ReferencePath
from replay.types import (
    FUTURE_FRAMES,
    HISTORY_FRAMES,
    AgentKey,
    Recording,
    Sample,
    SceneFrame,
    Track,
    scene_frames,
)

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
            raise ValueError(
                f"SampleConfig.neighbour_radius_m must be > 0, got {self.neighbour_radius_m}"
            )

    @property
    def window_frames(self) -> int:
        return self.history_frames + self.future_frames


def count_windows(recording: Recording, config: SampleConfig = SampleConfig()) -> int:
    """How many samples `build_samples` cuts from a recording (without cutting them)."""
    return sum(len(window_starts(track, config)) for track in recording.tracks)


def window_starts(track: Track, config: SampleConfig) -> list[int]:
    """First rows of the track's windows: every stride within each contiguous run
    long enough for a whole window."""
    starts: list[int] = []
    for run in track.runs:
        starts.extend(range(run.start, run.stop - config.window_frames + 1, config.stride_frames))
    return starts


def build_samples(
    recording: Recording,
    paths: Mapping[AgentKey, ReferencePath],
    config: SampleConfig = SampleConfig(),
    routes: Mapping[AgentKey, str] | None = None,
) -> list[Sample]:
    """Cut every window of every track (per case for challenge files), in track
    then time order. `paths` must hold a reference path for every track; `routes`
    optionally names each track's route (generated data)."""
    samples: list[Sample] = []
    for case_id in recording.case_ids:
        tracks = recording.tracks_of_case(case_id)
        missing = [str(t.key) for t in tracks if t.key not in paths]
        if missing:
            raise ValueError(f"{recording.source}: no reference path for tracks {missing[:5]}")
        samples.extend(_case_samples(recording.source, tracks, paths, config, routes or {}))
    return samples


def _rows_at(track: Track, frame_ids: IntArray) -> tuple[IntArray, BoolArray]:
    """Row index of each wanted frame in a track, and whether the track has it."""
    idx = np.searchsorted(track.frame_ids, frame_ids)
    idx_clipped = np.minimum(idx, len(track) - 1)
    valid = track.frame_ids[idx_clipped] == frame_ids
    return idx_clipped, valid


def _case_samples(
    source: str,
    tracks: tuple[Track, ...],
    paths: Mapping[AgentKey, ReferencePath],
    config: SampleConfig,
    routes: Mapping[AgentKey, str],
) -> list[Sample]:
    frames = {f.frame_id: f for f in scene_frames(tracks)}
    by_key = {t.key: t for t in tracks}
    h = config.history_frames
    out: list[Sample] = []
    for track in tracks:
        for start in window_starts(track, config):
            current = start + h - 1
            frame = frames[int(track.frame_ids[current])]
            out.append(_sample(source, track, start, current, frame, by_key, paths, config, routes))
    return out


def _sample(
    source: str,
    track: Track,
    start: int,
    current: int,
    frame: SceneFrame,
    by_key: Mapping[AgentKey, Track],
    paths: Mapping[AgentKey, ReferencePath],
    config: SampleConfig,
    routes: Mapping[AgentKey, str],
) -> Sample:
    h, w = config.history_frames, config.window_frames
    window_frames = track.frame_ids[start : start + w]
    origin = track.xy_m[current]
    dist = np.hypot(*(frame.xy_m - origin).T)
    order = np.argsort(dist, kind="stable")
    keys = [
        frame.keys[i]
        for i in order
        if dist[i] <= config.neighbour_radius_m and frame.keys[i] != track.key
    ]
    k = len(keys)
    xy = np.zeros((k, w, 2))
    valid = np.zeros((k, w), dtype=bool)
    length = np.zeros(k)
    width = np.zeros(k)
    for j, key in enumerate(keys):
        other = by_key[key]
        rows, ok = _rows_at(other, window_frames)
        xy[j, ok] = other.xy_m[rows[ok]]
        valid[j] = ok
        length[j] = other.length_m or 0.0
        width[j] = other.width_m or 0.0
    return Sample(
        target=track.key,
        source=source,
        frame_id=int(track.frame_ids[current]),
        timestamp_ms=int(track.timestamp_ms[current]),
        agent_type=track.agent_type,
        length_m=track.length_m or 0.0,
        width_m=track.width_m or 0.0,
        history_xy_m=track.xy_m[start : current + 1],
        history_velocity_mps=track.velocity_mps[start : current + 1],
        current_heading_rad=float(track.yaw_rad[current]),
        future_xy_m=track.xy_m[current + 1 : start + w],
        reference_path=paths[track.key],
        neighbour_keys=tuple(keys),
        neighbour_history_xy_m=xy[:, :h],
        neighbour_history_valid=valid[:, :h],
        neighbour_future_xy_m=xy[:, h:],
        neighbour_future_valid=valid[:, h:],
        neighbour_length_m=length,
        neighbour_width_m=width,
        neighbour_paths=tuple(paths[key] for key in keys),
        route_id=routes.get(track.key),
    )


def sample_fingerprint(samples: Sequence[Sample]) -> str:
    """sha256 (hex, first 16 digits) of the samples' identities, histories,
    futures and neighbour histories, in order."""
    digest = hashlib.sha256()
    for s in samples:
        digest.update(f"{s.source}|{s.target}|{s.frame_id}|{s.reference_path.path_id}".encode())
        for arr in (s.history_xy_m, s.future_xy_m, s.neighbour_history_xy_m):
            digest.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        digest.update(np.ascontiguousarray(s.neighbour_history_valid).tobytes())
    return digest.hexdigest()[:16]
