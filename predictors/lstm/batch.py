"""Model inputs: Samples (offline) or raw track-store arrays (online) -> one batch.

Every coordinate of a batch is in the target's *local frame*: translated so that
the target's current position (the last history frame) is the origin (paper,
Appendix B: "All agents' coordinates are centered based on the current position
of the target"). The axes are the world axes in the default `Frame.CENTRED`
(the paper's form: the model sees absolute headings, so it can learn where the
exits of a training map lie, and it is *not* rotation invariant).
`Frame.PATH_ALIGNED` also rotates so that +x is the reference path's direction
at the target: a rotation-invariant model, an option that changes how the model
generalises to new exits and maps (experiments I and II), never the default.

Layout. A batch holds R *motion rows*, each one agent's history relative to
that agent's own last valid position (what the shared motion encoder reads),
and per target the row of the target and of each neighbour slot, plus each
neighbour's current offset from the target. In the centred frame the motion
rows do not depend on the target, so an agent that neighbours several targets
of a frame is one row, encoded once; in the path-aligned frame each (target,
neighbour) pair has its own row. `target_history_m` and `neighbour_history_m`
give the familiar (B, H, 2) / (B, K, H, 2) views.

Both entry points, `batch_from_samples` and `batch_from_scene`, go through
`build_batch`, so training and the service see identical inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Final

import numpy as np
import torch

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.geometry import HINT_WINDOW_M, ReferencePath
from replay.path_bank import PathBank
from replay.types import Sample

PATH_POINTS: Final = 20
PATH_STEP_M: Final = 2.0
MAX_NEIGHBOURS: Final = 16
NEIGHBOUR_RADIUS_M: Final = 30.0  # as replay.samples.NEIGHBOUR_RADIUS_M
PROJECTION_CHUNK: Final = 1024  # targets projected at once (path_s_now_m)


class Frame(str, Enum):
    """Which local frame the model works in (module docstring)."""

    CENTRED = "centred"
    PATH_ALIGNED = "path_aligned"


@dataclass(frozen=True)
class BatchConfig:
    """How a target's scene becomes model input.

    Neighbours: agents whose last valid position is within `neighbour_radius_m`
    of the target's current position, the nearest `max_neighbours` of them.
    Path: `path_points` points of the reference path every `path_step_m` of arc
    length, starting at the target's own projection (so the first point encodes
    its lateral offset).
    """

    frame: Frame = Frame.CENTRED
    max_neighbours: int = MAX_NEIGHBOURS
    neighbour_radius_m: float = NEIGHBOUR_RADIUS_M
    path_points: int = PATH_POINTS
    path_step_m: float = PATH_STEP_M

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "frame", Frame(self.frame))
        except ValueError:
            raise ValueError(
                f"BatchConfig.frame must be one of {[f.value for f in Frame]}, got {self.frame!r}"
            ) from None
        if self.max_neighbours < 0:
            raise ValueError(f"BatchConfig.max_neighbours must be >= 0, got {self.max_neighbours}")
        if self.path_points < 1:
            raise ValueError(f"BatchConfig.path_points must be >= 1, got {self.path_points}")
        for name in ("neighbour_radius_m", "path_step_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BatchConfig.{name} must be > 0, got {getattr(self, name)}")


DEFAULT_BATCH: Final = BatchConfig()


@dataclass(frozen=True, eq=False)
class AgentBatch:
    """B targets, K neighbour slots, R motion rows, H history frames, P path
    points, F future frames. Tensors are float32 (indices int64), metres, in
    each target's local frame.

    motion_m (R, H, 2): an agent's history relative to its own last valid
    position (local axes), zero where motion_valid (R, H) is False.
    target_row (B,): each target's row; neighbour_row (B, K): each neighbour
    slot's row (0 where neighbour_mask (B, K) is False); neighbour_offset_m
    (B, K, 2): the neighbour's last valid position in the target's frame.
    Used slots come first, nearest first.
    path_ahead_m (B, P, 2); future_m (B, F, 2) or None (labels, training only).
    origin_xy_m (B, 2) float64 world position of each local origin; rotation
    (B, 2, 2) float64 whose columns are the local axes in world coordinates:
    local = (world - origin) @ rotation, world = local @ rotation.T + origin.
    path_s_m (B,) float64 the target's current arc length on its path.
    frame: the local frame the batch was built in.
    """

    motion_m: torch.Tensor
    motion_valid: torch.Tensor
    target_row: torch.Tensor
    neighbour_row: torch.Tensor
    neighbour_mask: torch.Tensor
    neighbour_offset_m: torch.Tensor
    path_ahead_m: torch.Tensor
    future_m: torch.Tensor | None
    origin_xy_m: FloatArray
    rotation: FloatArray
    path_s_m: FloatArray
    frame: Frame = Frame.CENTRED

    def __len__(self) -> int:
        return int(self.target_row.shape[0])

    @property
    def neighbour_slots(self) -> int:
        return int(self.neighbour_row.shape[1])

    @property
    def history_frames(self) -> int:
        return int(self.motion_m.shape[1])

    @property
    def target_history_m(self) -> torch.Tensor:
        """(B, H, 2) the target's history (it ends at the origin)."""
        return self.motion_m[self.target_row]

    @property
    def neighbour_valid(self) -> torch.Tensor:
        """(B, K, H) validity of each neighbour slot's history."""
        return self.motion_valid[self.neighbour_row] & self.neighbour_mask[..., None]

    @property
    def neighbour_history_m(self) -> torch.Tensor:
        """(B, K, H, 2) the neighbours' histories, zero where not valid."""
        xy = self.motion_m[self.neighbour_row] + self.neighbour_offset_m[:, :, None]
        return torch.where(self.neighbour_valid[..., None], xy, 0.0)

    def to_world(self, local_xy_m: FloatArray) -> FloatArray:
        """(B, T, 2) local positions -> world, float64."""
        local = np.asarray(local_xy_m, dtype=np.float64)
        return np.einsum("btj,bij->bti", local, self.rotation) + self.origin_xy_m[:, None, :]

    def to_local(self, world_xy_m: FloatArray) -> FloatArray:
        """(B, T, 2) world positions -> local, float64."""
        world = np.asarray(world_xy_m, dtype=np.float64)
        return np.einsum("bti,bij->btj", world - self.origin_xy_m[:, None, :], self.rotation)

    def select(self, index: IntArray | Sequence[int] | slice) -> AgentBatch:
        """A sub-batch of targets, keeping only the rows they use, neighbour slots
        trimmed to the most any target uses."""
        idx = np.arange(len(self))[index]
        t_idx = torch.as_tensor(idx, dtype=torch.long)
        mask = self.neighbour_mask[t_idx]
        k = max(int(mask.sum(dim=1).max()) if len(idx) else 0, 1)
        mask = mask[:, :k]
        nb_row = self.neighbour_row[t_idx, :k]
        t_row = self.target_row[t_idx]
        used, inverse = torch.unique(torch.cat([t_row, nb_row[mask]]), return_inverse=True)
        new_nb = torch.zeros_like(nb_row)
        new_nb[mask] = inverse[len(t_row) :]
        return AgentBatch(
            motion_m=self.motion_m[used],
            motion_valid=self.motion_valid[used],
            target_row=inverse[: len(t_row)],
            neighbour_row=new_nb,
            neighbour_mask=mask,
            neighbour_offset_m=self.neighbour_offset_m[t_idx, :k],
            path_ahead_m=self.path_ahead_m[t_idx],
            future_m=None if self.future_m is None else self.future_m[t_idx],
            origin_xy_m=self.origin_xy_m[idx],
            rotation=self.rotation[idx],
            path_s_m=self.path_s_m[idx],
            frame=self.frame,
        )


