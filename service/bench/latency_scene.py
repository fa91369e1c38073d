"""The latency benchmark's scene (service.bench.latency).

Exactly N agents in every frame, in real traffic: copies of the roundabout
side by side (COPY_OFFSET_M apart, route ids "<route>@<copy>"), each with its
own generated traffic (density 2, 20-30 vehicles at a time), of which a subset
is replayed in "lanes": a lane follows one vehicle until it leaves, then takes
another vehicle present at that frame (which appears mid-route, as if entering
the sensor's range), each with a new id. Every vehicle shown is where the
simulation had it at that time, so none overlap; new agents start on the Kalman
model until they have a full history. The models see coordinates centred on
each agent, so the copies' offsets change nothing for them.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Final

import numpy as np

from replay.maps import Boundary, RoadMap, Route
from replay.types import FRAME_PERIOD_MS

if TYPE_CHECKING:
    from replay.arrays import FloatArray
    from replay.stream.scene import ReplayScene

SCENE: Final = "latency"
COPY_OFFSET_M: Final = 500.0  # between copies of the roundabout: far beyond any neighbour radius
LANE_MARGIN: Final = 2  # lanes per copy: the fewest vehicles present at once, less this


def _translated_map(road_map: RoadMap, copy: int, offset: FloatArray) -> RoadMap:
    return RoadMap(
        name=road_map.name,
        boundaries=tuple(
            Boundary(f"{b.boundary_id}@{copy}", b.kind, b.xy_m + offset)
            for b in road_map.boundaries
        ),
        routes={
            f"{rid}@{copy}": Route(
                f"{rid}@{copy}",
                r.entry,
                r.exit,
                r.xy_m + offset,
                r.speed_limit_mps,
                r.stop_s_m,
                r.yield_s_m,
            )
            for rid, r in road_map.routes.items()
        },
    )


def _lanes(
    source: ReplayScene, lanes: int, frames: int, rng: np.random.Generator
) -> list[tuple[int, int, int]]:
    """Pieces (track index, scene frame of its first row, rows) filling `lanes`
    lanes for `frames` frames from the source's first frame: a free lane takes a
    random unused track present at that frame, from there to its end."""
    first = np.array([t.first_frame for t in source.tracks]) - source.first_frame
    last = np.array([t.last_frame for t in source.tracks]) - source.first_frame
    contiguous = np.array([len(t.runs) == 1 for t in source.tracks])
    used = ~contiguous
    free_at = np.zeros(lanes, dtype=np.int64)  # the frame from which each lane is free
    pieces = []
    for k in range(frames):
        for lane in np.flatnonzero(free_at <= k):
            candidates = np.flatnonzero(~used & (first <= k) & (last >= k))
            if not candidates.size:
                raise ValueError(f"too few vehicles at frame {k} for {lanes} lanes")
            i = int(rng.choice(candidates))
            used[i] = True
            n = min(int(last[i]) - k + 1, frames - k)
            pieces.append((i, k, n))
            free_at[lane] = k + n
    return pieces


def latency_scene(agents: int, frames: int, seed: int = 0, name: str = SCENE) -> ReplayScene:
    """A ReplayScene of exactly `agents` agents in each of `frames` frames
    (module docstring): copies of the roundabout side by side,
    COPY_OFFSET_M apart, each with lanes of its own generated traffic."""
    from replay.stream.scene import ReplayScene, synthetic_scene
    from replay.types import AgentKey, Track

    rng = np.random.default_rng(seed)
    minutes = frames * FRAME_PERIOD_MS / 60_000 + 0.5
    pieces: list[Track] = []
    routes: list[str] = []
    boundaries: list[Boundary] = []
    map_routes: dict[str, Route] = {}
    copy, placed = 0, 0
    while placed < agents:
        source = synthetic_scene("roundabout", minutes, seed * 1000 + copy, density=2.0)
        offset = np.array([copy * COPY_OFFSET_M, 0.0])
        road_map = _translated_map(source.road_map, copy, offset)
        boundaries += road_map.boundaries
        map_routes |= road_map.routes
        present = np.zeros(frames, dtype=np.int64)
        for t in source.tracks:
            a = max(t.first_frame - source.first_frame, 0)
            present[a : max(t.last_frame - source.first_frame + 1, a)] += 1
        lanes = min(agents - placed, int(present.min()) - LANE_MARGIN)
        if lanes < 1:
            raise ValueError(f"the generated roundabout is too empty for {frames} frames")
        for i, k, n in _lanes(source, lanes, frames, rng):
            track = source.tracks[i]
            start = k + source.first_frame - track.first_frame
            rows = slice(start, start + n)
            frame_ids = k + np.arange(n, dtype=np.int64)
            pieces.append(
                replace(
                    track,
                    key=AgentKey(None, len(pieces) + 1),
                    frame_ids=frame_ids,
                    timestamp_ms=frame_ids * FRAME_PERIOD_MS,
                    xy_m=track.xy_m[rows] + offset,
                    velocity_mps=track.velocity_mps[rows],
                    heading_rad=None if track.heading_rad is None else track.heading_rad[rows],
                )
            )
            routes.append(f"{source.routes[i]}@{copy}")
        placed += lanes
        copy += 1
    road_map = RoadMap(name, tuple(boundaries), map_routes)
    return ReplayScene(name, road_map, pieces, [t.key.track_id for t in pieces], routes)
