"""Typed, frozen data shared by every layer: tracks, frame snapshots, samples.

Shape contracts are stated in each class docstring. Positions are world metres
(float64 in this layer, where absolute map coordinates of a few kilometres must
keep millimetres); models and the wire use float32.
Validity is an explicit boolean mask, never a magic value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.geometry import ReferencePath

# INTERACTION recordings are sampled at 10 Hz (dataset paper, section III):
# frame_id is 1-based and timestamp_ms = 100 * frame_id in the published files.
FRAME_PERIOD_S: Final = 0.1
FRAME_PERIOD_MS: Final = 100
HISTORY_FRAMES: Final = 10
FUTURE_FRAMES: Final = 30


class AgentType(str, Enum):
    """Agent categories as spelled in INTERACTION files, plus OTHER for any
    value a file in the wild carries that the dataset does not define."""

    CAR = "car"
    TRUCK = "truck"
    PEDESTRIAN_BICYCLE = "pedestrian/bicycle"
    PEDESTRIAN = "pedestrian"
    BICYCLE = "bicycle"
    OTHER = "other"

    @property
    def is_vehicle(self) -> bool:
        return self is AgentType.CAR or self is AgentType.TRUCK


# The box of an agent whose size is unknown (length, width), metres: what Rerun
# draws and what the planner assumes for a neighbour's length.
DEFAULT_BOX_M: Final = {
    AgentType.CAR: (4.5, 1.8),
    AgentType.TRUCK: (8.0, 2.5),
    AgentType.PEDESTRIAN_BICYCLE: (1.2, 0.7),
    AgentType.PEDESTRIAN: (0.7, 0.7),
    AgentType.BICYCLE: (1.8, 0.6),
    AgentType.OTHER: (4.0, 1.8),
}


def boxes_or_default_m(
    agent_types: Sequence[AgentType], length_m: FloatArray, width_m: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """(N,) lengths and widths with every unknown size (NaN, or 0 in a file
    without boxes) replaced by its agent type's DEFAULT_BOX_M."""
    default = np.array([DEFAULT_BOX_M[t] for t in agent_types], dtype=np.float64).reshape(-1, 2)
    length = np.asarray(length_m, dtype=np.float64)
    width = np.asarray(width_m, dtype=np.float64)
    unknown = ~(np.isfinite(length) & np.isfinite(width) & (length > 0) & (width > 0))
    return np.where(unknown, default[:, 0], length), np.where(unknown, default[:, 1], width)


class Source(str, Enum):
    """Which predictor a prediction comes from: the social LSTM (E2E), the
    planner (PLAN) or the constant-velocity Kalman filter (CV: an agent without
    a full history or a route). The wire, Rerun, the decision log, evaluation
    and the experiment tables all spell sources with these values."""

    E2E = "e2e"
    PLAN = "plan"
    CV = "cv"


class TrackFormat(str, Enum):
    """The INTERACTION file variants, told apart by their header."""

    VEHICLE = "vehicle"  # track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width
    PEDESTRIAN = "pedestrian"  # track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy
    CHALLENGE_VEHICLE = "challenge_vehicle"  # case_id, then the vehicle columns
    CHALLENGE_PEDESTRIAN = "challenge_pedestrian"  # case_id, then the pedestrian columns

    @property
    def has_case(self) -> bool:
        return self in (TrackFormat.CHALLENGE_VEHICLE, TrackFormat.CHALLENGE_PEDESTRIAN)

    @property
    def has_box(self) -> bool:
        """Whether rows carry psi_rad, length and width."""
        return self in (TrackFormat.VEHICLE, TrackFormat.CHALLENGE_VEHICLE)


@dataclass(frozen=True)
class AgentKey:
    """Identifies a track within a recording: prediction-challenge files reuse
    track ids across cases, so the case is part of the key (None elsewhere).

    `prefix` holds the ASCII letters some files put before the number (INTERACTION
    pedestrian/bicycle tracks are written `P1`, `P12`): `str(key)` is the id as
    written, e.g. `P12`, or `3:P12` within case 3. Keys order by (case, prefix,
    track_id), a case of None before any case."""

    case_id: int | None
    track_id: int
    prefix: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.prefix, str) or not (
            self.prefix == "" or (self.prefix.isascii() and self.prefix.isalpha())
        ):
            raise ValueError(f"AgentKey: prefix must be ASCII letters or '', not {self.prefix!r}")

    def __str__(self) -> str:
        track = f"{self.prefix}{self.track_id}"
        return track if self.case_id is None else f"{self.case_id}:{track}"

    @property
    def sort_key(self) -> tuple[bool, int, str, int]:
        return (self.case_id is not None, self.case_id or 0, self.prefix, self.track_id)

    def __lt__(self, other: object) -> bool:
        if not isinstance(other, AgentKey):
            return NotImplemented
        return self.sort_key < other.sort_key

    def __le__(self, other: object) -> bool:
        if not isinstance(other, AgentKey):
            return NotImplemented
        return self.sort_key <= other.sort_key

    def __gt__(self, other: object) -> bool:
        if not isinstance(other, AgentKey):
            return NotImplemented
        return self.sort_key > other.sort_key

    def __ge__(self, other: object) -> bool:
        if not isinstance(other, AgentKey):
            return NotImplemented
        return self.sort_key >= other.sort_key