def _last_valid(xy_m: FloatArray, valid: BoolArray) -> tuple[FloatArray, BoolArray]:
    """(A, 2) position at the last valid step of (A, H, 2) (zeros where none
    is) and (A,) whether there is one."""
    h = valid.shape[-1]
    last = h - 1 - np.argmax(valid[:, ::-1], axis=-1)
    out = xy_m[np.arange(len(xy_m)), last]
    has_valid = np.asarray(valid.any(axis=1))
    return np.where(has_valid[:, None], out, 0.0), has_valid


def _trajectory_start(history_xy_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(N,) the heading each (N, H, 2) history sets off in (towards its first
    point at least 1 m from the start; NaN where none is) and (N,) the distance
    it travels, as ReferencePath.project_trajectory reckons them."""
    n, h = history_xy_m.shape[:2]
    first = history_xy_m[:, 0]
    moved = np.hypot(*(history_xy_m - first[:, None]).transpose(2, 0, 1))  # (N, H)
    away = moved >= 1.0
    step = history_xy_m[np.arange(n), np.argmax(away, axis=1)] - first
    heading = np.where(away.any(axis=1), np.arctan2(step[:, 1], step[:, 0]), np.nan)
    # summed in order, as replay.geometry.arc_length_m does
    steps = np.hypot(*np.diff(history_xy_m, axis=1).transpose(2, 0, 1))  # (N, H-1)
    travelled = np.cumsum(steps, axis=1)[:, -1] if h > 1 else np.zeros(n)
    return heading, travelled


def path_s_now_m(
    paths: Sequence[ReferencePath],
    history_xy_m: FloatArray,
    s_hint_m: Sequence[float | None] | FloatArray | None = None,
) -> FloatArray:
    """(B,) arc length of the last point of each (B, H, 2) history on its path:
    the whole history projected continuously (the last value of ReferencePath.
    project_trajectory: the first point onto a segment running the way the
    history sets off, the last searched near that plus the distance travelled),
    or, given a hint (an online tracker's previous s; None or NaN: none), only
    the last point within HINT_WINDOW_M of it. Vectorised over all targets
    (a PathBank of the paths), in chunks of PROJECTION_CHUNK."""
    bank, which = PathBank.of(paths)
    return _s_now_m(bank, which, np.asarray(history_xy_m, dtype=np.float64), s_hint_m)


def _s_now_m(
    bank: PathBank,
    which: IntArray,
    xy: FloatArray,
    s_hint_m: Sequence[float | None] | FloatArray | None,
    s_known_m: FloatArray | None = None,
) -> FloatArray:
    """path_s_now_m's projection, except for the rows whose s_known_m (B,) is
    finite: those are taken as they are."""
    b = len(which)
    out = np.full(b, np.nan) if s_known_m is None else np.array(s_known_m, dtype=np.float64)
    hints = np.full(b, np.nan) if s_hint_m is None else _float_hints(s_hint_m)
    todo = np.flatnonzero(~np.isfinite(out))
    for start in range(0, len(todo), PROJECTION_CHUNK):
        rows = todo[start : start + PROJECTION_CHUNK]
        w, h, last = which[rows], hints[rows], xy[rows, -1]
        free = np.isnan(h)
        window = np.full(len(w), HINT_WINDOW_M)
        if free.any():
            heading, travelled = _trajectory_start(xy[rows][free])
            s0, _ = bank.project(w[free], xy[rows][free, 0], heading_hint_rad=heading)
            h[free] = s0 + travelled
            window[free] += 0.5 * travelled
        out[rows], _ = bank.project(w, last, h, window)
    return out


def _float_hints(hints: Sequence[float | None] | FloatArray) -> FloatArray:
    """(B,) hints, NaN for none."""
    if isinstance(hints, np.ndarray):
        return hints.astype(np.float64)
    return np.array([np.nan if v is None else v for v in hints], dtype=np.float64)


def _path_ahead(
    bank: PathBank, which: IntArray, s_now_m: FloatArray, config: BatchConfig
) -> tuple[FloatArray, FloatArray]:
    """(B, P, 2) world points of each path ahead of s_now, and (B,) path heading
    at s_now."""
    steps = np.arange(config.path_points) * config.path_step_m  # the first at s_now
    points, heading = bank.point_and_heading(which, s_now_m[:, None] + steps)
    return points, heading[:, 0]


def build_batch(
    agent_history_xy_m: FloatArray,
    agent_valid: BoolArray,
    targets: IntArray | Sequence[int],
    candidates: IntArray,
    paths: Sequence[ReferencePath],
    config: BatchConfig = DEFAULT_BATCH,
    future_xy_m: FloatArray | None = None,
    path_s_hint_m: Sequence[float | None] | FloatArray | None = None,
    bank: PathBank | None = None,
    path_s_m: FloatArray | None = None,
) -> AgentBatch:
    """The one constructor of model inputs, from world-frame arrays.

    agent_history_xy_m (A, H, 2) and agent_valid (A, H): every agent involved;
    targets (B,) agent index of each target (its history must be fully valid);
    candidates (B, N) agent indices of each target's neighbour candidates, -1
    for none (any order: the radius and nearest-first selection happen here;
    the target itself and agents with no valid frame are skipped); paths (B,)
    the targets' reference paths; future_xy_m (B, F, 2) optional labels;
    path_s_hint_m (B,) optional arc-length hints (None or NaN entries project
    the whole history); bank: a PathBank holding the paths (the service keeps
    one per map), else one is made of them; path_s_m (B,) optional: the
    targets' current arc lengths where already known (the service's route
    belief projects them), NaN where they are to be projected.
    """
    xy = np.asarray(agent_history_xy_m, dtype=np.float64)
    valid = np.asarray(agent_valid, dtype=bool)
    a, h = valid.shape
    tgt = np.asarray(targets, dtype=np.int64).reshape(-1)
    cand = np.asarray(candidates, dtype=np.int64)
    b = len(tgt)
    if cand.ndim == 2 and cand.shape[1] == 0:  # no candidates at all: one empty slot
        cand = np.full((b, 1), -1, dtype=np.int64)
    if xy.shape != (a, h, 2):
        raise ValueError(f"agent_history_xy_m must be (A={a}, H={h}, 2), got {xy.shape}")
    if cand.ndim != 2 or cand.shape[0] != b:
        raise ValueError(f"candidates must be (B={b}, N), got {cand.shape}")
    if len(paths) != b:
        raise ValueError(f"need one reference path per target: {len(paths)} for {b} targets")
    if b == 0:
        raise ValueError("a batch needs at least one target")
    if np.any((tgt < 0) | (tgt >= a)) or np.any(cand >= a):
        raise ValueError("target or candidate index out of range")
    if not valid[tgt].all():
        raise ValueError("every target needs a fully valid history")
    if not np.all(np.isfinite(xy[valid])):
        raise ValueError("agent_history_xy_m has non-finite values at valid steps")

    origin = xy[tgt, -1].copy()
    bank, which = PathBank.of(paths) if bank is None else (bank, bank.rows(paths))
    s_now = _s_now_m(bank, which, xy[tgt], path_s_hint_m, path_s_m)
    path_world, path_heading = _path_ahead(bank, which, s_now, config)
    aligned = config.frame is Frame.PATH_ALIGNED
    if aligned:
        c, s = np.cos(path_heading), np.sin(path_heading)
        rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (B, 2, 2)
    else:  # the world's axes
        rotation = np.tile(np.eye(2), (b, 1, 1))

    def local_axes(world: FloatArray) -> FloatArray:
        """(B, T, 2) world-axis vectors in each target's local axes (the
        centred frame's are the world's)."""
        return np.einsum("bti,bij->btj", world, rotation) if aligned else world

    def local(world: FloatArray) -> FloatArray:
        return local_axes(world - origin[:, None, :])

    # Neighbours: within the radius at their last valid step, nearest first.
    # (per-agent facts gathered once per (target, candidate) pair; the sorted
    # order applied by direct indexing)
    last, has_valid = _last_valid(xy, valid)
    safe = np.where(cand >= 0, cand, 0)
    ok = (cand >= 0) & has_valid[safe] & (cand != tgt[:, None])
    offset_world = last[safe] - origin[:, None, :]  # (B, N, 2)
    dist = np.hypot(offset_world[..., 0], offset_world[..., 1])
    ok &= dist <= config.neighbour_radius_m
    dist[~ok] = np.inf
    order = np.argsort(dist, axis=1, kind="stable")[:, : config.max_neighbours]
    pair = np.arange(b)[:, None]
    kept = ok[pair, order]
    k = max(int(kept.sum(axis=1).max()) if kept.size else 0, 1)
    order, kept = order[:, :k], kept[:, :k]
    if order.shape[1] < k:  # max_neighbours = 0: one empty slot
        order = np.zeros((b, k), dtype=np.int64)
        kept = np.zeros((b, k), dtype=bool)
    nb_agent = np.where(kept, safe[pair, order], 0)
    offset = local_axes(offset_world[pair, order])
    offset[~kept] = 0.0

    # Motion rows: each agent's history relative to its own last valid position.
    rel = np.where(valid[..., None], xy - last[:, None, :], 0.0)  # (A, H, 2), world axes
    if config.frame is Frame.CENTRED:  # one row per agent used, shared by all targets
        is_used = np.zeros(a, dtype=bool)
        is_used[tgt] = True
        is_used[nb_agent[kept]] = True
        used = is_used.nonzero()[0]
        remap = np.zeros(a, dtype=np.int64)
        remap[used] = np.arange(len(used))
        motion, motion_valid = rel[used], valid[used]
        target_row = remap[tgt]
        neighbour_row = np.where(kept, remap[nb_agent], 0)
    else:  # rows per (target, neighbour) pair, in the target's rotated axes
        pair_b, pair_k = np.nonzero(kept)
        motion = np.concatenate(
            [
                np.einsum("bti,bij->btj", rel[tgt], rotation),
                np.einsum("nti,nij->ntj", rel[nb_agent[pair_b, pair_k]], rotation[pair_b]),
            ]
        )
        motion_valid = np.concatenate([valid[tgt], valid[nb_agent[pair_b, pair_k]]])
        target_row = np.arange(b)
        neighbour_row = np.zeros((b, k), dtype=np.int64)
        neighbour_row[pair_b, pair_k] = b + np.arange(len(pair_b))

    future = None
    if future_xy_m is not None:
        fut = np.asarray(future_xy_m, dtype=np.float64)
        if fut.ndim != 3 or fut.shape[0] != b or fut.shape[2] != 2:
            raise ValueError(f"future_xy_m must be (B={b}, F, 2), got {fut.shape}")
        future = torch.from_numpy(local(fut).astype(np.float32))
    return AgentBatch(
        motion_m=torch.from_numpy(motion.astype(np.float32)),
        motion_valid=torch.from_numpy(np.ascontiguousarray(motion_valid)),
        target_row=torch.from_numpy(target_row),
        neighbour_row=torch.from_numpy(neighbour_row),
        neighbour_mask=torch.from_numpy(kept),
        neighbour_offset_m=torch.from_numpy(offset.astype(np.float32)),
        path_ahead_m=torch.from_numpy(local(path_world).astype(np.float32)),
        future_m=future,
        origin_xy_m=origin,
        rotation=rotation,
        path_s_m=s_now,
        frame=config.frame,
    )


def batch_from_samples(
    samples: Sequence[Sample], config: BatchConfig = DEFAULT_BATCH, with_labels: bool = True
) -> AgentBatch:
    """The batch of each sample's target (row i = samples[i]), labels included
    unless `with_labels` is False. Each sample's agents are its own rows (no
    agent is shared between samples)."""
    if not samples:
        raise ValueError("batch_from_samples needs at least one sample")
    counts = np.array([len(s.neighbour_keys) for s in samples])
    starts = np.r_[0, np.cumsum(1 + counts)[:-1]]
    xy = np.concatenate(
        [np.concatenate([s.history_xy_m[None], s.neighbour_history_xy_m]) for s in samples]
    )
    h = samples[0].history_xy_m.shape[0]
    valid = np.concatenate(
        [np.concatenate([np.ones((1, h), dtype=bool), s.neighbour_history_valid]) for s in samples]
    )
    n = max(int(counts.max()), 1)
    slots = np.arange(n)
    candidates = np.where(slots < counts[:, None], starts[:, None] + 1 + slots, -1)
    return build_batch(
        xy,
        valid,
        starts,
        candidates,
        [s.reference_path for s in samples],
        config,
        future_xy_m=np.stack([s.future_xy_m for s in samples]) if with_labels else None,
    )


def batch_from_scene(
    history_xy_m: FloatArray,
    history_valid: BoolArray,
    paths: Sequence[ReferencePath | None],
    config: BatchConfig = DEFAULT_BATCH,
    targets: Sequence[int] | IntArray | None = None,
    path_s_hint_m: FloatArray | None = None,
    bank: PathBank | None = None,
    path_s_m: FloatArray | None = None,
    extra_targets: IntArray | None = None,
    extra_paths: Sequence[ReferencePath] = (),
    extra_path_s_m: FloatArray | None = None,
) -> tuple[AgentBatch, IntArray]:
    """The batch of every predictable agent of one frame (the service's form).

    history_xy_m (N, H, 2) and history_valid (N, H): the last H frames of every
    tracked agent, world frame (values at invalid steps are ignored, NaN is
    fine); paths (N,) each agent's reference path or None. Targets are
    `targets` if given, else every agent with a full history and a path; each
    target's neighbour candidates are all other agents present at the current
    (last) frame. path_s_hint_m (N,) optional arc-length hints, NaN for none;
    bank: a PathBank holding the paths; path_s_m (N,) optional known arc
    lengths, NaN for none (build_batch). extra_targets (E,) optional: agents
    (with full histories) given rows again after the targets', along
    extra_paths (E,) from the arc lengths extra_path_s_m (E,) (the service's
    modes: other ways an agent may take).
    Returns the batch and the (B,) agent index of each row.
    """
    xy = np.asarray(history_xy_m, dtype=np.float64)
    valid = np.asarray(history_valid, dtype=bool)
    n, h = valid.shape
    if xy.shape != (n, h, 2) or len(paths) != n:
        raise ValueError(
            f"history_xy_m {xy.shape}, history_valid {valid.shape} and {len(paths)} paths disagree"
        )
    if targets is None:
        idx = np.array(
            [i for i in range(n) if valid[i].all() and paths[i] is not None], dtype=np.int64
        )
    else:
        idx = np.asarray(targets, dtype=np.int64)
        no_path = np.array([paths[i] is None for i in idx.tolist()], dtype=bool)
        bad = idx[~valid[idx].all(axis=1) | no_path]
        if len(bad):
            raise ValueError(f"targets {bad[:5].tolist()} lack a full history or a reference path")
    if len(idx) == 0:
        raise ValueError("no agent of the scene has a full history and a reference path")
    present = np.flatnonzero(valid[:, -1])
    candidates = np.broadcast_to(present, (len(idx), len(present)))
    hints = None if path_s_hint_m is None else np.asarray(path_s_hint_m, dtype=np.float64)[idx]
    known = None if path_s_m is None else np.asarray(path_s_m, dtype=np.float64)[idx]
    row_paths = [paths[i] for i in idx.tolist()]
    if extra_targets is not None and len(extra_targets):
        extra = np.asarray(extra_targets, dtype=np.int64)
        if len(extra_paths) != len(extra) or extra_path_s_m is None:
            raise ValueError("extra_targets need one path and one arc length each")
        if not valid[extra].all():
            raise ValueError(
                f"extra targets {extra[~valid[extra].all(axis=1)][:5].tolist()} lack a full history"
            )
        e = len(extra)
        idx = np.concatenate([idx, extra])
        row_paths += list(extra_paths)
        candidates = np.broadcast_to(present, (len(idx), len(present)))
        hints = None if hints is None else np.concatenate([hints, np.full(e, np.nan)])
        known = np.concatenate(
            [np.full(len(idx) - e, np.nan) if known is None else known, extra_path_s_m]
        )
    batch = build_batch(
        np.where(valid[..., None], xy, 0.0),
        valid,
        idx,
        candidates,
        row_paths,
        config,
        path_s_hint_m=hints,
        bank=bank,
        path_s_m=known,
    )
    return batch, idx
