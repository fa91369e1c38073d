"""Replay scenes: what the replay publisher (replay.stream.publisher) sends, as
obs, truth and map messages (replay.stream.wire). Pure numpy, no Zenoh: the
offline evaluation (service.offline.evaluate) places decision logs in the same
scenes.

A `ReplayScene` is what is replayed: the tracks of a recording, a wire id and a
true route per track (None: none), and the scene's map. Scenes come from
- a generated recording (`synthetic_scene`, or a generated file with its map
  and routes beside it): routes are the map's, as assigned by the generator;
- an INTERACTION file with its map (`scene_from_source` of a source loaded
  with a map): the map's routes, each track's the map-matched one (None for
  a track no route matches);
- any other INTERACTION file (`scene_from_source`): the map has no boundaries
  and one route per track, id "track-<wire id>", whose centreline is the
  track's reference path (replay.sources: smoothed own track, without the
  straight extensions, which RoadMap's reference_path() adds back) and whose
  speed limit is the file's (sources.inferred_speed_limit_mps).

Routes on the wire. An observation names no route (the service infers it from
the map and the history) unless the scene publishes its routes
(`publish_routes`: `replay --oracle-routes`, for comparison runs). A file with
no map always publishes them: its only routes are the tracks' own futures,
an oracle (`oracle_routes_only`).

Wire ids. An agent's id is its track id when track ids are unique in the file;
else, in a prediction-challenge file, case * S + track id, S the smallest
power of ten above every track id; else the rank of its key (1-based, key
order). The cases of a challenge file are replayed one after another as one
scene: case k's frames follow case k-1's last frame, so frame ids keep
increasing. `t_data_ms` is the first frame's timestamp plus 100 ms per frame
since. A scene's frames are every frame from its first to its last: one with
no agent in it is an empty observation (a sensor that sees nobody still
reports), so a receiver sees neither missing frames nor a jump.

Loops. A replay can start again at the end (the publisher's `loop`); pass p's
frame ids are the first pass's plus p * span (span = frames in a pass) and its
agent ids the first pass's plus p * L, L the smallest power of ten above every
wire id of the first pass (`id_stride`): a receiver sees no out-of-order frame
and no id reused for another agent. Route ids do not change (the map is the
same in every pass).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from replay.arrays import Float32Array, FloatArray, IntArray
from replay.geometry import PATH_EXTENSION_M
from replay.maps import RoadMap, Route
from replay.sources import TrackSource
from replay.stream.wire import MapFrame, ObsFrame, TruthFrame, check_name
from replay.types import FRAME_PERIOD_MS, FUTURE_FRAMES, AgentKey, Track


def _power_of_ten_above(value: int) -> int:
    return 10 ** len(str(max(int(value), 0)))


def wire_ids(track_keys: Sequence[AgentKey]) -> list[int]:
    """The wire id of each key (module docstring, "Wire ids")."""
    track_ids = [k.track_id for k in track_keys]
    if len(set(track_ids)) == len(track_ids) and min(track_ids, default=0) >= 0:
        return track_ids
    cases = [k.case_id for k in track_keys]
    pairs = {(k.case_id, k.track_id) for k in track_keys}
    if (
        len(pairs) == len(track_keys)
        and all(c is not None and c >= 0 for c in cases)
        and min(track_ids) >= 0
    ):
        stride = _power_of_ten_above(max(track_ids))
        return [int(k.case_id or 0) * stride + k.track_id for k in track_keys]
    rank = {key: i + 1 for i, key in enumerate(sorted(track_keys))}
    return [rank[k] for k in track_keys]


class ReplayScene:
    """Tracks to replay as one scene (module docstring). `shifts` (one per track,
    default 0) is added to a track's frame ids to place it in the replay."""

    def __init__(
        self,
        name: str,
        road_map: RoadMap,
        tracks: Sequence[Track],
        ids: Sequence[int],
        routes: Sequence[str | None],
        shifts: Sequence[int] | None = None,
        publish_routes: bool = False,
    ) -> None:
        self.name = check_name(name)
        self.road_map = road_map
        self.tracks = tuple(tracks)
        if not self.tracks:
            raise ValueError(f"scene {name}: no tracks")
        n = len(self.tracks)
        shifts = [0] * n if shifts is None else list(shifts)
        if not len(ids) == len(routes) == len(shifts) == n:
            raise ValueError(f"scene {name}: one id, route and shift per track")
        if len(set(ids)) != n or min(ids) < 0:
            raise ValueError(f"scene {name}: wire ids must be unique and >= 0")
        for route in routes:
            if route is not None and route not in road_map.routes:
                raise ValueError(f"scene {name}: route {route!r} is not in the map")
        self.ids: IntArray = np.asarray(ids, dtype=np.int64)
        self.routes = tuple(routes)
        self.publish_routes = publish_routes
        self.oracle_routes_only = False  # set by scene_from_source for a file with no map
        self.id_stride = _power_of_ten_above(int(self.ids.max()))

        lengths = np.array([len(t) for t in self.tracks])
        self._track_end = np.cumsum(lengths)  # row ranges of each track in the arrays below
        owner = np.repeat(np.arange(n), lengths)
        frames = np.concatenate([t.frame_ids + s for t, s in zip(self.tracks, shifts)])
        self._frame: IntArray = frames.astype(np.int64)
        self._owner: IntArray = owner
        self._xy: FloatArray = np.concatenate([t.xy_m for t in self.tracks])
        self._velocity: FloatArray = np.concatenate([t.velocity_mps for t in self.tracks])
        self._yaw: FloatArray = np.concatenate([t.yaw_rad for t in self.tracks])
        self._length = np.array([np.nan if t.length_m is None else t.length_m for t in self.tracks])
        self._width = np.array([np.nan if t.width_m is None else t.width_m for t in self.tracks])

        self.first_frame = int(frames.min())
        self.span = int(frames.max()) - self.first_frame + 1
        first_rows = np.flatnonzero(frames == self.first_frame)
        stamps = np.concatenate([t.timestamp_ms for t in self.tracks])
        self.first_timestamp_ms = int(stamps[first_rows].min())
        order = np.lexsort((owner, frames))
        starts = np.flatnonzero(np.r_[True, np.diff(frames[order]) != 0])
        ends = np.r_[starts[1:], len(order)]
        # the rows of each frame with agents, by its offset in the pass
        self._rows: dict[int, IntArray] = {
            int(frames[order[a]]) - self.first_frame: order[a:b] for a, b in zip(starts, ends)
        }
        for offset, r in self._rows.items():
            if len(set(owner[r].tolist())) != len(r):
                raise ValueError(f"scene {name}: a track appears twice in frame {offset}")
        self._no_rows: IntArray = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        """Frames in one pass: every frame from the first to the last, those
        with no agent too (a sensor reports them: an empty observation)."""
        return self.span

    def frame_id(self, loop: int, index: int) -> int:
        return self.first_frame + loop * self.span + index

    def obs(
        self,
        loop: int,
        index: int,
        xy_m: Float32Array | None = None,
        velocity_mps: Float32Array | None = None,
        yaw_rad: Float32Array | None = None,
        epoch: int = 0,
    ) -> ObsFrame:
        """Frame `index` of pass `loop` of stream `epoch`, as recorded unless
        positions, velocities or yaws are given (the noisy ones); t_send_ns is 0
        until encoded."""
        rows = self._rows.get(index, self._no_rows)
        owner = self._owner[rows]
        offset = loop * self.span + index
        return ObsFrame(
            scene=self.name,
            frame=self.first_frame + offset,
            t_data_ms=self.first_timestamp_ms + offset * FRAME_PERIOD_MS,
            t_send_ns=0,
            ids=tuple((self.ids[owner] + loop * self.id_stride).tolist()),
            agent_types=tuple(self.tracks[i].agent_type for i in owner),
            xy_m=self._xy[rows].astype(np.float32) if xy_m is None else xy_m,
            velocity_mps=(
                self._velocity[rows].astype(np.float32) if velocity_mps is None else velocity_mps
            ),
            yaw_rad=self._yaw[rows].astype(np.float32) if yaw_rad is None else yaw_rad,
            length_m=self._length[owner].astype(np.float32),
            width_m=self._width[owner].astype(np.float32),
            routes=tuple(self.routes[i] for i in owner)
            if self.publish_routes
            else (None,) * len(owner),
            epoch=epoch,
        )

    def truth(self, loop: int, index: int, epoch: int = 0) -> TruthFrame:
        """The next FUTURE_FRAMES recorded positions of each agent of a frame."""
        rows = self._rows.get(index, self._no_rows)
        owner = self._owner[rows]
        ahead = rows[:, None] + np.arange(1, FUTURE_FRAMES + 1)
        inside = ahead < self._track_end[owner][:, None]
        ahead = np.where(inside, ahead, rows[:, None])
        step = self._frame[ahead] - self._frame[rows][:, None]
        valid = inside & (step == np.arange(1, FUTURE_FRAMES + 1))
        future = np.where(valid[..., None], self._xy[ahead], 0.0)
        return TruthFrame(
            scene=self.name,
            frame=self.frame_id(loop, index),
            ids=tuple((self.ids[owner] + loop * self.id_stride).tolist()),
            future_xy_m=future,
            future_valid=valid,
            epoch=epoch,
        )

    def map_frame(self, epoch: int = 0) -> MapFrame:
        return MapFrame(self.name, self.first_frame, self.road_map, epoch)


