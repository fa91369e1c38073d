"""The replay publisher: a recording sent over Zenoh as paced obs messages
(replay.stream.wire), the streaming service's input (DESIGN.md sections 1 and 5).

A `ReplayScene` is what is replayed: the tracks of a recording, a wire id and a
route per track, and the scene's map. Scenes come from
- a generated recording (`synthetic_scene`, or a generated file with its map
  and routes beside it): routes are the map's, as assigned by the generator;
- any other INTERACTION file (`scene_from_source`): the map has no boundaries
  and one route per track, id "track-<wire id>", whose centreline is the
  track's reference path (replay.sources: smoothed own track, without the
  straight extensions, which RoadMap's reference_path() adds back) and whose
  speed limit is the file's (sources.inferred_speed_limit_mps). Every agent
  names a route either way.

Wire ids. An agent's id is its track id when track ids are unique in the file;
else, in a prediction-challenge file, case * S + track id, S the smallest
power of ten above every track id; else the rank of its key (1-based, key
order). The cases of a challenge file are replayed one after another as one
scene: case k's frames follow case k-1's last frame, so frame ids keep
increasing. `t_data_ms` is the first frame's timestamp plus 100 ms per frame
since.

Pacing. Frame i of the replay (counted in frame ids since the first, so gaps
in a recording keep their length) is sent at t0 + i * 100 ms / speed on an
absolute schedule: the publisher sleeps until then, and when it is behind it
sends at once and counts the lateness, so delays never accumulate. Speed 0 sends
as fast as possible. Obs and truth are published reliably with congestion
control BLOCK: nothing is dropped on the way (BLOCK only holds the sender while
Zenoh's queue is full; a receiver that queues in its callback, as the service
does, never holds it). `drop_when_congested` selects DROP instead for a paced
replay that must keep its schedule against a stalled receiver, as a sensor
would; Zenoh then also drops a frame when its queue is briefly unavailable on a
loaded machine, which a replay meant to be measured must not do.

Loops. With `loop`, the replay starts again at the end; pass p's frame ids are
the first pass's plus p * span (span = frames in a pass) and its agent ids the
first pass's plus p * L, L the smallest power of ten above every wire id of
the first pass: a receiver sees no out-of-order frame and no id reused for
another agent. Route ids do not change (the map is the same in every pass).

Noise. `noise=(mean, std)` adds i.i.d. Gaussian noise per coordinate and per
observation (seeded) to the published positions, as experiment III does to
histories; the published velocity is then the backward difference of the
agent's noisy positions, and the yaw its direction (the recorded values at an
agent's first frame, where there is no previous position). Truth stays clean.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import zenoh

from replay.arrays import Float32Array, FloatArray, IntArray
from replay.geometry import PATH_EXTENSION_M
from replay.maps import RoadMap, Route
from replay.sources import TrackSource
from replay.stream.wire import (
    MapFrame,
    ObsFrame,
    TruthFrame,
    check_name,
    encode_map,
    encode_obs,
    encode_truth,
    keys,
)
from replay.types import FRAME_PERIOD_MS, FUTURE_FRAMES, AgentKey, Track

LATE_TOLERANCE_MS: Final = 5.0
_NS_PER_MS: Final = 1_000_000
_POLL_NS: Final = 10_000_000  # map queries are answered within this while waiting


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
        routes: Sequence[str],
        shifts: Sequence[int] | None = None,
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
            if route not in road_map.routes:
                raise ValueError(f"scene {name}: route {route!r} is not in the map")
        self.ids: IntArray = np.asarray(ids, dtype=np.int64)
        self.routes = tuple(routes)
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
        self._length = np.array([t.length_m or 0.0 for t in self.tracks])
        self._width = np.array([t.width_m or 0.0 for t in self.tracks])

        self.first_frame = int(frames.min())
        self.span = int(frames.max()) - self.first_frame + 1
        first_rows = np.flatnonzero(frames == self.first_frame)
        stamps = np.concatenate([t.timestamp_ms for t in self.tracks])
        self.first_timestamp_ms = int(stamps[first_rows].min())
        order = np.lexsort((owner, frames))
        starts = np.flatnonzero(np.r_[True, np.diff(frames[order]) != 0])
        ends = np.r_[starts[1:], len(order)]
        self._rows = [order[a:b] for a, b in zip(starts, ends)]
        self.offsets: tuple[int, ...] = tuple(
            int(frames[r[0]]) - self.first_frame for r in self._rows
        )
        for i, r in enumerate(self._rows):
            if len(set(owner[r].tolist())) != len(r):
                raise ValueError(f"scene {name}: a track appears twice in frame {self.offsets[i]}")

    def __len__(self) -> int:
        """Frames (with at least one agent) in one pass."""
        return len(self._rows)

    def frame_id(self, loop: int, index: int) -> int:
        return self.first_frame + loop * self.span + self.offsets[index]

    def obs(
        self,
        loop: int,
        index: int,
        xy_m: Float32Array | None = None,
        velocity_mps: Float32Array | None = None,
        yaw_rad: Float32Array | None = None,
    ) -> ObsFrame:
        """Frame `index` of pass `loop`, as recorded unless positions, velocities or
        yaws are given (the noisy ones); t_send_ns is 0 until encoded."""
        rows = self._rows[index]
        owner = self._owner[rows]
        offset = loop * self.span + self.offsets[index]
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
            routes=tuple(self.routes[i] for i in owner),
        )

    def truth(self, loop: int, index: int) -> TruthFrame:
        """The next FUTURE_FRAMES recorded positions of each agent of a frame."""
        rows = self._rows[index]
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
        )

    def map_frame(self) -> MapFrame:
        return MapFrame(self.name, self.first_frame, self.road_map)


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


def scene_from_source(source: TrackSource, name: str) -> ReplayScene:
    """A scene of a track file (replay.sources.load_source): its own map and routes
    when generated, else one route per track (module docstring)."""
    tracks = sorted(source.recording.tracks, key=lambda t: t.key.sort_key)
    if not tracks:
        raise ValueError(f"{source.recording.source}: no tracks to replay")
    ids = wire_ids([t.key for t in tracks])
    if source.road_map is not None:
        road_map = source.road_map
        routes = [source.routes[t.key] for t in tracks]
    else:
        routes = [f"track-{i}" for i in ids]
        road_map = RoadMap(
            name=check_name(name),
            boundaries=(),
            routes={r: _path_route(r, source, t.key) for r, t in zip(routes, tracks)},
        )
    return ReplayScene(name, road_map, tracks, ids, routes, _case_shifts(tracks))


def synthetic_scene(
    map_name: str,
    minutes: float,
    seed: int,
    name: str | None = None,
    warmup_s: float = 60.0,
    density: float = 1.0,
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
    )


# --------------------------------------------------------------------- publisher


@dataclass
class ReplayStats:
    """What a run did. Times: t0_ns the wall clock (time.time_ns) of the
    schedule's origin (frame i is due at t0_ns + i * period_ns); lateness is the
    send time after the scheduled one (monotonic clock)."""

    scene: str
    period_ns: int
    frames_sent: int = 0
    truth_sent: int = 0
    loops_completed: int = 0
    late_frames: int = 0
    max_lateness_ms: float = 0.0
    t0_ns: int = 0
    duration_s: float = 0.0
    stopped: bool = False
    last_frame: int | None = None
    errors: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [
            f"replay {self.scene}: {self.frames_sent} frames",
            f"{self.truth_sent} truth" if self.truth_sent else "",
            f"in {self.duration_s:.1f} s",
            f"{self.loops_completed} passes" if self.loops_completed > 1 else "",
            (
                f"max lateness {self.max_lateness_ms:.1f} ms ({self.late_frames} late)"
                if self.period_ns
                else "unpaced"
            ),
            "stopped" if self.stopped else "",
        ]
        return ", ".join(p for p in parts if p)


def _matching(publisher: zenoh.Publisher) -> bool:
    # The stubs say bool; zenoh 1.10 returns a MatchingStatus with `.matching`.
    status: object = publisher.matching_status
    return bool(getattr(status, "matching", status))


class ReplayPublisher:
    """Publishes a ReplayScene on a Zenoh session (module docstring). Usable from a
    thread: `run(stop_event)` returns when the scene ends (never with `loop`) or
    the event is set; `stats` can be read meanwhile."""

    def __init__(
        self,
        session: zenoh.Session,
        scene: ReplayScene,
        *,
        prefix: str = "hp",
        speed: float = 1.0,
        loop: bool = False,
        noise: tuple[float, float] | None = None,
        noise_seed: int = 0,
        truth: bool = False,
        liveliness: bool = True,
        drop_when_congested: bool = False,
    ) -> None:
        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"speed must be finite and >= 0, got {speed}")
        if noise is not None and not (
            len(noise) == 2 and all(math.isfinite(v) for v in noise) and noise[1] >= 0
        ):
            raise ValueError(f"noise must be (mean, std >= 0), finite, got {noise}")
        self.session = session
        self.scene = scene
        self.keys = keys(prefix, scene.name)
        self.speed = float(speed)
        self.loop = loop
        self.noise = noise
        self.truth = truth
        self.liveliness = liveliness
        self.drop_when_congested = drop_when_congested and speed > 0
        self._rng = np.random.default_rng(noise_seed)
        self._previous: dict[int, tuple[int, FloatArray]] = {}  # noisy: wire id -> (frame, xy)
        period_ns = 0 if speed == 0 else round(FRAME_PERIOD_MS * _NS_PER_MS / speed)
        self.stats = ReplayStats(scene.name, period_ns)
        self._map_payload = encode_map(scene.map_frame())
        self._queryable: zenoh.Queryable[Any] | None = None

    # -- frames

    def _noisy_obs(self, loop: int, index: int) -> ObsFrame:
        clean = self.scene.obs(loop, index)
        if self.noise is None:
            return clean
        mean, std = self.noise
        xy = clean.xy_m.astype(np.float64) + self._rng.normal(mean, std, size=clean.xy_m.shape)
        velocity = clean.velocity_mps.astype(np.float64)
        yaw = clean.yaw_rad.astype(np.float64)
        current: dict[int, tuple[int, FloatArray]] = {}
        for i, agent in enumerate(clean.ids):
            before = self._previous.get(agent)
            if before is not None and before[0] == clean.frame - 1:
                velocity[i] = (xy[i] - before[1]) / (FRAME_PERIOD_MS / 1000)
                yaw[i] = math.atan2(velocity[i, 1], velocity[i, 0])
            current[agent] = (clean.frame, xy[i])
        self._previous = current
        f4 = np.float32
        return self.scene.obs(loop, index, xy.astype(f4), velocity.astype(f4), yaw.astype(f4))

    def _serve_queries(self) -> None:
        """Answer the map queries waiting in the queryable's channel."""
        queryable = self._queryable
        while queryable is not None:
            query = queryable.try_recv()
            if query is None:
                return
            with query:  # leaving the block finalises the query: the querier stops waiting
                try:
                    query.reply(self.keys.map, self._map_payload)
                except zenoh.ZError as exc:  # the querier went away: nothing to answer
                    self.stats.errors.append(f"map query: {exc}")

    def _wait_until(self, deadline_ns: int, stop: threading.Event) -> bool:
        """Sleep until `deadline_ns` (monotonic) serving map queries; True if stopped."""
        while True:
            self._serve_queries()
            left_ns = deadline_ns - time.monotonic_ns()
            if left_ns <= 0:
                return False
            if stop.wait(min(left_ns, _POLL_NS) / 1e9):
                return True

    # -- run

    def run(
        self, stop_event: threading.Event | None = None, wait_for_subscriber_s: float = 0.0
    ) -> ReplayStats:
        """Declare the keys, wait (up to `wait_for_subscriber_s`, 0: not at all) for
        a subscriber of the obs or truth key, publish the map, then every frame on
        schedule until the end (with `loop`: until `stop_event` is set).

        No Python callback is handed to Zenoh (map queries are taken from a channel
        between frames, matching is polled): with zenoh 1.10, callbacks declared
        from a thread other than the main one can abort the process at exit."""
        stop = stop_event if stop_event is not None else threading.Event()
        block = zenoh.CongestionControl.BLOCK
        congestion = zenoh.CongestionControl.DROP if self.drop_when_congested else block
        reliable = zenoh.Reliability.RELIABLE
        session = self.session
        declared: list[Any] = []  # undeclared in reverse order at the end
        try:
            obs_pub = session.declare_publisher(
                self.keys.obs, congestion_control=congestion, reliability=reliable
            )
            declared.append(obs_pub)
            truth_pub = None
            if self.truth:
                truth_pub = session.declare_publisher(
                    self.keys.truth, congestion_control=congestion, reliability=reliable
                )
                declared.append(truth_pub)
            map_pub = session.declare_publisher(
                self.keys.map, congestion_control=block, reliability=reliable
            )
            declared.append(map_pub)
            self._queryable = session.declare_queryable(self.keys.map, complete=True)
            declared.append(self._queryable)
            if self.liveliness:
                declared.append(session.liveliness().declare_token(self.keys.alive))
            deadline = time.monotonic_ns() + round(max(wait_for_subscriber_s, 0.0) * 1e9)
            while not (_matching(obs_pub) or (truth_pub is not None and _matching(truth_pub))):
                if time.monotonic_ns() >= deadline or self._wait_until(
                    min(deadline, time.monotonic_ns() + _POLL_NS), stop
                ):
                    break
            map_pub.put(self._map_payload)
            self._send_frames(stop, obs_pub, truth_pub)
        finally:
            self._queryable = None
            for entity in reversed(declared):
                entity.undeclare()
        return self.stats

    def _send_frames(
        self, stop: threading.Event, obs_pub: zenoh.Publisher, truth_pub: zenoh.Publisher | None
    ) -> None:
        stats, scene, period = self.stats, self.scene, self.stats.period_ns
        t0 = time.monotonic_ns()
        stats.t0_ns = time.time_ns()
        loop = 0
        try:
            while not stop.is_set():
                for index in range(len(scene)):
                    if stop.is_set():
                        break
                    obs = self._noisy_obs(loop, index)
                    truth = (
                        encode_truth(scene.truth(loop, index)) if truth_pub is not None else None
                    )
                    due = t0 + (obs.frame - scene.first_frame) * period
                    if period:
                        if self._wait_until(due, stop):
                            break
                    else:
                        self._serve_queries()
                    payload = encode_obs(obs, time.time_ns())
                    lateness_ms = (time.monotonic_ns() - due) / _NS_PER_MS
                    obs_pub.put(payload)
                    if truth_pub is not None and truth is not None:
                        truth_pub.put(truth)
                        stats.truth_sent += 1
                    stats.frames_sent += 1
                    stats.last_frame = obs.frame
                    if period:
                        stats.max_lateness_ms = max(stats.max_lateness_ms, lateness_ms)
                        stats.late_frames += lateness_ms > LATE_TOLERANCE_MS
                else:
                    stats.loops_completed += 1
                    loop += 1
                    if self.loop:
                        continue
                break
        finally:
            stats.stopped = stop.is_set()
            stats.duration_s = (time.monotonic_ns() - t0) / 1e9