def _same_arrays(a: object, b: object) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


@dataclass(frozen=True, eq=False)
class Track:
    """One agent's observed trajectory over T frames (strictly increasing frame ids,
    gaps allowed).

    frame_ids (T,) int64; timestamp_ms (T,) int64; xy_m (T, 2) world position;
    velocity_mps (T, 2) world velocity; heading_rad (T,) yaw, or None where the
    file has no psi_rad (pedestrian files, boxless rows of vehicle files);
    length_m / width_m the box (both finite and > 0), or both None. Positions,
    velocities and headings are finite.
    """

    key: AgentKey
    agent_type: AgentType
    frame_ids: IntArray
    timestamp_ms: IntArray
    xy_m: FloatArray
    velocity_mps: FloatArray
    heading_rad: FloatArray | None = None
    length_m: float | None = None
    width_m: float | None = None

    def __post_init__(self) -> None:
        n = self.frame_ids.shape[0]
        if self.frame_ids.ndim != 1 or n == 0:
            raise ValueError(f"track {self.key}: frame_ids must be a non-empty (T,) array")
        if np.any(np.diff(self.frame_ids) <= 0):
            raise ValueError(f"track {self.key}: frame_ids must be strictly increasing")
        for name, shape in (("timestamp_ms", (n,)), ("xy_m", (n, 2)), ("velocity_mps", (n, 2))):
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"track {self.key}: {name} has shape {getattr(self, name).shape}, want {shape}"
                )
        if self.heading_rad is not None and self.heading_rad.shape != (n,):
            raise ValueError(f"track {self.key}: heading_rad has shape {self.heading_rad.shape}")
        for name in ("xy_m", "velocity_mps", "heading_rad"):
            values = getattr(self, name)
            if values is not None and not np.isfinite(values).all():
                raise ValueError(f"track {self.key}: {name} has NaN or infinite values")
        if (self.length_m is None) != (self.width_m is None):
            raise ValueError(
                f"track {self.key}: length_m and width_m must be both set or both None"
            )
        for name in ("length_m", "width_m"):
            size = getattr(self, name)
            if size is not None and not (0.0 < size < math.inf):
                raise ValueError(f"track {self.key}: {name} must be finite and > 0, not {size!r}")

    def __len__(self) -> int:
        return int(self.frame_ids.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Track):
            return NotImplemented
        return (
            self.key == other.key
            and self.agent_type == other.agent_type
            and self.length_m == other.length_m
            and self.width_m == other.width_m
            and all(
                _same_arrays(getattr(self, f), getattr(other, f))
                for f in ("frame_ids", "timestamp_ms", "xy_m", "velocity_mps", "heading_rad")
            )
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def speed_mps(self) -> FloatArray:
        """(T,) speed from the recorded velocity."""
        return np.hypot(self.velocity_mps[:, 0], self.velocity_mps[:, 1])

    @property
    def yaw_rad(self) -> FloatArray:
        """(T,) heading: psi_rad where recorded, else the velocity direction."""
        if self.heading_rad is not None:
            return self.heading_rad
        return np.arctan2(self.velocity_mps[:, 1], self.velocity_mps[:, 0])

    @property
    def runs(self) -> list[slice]:
        """Row slices of the track's contiguous stretches (consecutive frame ids)."""
        breaks = np.flatnonzero(np.diff(self.frame_ids) != 1) + 1
        edges = np.r_[0, breaks, len(self)]
        return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]

    @property
    def first_frame(self) -> int:
        return int(self.frame_ids[0])

    @property
    def last_frame(self) -> int:
        return int(self.frame_ids[-1])


@dataclass(frozen=True, eq=False)
class Recording:
    """Every track of one file. `extra_columns` names columns the file carried
    beyond the format's own (kept out of the types, reported by `data inspect`)."""

    source: str
    format: TrackFormat
    tracks: tuple[Track, ...]
    extra_columns: tuple[str, ...] = ()
    defaulted_agent_type: bool = False

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Recording):
            return NotImplemented
        return self.format == other.format and self.tracks == other.tracks

    __hash__ = None  # type: ignore[assignment]

    @property
    def case_ids(self) -> tuple[int | None, ...]:
        """Distinct cases in order of first appearance (a single None outside challenge files)."""
        return tuple(dict.fromkeys(t.key.case_id for t in self.tracks))

    def tracks_of_case(self, case_id: int | None) -> tuple[Track, ...]:
        return tuple(t for t in self.tracks if t.key.case_id == case_id)

    def frames(self, case_id: int | None = None) -> list[SceneFrame]:
        """Per-frame snapshots of one case (or of the whole file), in frame order."""
        return scene_frames(self.tracks_of_case(case_id))