# ------------------------------------------------------------------------ scenes


def _path_route(route_id: str, source: TrackSource, key: AgentKey) -> Route:
    """A route along a track's reference path, without its straight extensions."""
    path = source.paths[key]
    core = (path.s_m >= -1e-6) & (path.s_m <= path.end_s_m - PATH_EXTENSION_M + 1e-6)
    if core.sum() < 2:
        core = np.ones(len(path.s_m), dtype=bool)
    return Route(
        route_id=route_id,
        entry="",
        exit="",
        xy_m=path.xy_m[core],
        speed_limit_mps=path.speed_limit_mps[core],
        stop_s_m=path.stop_s_m,
    )


def _case_shifts(tracks: Sequence[Track]) -> list[int]:
    """Per track, what places its case after the previous cases (module docstring)."""
    cases = list(dict.fromkeys(t.key.case_id for t in tracks))
    if len(cases) <= 1:
        return [0] * len(tracks)
    first = {c: min(t.first_frame for t in tracks if t.key.case_id == c) for c in cases}
    last = {c: max(t.last_frame for t in tracks if t.key.case_id == c) for c in cases}
    start, shift = first[cases[0]], {}
    for c in cases:
        shift[c] = start - first[c]
        start += last[c] - first[c] + 1
    return [shift[t.key.case_id] for t in tracks]


