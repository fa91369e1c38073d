"""The service's track store: per scene, every agent's last H observed positions
and a constant-velocity Kalman state (predictors.kalman: the filterpy model,
batched over the scene's agents; tests check it against filterpy's filter).

Agents appear (a new id), vanish (missing from a frame: their history gets a
gap, their filter is only advanced) and reappear; an agent missing for more
than `drop_after_frames` is forgotten. An id that comes back as a different
agent type, or further away than `max_speed_mps` allows, is a reused id: its
old track is dropped and a new one starts (counted by the caller).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

from predictors.kalman import CvKalman, KalmanState
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import FRAME_PERIOD_S, HISTORY_FRAMES, AgentType

DROP_AFTER_FRAMES: Final = 10
MAX_SPEED_MPS: Final = 60.0


@dataclass(frozen=True)
class TrackConfig:
    history_frames: int = HISTORY_FRAMES
    drop_after_frames: int = DROP_AFTER_FRAMES
    max_speed_mps: float = MAX_SPEED_MPS


@dataclass(eq=False)
class SceneTracks:
    """A scene's agents in slots (A of them): ids (A,), history_xy_m (A, H, 2)
    with history_valid (A, H) (the last column is the newest frame), last_seen
    (A,) frame, agent types, routes, sizes, and the Kalman state (A rows)."""

    config: TrackConfig = field(default_factory=TrackConfig)
    ids: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    history_xy_m: FloatArray = field(default_factory=lambda: np.zeros((0, HISTORY_FRAMES, 2)))
    history_valid: BoolArray = field(default_factory=lambda: np.zeros((0, HISTORY_FRAMES), bool))
    last_seen: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    agent_types: list[AgentType] = field(default_factory=list)
    routes: list[str | None] = field(default_factory=list)
    length_m: FloatArray = field(default_factory=lambda: np.zeros(0))
    width_m: FloatArray = field(default_factory=lambda: np.zeros(0))
    kalman: KalmanState = field(
        default_factory=lambda: KalmanState(np.zeros((0, 4)), np.zeros((0, 4, 4)))
    )
    frame: int = -1

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def slot_of(self) -> dict[int, int]:
        return {int(i): k for k, i in enumerate(self.ids)}


@dataclass(frozen=True)
class TrackUpdate:
    """What one frame did: slots (N,) of the frame's agents in the store after
    it (row i = the frame's agent i); new (N,) agents seen for the first time
    (or again after being dropped or reused); reused ids; dropped ids."""

    slots: IntArray
    new: BoolArray
    reused: tuple[int, ...]
    dropped: tuple[int, ...]


class TrackStore:
    """Updates SceneTracks with a frame's observations (module docstring)."""

    def __init__(self, config: TrackConfig = TrackConfig(), kalman: CvKalman | None = None) -> None:
        self.config = config
        self.kalman = kalman or CvKalman()

    def update(
        self,
        tracks: SceneTracks,
        frame: int,
        ids: IntArray,
        agent_types: tuple[AgentType, ...],
        xy_m: FloatArray,
        routes: tuple[str | None, ...],
        length_m: FloatArray,
        width_m: FloatArray,
    ) -> tuple[SceneTracks, TrackUpdate]:
        """The store after `frame` (which must be later than the last one)."""
        if frame <= tracks.frame:
            raise ValueError(f"frame {frame} is not after the last frame {tracks.frame}")
        cfg = self.config
        gap = frame - tracks.frame if tracks.frame >= 0 else 1
        xy = np.asarray(xy_m, dtype=np.float64)
        ids = np.asarray(ids, dtype=np.int64)
        # Age everyone by the gap: histories shift left, filters advance.
        shift = min(gap, cfg.history_frames)
        hist = np.roll(tracks.history_xy_m, -shift, axis=1)
        valid = np.roll(tracks.history_valid, -shift, axis=1)
        valid[:, -shift:] = False
        # A track unseen for more than drop_after_frames is forgotten below, so the
        # filters never need more steps than that: the work is bounded whatever
        # the frame ids say (a frame id 2**62 ahead costs what a gap of 11 does).
        steps = min(gap, cfg.drop_after_frames + 1)
        kalman = self.kalman.advance(tracks.kalman, steps) if len(tracks) else tracks.kalman
        slot = tracks.slot_of()
        found = np.array([slot.get(i, -1) for i in ids.tolist()], dtype=np.int64)
        # A known id that changed type or jumped further than it could have moved
        # is a reused id: a new track; the old slot is dropped below.
        rows = np.flatnonzero(found >= 0)
        k = found[rows]
        jump = np.hypot(*(xy[rows] - tracks.kalman.xy_m[k]).T)
        limit = cfg.max_speed_mps * FRAME_PERIOD_S * (frame - tracks.last_seen[k]) + 5.0
        retyped = [agent_types[r] is not tracks.agent_types[j] for r, j in zip(rows, k.tolist())]
        reused_rows = rows[np.asarray(retyped, dtype=bool) | (jump > limit)]
        reused: list[int] = ids[reused_rows].tolist()
        found[reused_rows] = -1
        keep = (frame - tracks.last_seen) <= cfg.drop_after_frames
        reused_slots = [slot[i] for i in reused]
        keep[reused_slots] = False
        keep[found[found >= 0]] = True
        dropped = tuple(int(i) for i in tracks.ids[~keep] if int(i) not in reused)
        # Existing agents seen now: new column, Kalman correction.
        seen = found >= 0
        old_rows = found[seen]
        hist[old_rows, -1] = xy[seen]
        valid[old_rows, -1] = True
        last_seen = tracks.last_seen.copy()
        last_seen[old_rows] = frame
        observed = np.zeros((len(tracks), 2))
        observed_mask = np.zeros(len(tracks), bool)
        observed[old_rows] = xy[seen]
        observed_mask[old_rows] = True
        if len(tracks):
            kalman = self.kalman.correct(kalman, observed, observed_mask)
        types = list(tracks.agent_types)
        routes_now = list(tracks.routes)
        length, width = tracks.length_m.copy(), tracks.width_m.copy()
        for row, k in zip(np.flatnonzero(seen).tolist(), old_rows.tolist()):
            routes_now[k] = routes[row]
            length[k], width[k] = length_m[row], width_m[row]
        # Drop, then append the new agents.
        keep_idx = np.flatnonzero(keep)
        remap = np.full(len(tracks), -1, np.int64)
        remap[keep_idx] = np.arange(len(keep_idx))
        new_rows = np.flatnonzero(~seen)
        fresh = self.kalman.init(xy[new_rows])
        new_hist = np.zeros((len(new_rows), cfg.history_frames, 2))
        new_hist[:, -1] = xy[new_rows]
        new_valid = np.zeros((len(new_rows), cfg.history_frames), bool)
        new_valid[:, -1] = True
        out = SceneTracks(
            config=cfg,
            ids=np.concatenate([tracks.ids[keep_idx], ids[new_rows]]),
            history_xy_m=np.concatenate([hist[keep_idx], new_hist]),
            history_valid=np.concatenate([valid[keep_idx], new_valid]),
            last_seen=np.concatenate([last_seen[keep_idx], np.full(len(new_rows), frame)]),
            agent_types=[types[k] for k in keep_idx] + [agent_types[r] for r in new_rows],
            routes=[routes_now[k] for k in keep_idx] + [routes[r] for r in new_rows],
            length_m=np.concatenate([length[keep_idx], np.asarray(length_m)[new_rows]]),
            width_m=np.concatenate([width[keep_idx], np.asarray(width_m)[new_rows]]),
            kalman=KalmanState(
                np.concatenate([kalman.mean[keep_idx], fresh.mean]),
                np.concatenate([kalman.cov[keep_idx], fresh.cov]),
            ),
            frame=frame,
        )
        slots = np.empty(len(ids), np.int64)
        slots[seen] = remap[old_rows]
        slots[new_rows] = len(keep_idx) + np.arange(len(new_rows))
        return out, TrackUpdate(slots, ~seen, tuple(reused), dropped)
