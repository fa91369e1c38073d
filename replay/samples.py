"""Samples: 40-frame windows (10 history + 30 future) of a target agent, with its
neighbours and its reference path."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import PurePath
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.geometry import ReferencePath
from replay.types import (
    FRAME_PERIOD_MS,
    FRAME_PERIOD_S,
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


@dataclass(frozen=True, eq=False)
class Observed:
    """What a sensor reports in the frames after a sample's current frame: the
    target's positions (F, 2) and the neighbours' (K, F, 2), valid where the
    sample's neighbour_future_valid says. By default the recorded futures;
    experiment III adds the history's noise to them (replay.splits)."""

    target_xy_m: FloatArray
    neighbour_xy_m: FloatArray

    @classmethod
    def recorded(cls, sample: Sample) -> Observed:
        return cls(sample.future_xy_m, sample.neighbour_future_xy_m)


def advance(sample: Sample, steps: int, observed: Observed | None = None) -> Sample:
    """The sample as it stands `steps` frames later: its history window slides
    over the first `steps` observed positions (target and neighbours; velocities
    of the new frames are finite differences of the observed positions, the
    heading their direction once moving), and its future is what is left of the
    horizon (F - steps rows). Neighbours that entered after the current frame are
    not added: nothing in the sample knows them. For predictions a robot would
    make later, e.g. the planner's prediction at the step a detector fires."""
    seen = Observed.recorded(sample) if observed is None else observed
    f = sample.future_xy_m.shape[0]
    if not 0 <= steps < f:
        raise ValueError(f"advance: steps must be in 0..{f - 1}, got {steps}")
    if steps == 0:
        return sample
    h = sample.history_xy_m.shape[0]
    xy = np.concatenate([sample.history_xy_m, seen.target_xy_m[:steps]])
    new_velocity = np.diff(xy[h - 1 :], axis=0) / FRAME_PERIOD_S
    velocity = np.concatenate([sample.history_velocity_mps, new_velocity])
    heading = sample.current_heading_rad
    if np.hypot(*velocity[-1]) > 0.5:
        heading = float(np.arctan2(velocity[-1, 1], velocity[-1, 0]))
    n_xy = np.concatenate([sample.neighbour_history_xy_m, seen.neighbour_xy_m[:, :steps]], axis=1)
    n_valid = np.concatenate(
        [sample.neighbour_history_valid, sample.neighbour_future_valid[:, :steps]], axis=1
    )
    return replace(
        sample,
        frame_id=sample.frame_id + steps,
        timestamp_ms=sample.timestamp_ms + steps * FRAME_PERIOD_MS,
        history_xy_m=xy[-h:],
        history_velocity_mps=velocity[-h:],
        current_heading_rad=heading,
        future_xy_m=sample.future_xy_m[steps:],
        neighbour_history_xy_m=np.where(n_valid[..., None], n_xy, 0.0)[:, -h:],
        neighbour_history_valid=n_valid[:, -h:],
        neighbour_future_xy_m=sample.neighbour_future_xy_m[:, steps:],
        neighbour_future_valid=sample.neighbour_future_valid[:, steps:],
    )


def sample_fingerprint(samples: Sequence[Sample]) -> str:
    """sha256 (hex, first 16 digits) of the samples' identities, histories,
    futures and neighbour histories, in order. A sample's recording counts by
    its file name: the same files reached by another path (`runs` or
    `./runs`, a data folder moved) give the same fingerprint."""
    digest = hashlib.sha256()
    for s in samples:
        name = PurePath(s.source).name
        digest.update(f"{name}|{s.target}|{s.frame_id}|{s.reference_path.path_id}".encode())
        for arr in (s.history_xy_m, s.future_xy_m, s.neighbour_history_xy_m):
            digest.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        digest.update(np.ascontiguousarray(s.neighbour_history_valid).tobytes())
    return digest.hexdigest()[:16]