def scene_from_source(source: TrackSource, name: str, publish_routes: bool = False) -> ReplayScene:
    """A scene of a track file (replay.sources.load_source): its map and routes
    (generated, or map-matched), else one route per track, always published
    (module docstring)."""
    tracks = sorted(source.recording.tracks, key=lambda t: t.key.sort_key)
    if not tracks:
        raise ValueError(f"{source.recording.source}: no tracks to replay")
    ids = wire_ids([t.key for t in tracks])
    if source.road_map is not None:
        road_map = source.road_map
        routes: list[str | None] = [source.routes.get(t.key) for t in tracks]
        return ReplayScene(
            name, road_map, tracks, ids, routes, _case_shifts(tracks), publish_routes
        )
    own = [f"track-{i}" for i in ids]
    road_map = RoadMap(
        name=check_name(name),
        boundaries=(),
        routes={r: _path_route(r, source, t.key) for r, t in zip(own, tracks)},
    )
    scene = ReplayScene(name, road_map, tracks, ids, list(own), _case_shifts(tracks), True)
    scene.oracle_routes_only = True
    return scene


def synthetic_scene(
    map_name: str,
    minutes: float,
    seed: int,
    name: str | None = None,
    warmup_s: float = 60.0,
    density: float = 1.0,
    publish_routes: bool = False,
) -> ReplayScene:
    """A generated scene (replay.synth), simulated in memory; named `<map>-<seed>`
    unless a name is given."""
    from replay.synth.scenario import ScenarioConfig
    from replay.synth.simulate import simulate

    config = ScenarioConfig(map_name, minutes, seed, density=density, warmup_s=warmup_s)
    result = simulate(config)
    tracks = sorted(result.recording.tracks, key=lambda t: t.key.sort_key)
    if not tracks:
        raise ValueError(f"{map_name} seed {seed}: the simulation produced no tracks")
    return ReplayScene(
        name or f"{map_name}-{seed}",
        result.road_map,
        tracks,
        [t.key.track_id for t in tracks],
        [result.assignment[t.key.track_id].route_id for t in tracks],
        publish_routes=publish_routes,
    )
