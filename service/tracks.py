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

from collections.abc import Sequence
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Final, TypeVar

import numpy as np

from predictors.kalman import CvKalman, KalmanState
from replay.arrays import BoolArray, Float32Array, FloatArray, IntArray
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
        velocity_mps: FloatArray | Float32Array | None = None,
    ) -> tuple[SceneTracks, TrackUpdate]:
        """The store after `frame` (which must be later than the last one).
        Slots: the kept tracks in their order, then the new ones in the frame's.
        velocity_mps (N, 2): the observed velocities, which start the new
        agents' filters (predictors.kalman.CvKalman.init; None: at rest)."""
        if frame <= tracks.frame:
            raise ValueError(f"frame {frame} is not after the last frame {tracks.frame}")
        cfg = self.config
        n_old, h = len(tracks), cfg.history_frames
        gap = frame - tracks.frame if tracks.frame >= 0 else 1
        xy = np.asarray(xy_m, dtype=np.float64)
        ids = np.asarray(ids, dtype=np.int64)
        found = rows_of(tracks.ids, ids)  # each agent's slot before the frame, -1 if new
        # A known id that changed type or jumped further than it could have moved
        # is a reused id: a new track; the old slot is dropped below.
        rows = np.flatnonzero(found >= 0)
        k = found[rows]
        jump = np.hypot(*(xy[rows] - tracks.kalman.mean[k, :2]).T)
        limit = cfg.max_speed_mps * FRAME_PERIOD_S * (frame - tracks.last_seen[k]) + 5.0
        old_types = _type_codes(tracks.agent_types)[k]
        retyped = _type_codes(agent_types)[rows] != old_types
        reused_rows = rows[retyped | (jump > limit)]
        reused_slots = found[reused_rows]
        found[reused_rows] = -1
        seen = found >= 0
        old_rows = found[seen]  # the slots of the agents seen again
        keep = (frame - tracks.last_seen) <= cfg.drop_after_frames
        keep[reused_slots] = False
        keep[old_rows] = True
        gone = ~keep
        gone[reused_slots] = False
        dropped = tuple(tracks.ids[gone].tolist())
        # The new slots: the kept tracks in their order, then the new agents.
        keep_idx = np.flatnonzero(keep)
        new_rows = np.flatnonzero(~seen)
        n_keep, n_new = len(keep_idx), len(new_rows)
        remap = np.cumsum(keep) - 1  # old slot -> new slot where kept
        slots = np.empty(len(ids), np.int64)
        slots[seen] = seen_slots = remap[old_rows]
        slots[new_rows] = n_keep + np.arange(n_new)
        # Each new slot's type, route and size: the frame's where seen, else kept.
        source = np.concatenate([keep_idx, n_old + new_rows])
        source[seen_slots] = n_old + np.flatnonzero(seen)
        pool_routes = list(tracks.routes) + list(routes)
        pool_types = tracks.agent_types + list(agent_types)
        # Histories shift left by the gap (np.roll: the oldest columns wrap
        # around, invalid); the seen agents get a new last column.
        shift = min(gap, h)
        old_hist, old_valid = tracks.history_xy_m[keep_idx], tracks.history_valid[keep_idx]
        hist = np.zeros((n_keep + n_new, h, 2))
        valid = np.zeros((n_keep + n_new, h), bool)
        hist[:n_keep, : h - shift] = old_hist[:, shift:]
        hist[:n_keep, h - shift :] = old_hist[:, :shift]
        valid[:n_keep, : h - shift] = old_valid[:, shift:]
        hist[slots, -1] = xy
        valid[slots, -1] = True
        last_seen = np.empty(n_keep + n_new, np.int64)
        last_seen[:n_keep] = tracks.last_seen[keep_idx]
        last_seen[slots] = frame
        # Filters: the kept ones advance by the gap (a track unseen for more than
        # drop_after_frames is forgotten, so they never need more steps than
        # that: the work is bounded whatever the frame ids say), the seen ones
        # are corrected, the new ones start.
        steps = min(gap, cfg.drop_after_frames + 1)
        if n_keep:
            old = tracks.kalman
            everyone = n_keep == n_old  # no track dropped: no selection
            mean, cov = self.kalman.advance_and_correct(
                old.mean if everyone else old.mean[keep_idx],
                old.cov if everyone else old.cov[keep_idx],
                steps,
                seen_slots,
                xy[seen],
            )
        if n_new:
            v = None if velocity_mps is None else velocity_mps[new_rows]
            fresh = self.kalman.init(xy[new_rows], v)
            mean = np.concatenate([mean, fresh.mean]) if n_keep else fresh.mean
            cov = np.concatenate([cov, fresh.cov]) if n_keep else fresh.cov
        elif not n_keep:
            mean, cov = np.zeros((0, 4)), np.zeros((0, 4, 4))
        out = SceneTracks(
            config=cfg,
            ids=np.concatenate([tracks.ids[keep_idx], ids[new_rows]]),
            history_xy_m=hist,
            history_valid=valid,
            last_seen=last_seen,
            agent_types=_take(pool_types, source),
            routes=_take(pool_routes, source),
            length_m=np.concatenate([tracks.length_m, np.asarray(length_m, np.float64)])[source],
            width_m=np.concatenate([tracks.width_m, np.asarray(width_m, np.float64)])[source],
            kalman=KalmanState(mean, cov),
            frame=frame,
        )
        return out, TrackUpdate(slots, ~seen, tuple(ids[reused_rows].tolist()), dropped)


_TYPE_CODE: Final = {t: i for i, t in enumerate(AgentType)}
_T = TypeVar("_T")


def _type_codes(types: Sequence[AgentType]) -> IntArray:
    return np.fromiter(map(_TYPE_CODE.__getitem__, types), np.int64, len(types))


def _take(items: list[_T], index: IntArray) -> list[_T]:
    """[items[i] for i in index], the loop in C."""
    if len(index) == 0:
        return []
    if len(index) == 1:
        return [items[int(index[0])]]
    return list(itemgetter(*index.tolist())(items))


def rows_of(ids: IntArray, keys: IntArray) -> IntArray:
    """(P,) the row of each key in the (N,) distinct ids, -1 where absent."""
    keys = np.asarray(keys, dtype=np.int64)
    if len(ids) == 0:
        return np.full(keys.shape, -1, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    ordered = ids[order]
    pos = np.searchsorted(ordered, keys)
    np.minimum(pos, len(ids) - 1, out=pos)
    return np.where(ordered[pos] == keys, order[pos], -1)