@dataclass(frozen=True, eq=False)
class SceneFrame:
    """Every agent present at one frame. N agents.

    keys (N,); agent_types (N,); xy_m, velocity_mps (N, 2); heading_rad (N,)
    (velocity direction where the file has no yaw); length_m, width_m (N,)
    (NaN-free: 0 where the file has no box, see `has_box`).
    """

    frame_id: int
    timestamp_ms: int
    keys: tuple[AgentKey, ...]
    agent_types: tuple[AgentType, ...]
    xy_m: FloatArray
    velocity_mps: FloatArray
    heading_rad: FloatArray
    length_m: FloatArray
    width_m: FloatArray
    has_box: BoolArray

    def __len__(self) -> int:
        return len(self.keys)


def scene_frames(tracks: tuple[Track, ...] | list[Track]) -> list[SceneFrame]:
    """Regroup tracks (rows by agent) into frames (rows by time)."""
    if not tracks:
        return []
    frame_ids = np.concatenate([t.frame_ids for t in tracks])
    stamps = np.concatenate([t.timestamp_ms for t in tracks])
    owner = np.concatenate([np.full(len(t), i) for i, t in enumerate(tracks)])
    xy = np.concatenate([t.xy_m for t in tracks])
    vel = np.concatenate([t.velocity_mps for t in tracks])
    yaw = np.concatenate([t.yaw_rad for t in tracks])
    length = np.array([t.length_m or 0.0 for t in tracks])[owner]
    width = np.array([t.width_m or 0.0 for t in tracks])[owner]
    boxed = np.array([t.length_m is not None for t in tracks])[owner]
    order = np.lexsort((owner, frame_ids))
    frame_ids, owner = frame_ids[order], owner[order]
    starts = np.flatnonzero(np.r_[True, np.diff(frame_ids) != 0])
    ends = np.r_[starts[1:], len(order)]
    out = []
    for a, b in zip(starts, ends):
        idx = order[a:b]
        out.append(
            SceneFrame(
                frame_id=int(frame_ids[a]),
                timestamp_ms=int(stamps[idx[0]]),
                keys=tuple(tracks[i].key for i in owner[a:b]),
                agent_types=tuple(tracks[i].agent_type for i in owner[a:b]),
                xy_m=xy[idx],
                velocity_mps=vel[idx],
                heading_rad=yaw[idx],
                length_m=length[idx],
                width_m=width[idx],
                has_box=boxed[idx],
            )
        )
    return out


@dataclass(frozen=True, eq=False)
class Sample:
    """One prediction example: a 40-frame window of a target agent, H = 10 history
    frames ending at the current frame `frame_id`, F = 30 future frames, and K
    neighbours present at the current frame within the neighbour radius.

    history_xy_m (H, 2), future_xy_m (F, 2): the target, world frame, always fully
    valid (a target must be observed in all H + F frames).
    history_velocity_mps (H, 2), current_heading_rad: as recorded.
    neighbour_history_xy_m (K, H, 2) with neighbour_history_valid (K, H): False
    where a neighbour had not yet entered (rows are zero there).
    neighbour_future_xy_m (K, F, 2) with neighbour_future_valid (K, F): False after a
    neighbour leaves; for evaluation and label making only, never a model input.
    neighbour_length_m / neighbour_width_m (K,); reference_path the target's,
    neighbour_paths the neighbours' (same order as neighbour_keys).
    """

    target: AgentKey
    source: str
    frame_id: int
    timestamp_ms: int
    agent_type: AgentType
    length_m: float
    width_m: float
    history_xy_m: FloatArray
    history_velocity_mps: FloatArray
    current_heading_rad: float
    future_xy_m: FloatArray
    reference_path: ReferencePath
    neighbour_keys: tuple[AgentKey, ...]
    neighbour_history_xy_m: FloatArray
    neighbour_history_valid: BoolArray
    neighbour_future_xy_m: FloatArray
    neighbour_future_valid: BoolArray
    neighbour_length_m: FloatArray
    neighbour_width_m: FloatArray
    neighbour_paths: tuple[ReferencePath, ...] = field(default=())
    route_id: str | None = None

    def __post_init__(self) -> None:
        k = len(self.neighbour_keys)
        h, f = self.history_xy_m.shape[0], self.future_xy_m.shape[0]
        expected = {
            "history_xy_m": (h, 2),
            "history_velocity_mps": (h, 2),
            "future_xy_m": (f, 2),
            "neighbour_history_xy_m": (k, h, 2),
            "neighbour_history_valid": (k, h),
            "neighbour_future_xy_m": (k, f, 2),
            "neighbour_future_valid": (k, f),
            "neighbour_length_m": (k,),
            "neighbour_width_m": (k,),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"sample {self.target}@{self.frame_id}: {name} has shape "
                    f"{getattr(self, name).shape}, want {shape}"
                )
        if self.neighbour_paths and len(self.neighbour_paths) != k:
            raise ValueError(f"sample {self.target}@{self.frame_id}: one path per neighbour")

    @property
    def current_xy_m(self) -> FloatArray:
        """(2,) the target's position at the current frame: the origin models centre on."""
        return self.history_xy_m[-1]

    @property
    def current_speed_mps(self) -> float:
        return float(np.hypot(*self.history_velocity_mps[-1]))
