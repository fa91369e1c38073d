"""A track file together with the reference path of every track in it.

Two kinds of file, one result:
- a generated file `.../vehicle_tracks_<seed>.csv` with its map (`map.osm`, a
  lanelet2 map; `map.json` from older runs) and `routes_<seed>.csv` beside it:
  each track follows its route's centreline, the route as the map file reads
  back (`replay.maps.load_map`);
- any other INTERACTION file with its map given (`road_map`, e.g. the
  recording's lanelet2 map): each vehicle track follows the map route that
  best explains its whole recorded track (map matching,
  replay.routes.matching: the paper's ground-truth route protocol on real
  data);
- otherwise, and for a track no route matches (a pedestrian, a car parking
  off the lanes): the track's own full track, smoothed, resampled every 0.5 m
  and extended straight at both ends. That path is the track's own future, an
  oracle: such tracks are listed in `TrackSource.oracle_keys`. Real files
  carry no speed limits; unless one is given, the file's 95th percentile of
  moving vehicle speed stands in for it (at least 5 m/s).

One recording, several files: INTERACTION writes a recording's vehicles and
its pedestrians and bicycles to two files (`vehicle_tracks_NNN.csv`,
`pedestrian_tracks_NNN.csv`) on the same frames. `load_sources(paths)` reads
them as one source (`merge_sources`): the same map, no track in two files,
and the same clock (frame ids and timestamps agreeing alike in every file).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final

import numpy as np

from replay.geometry import ReferencePath
from replay.interaction import read_recording
from replay.maps import MapFileError, RoadMap, load_assignment, load_map
from replay.samples import SampleConfig, build_samples
from replay.types import FRAME_PERIOD_MS, AgentKey, Recording, Sample

MIN_INFERRED_LIMIT_MPS: Final = 5.0
MOVING_SPEED_MPS: Final = 0.5
_GENERATED_NAME = re.compile(r"vehicle_tracks_(?P<seed>\w+)\.csv$")
MAP_FILE_NAMES: Final = ("map.osm", "map.json")  # the first found is used


@dataclass(frozen=True, eq=False)
class TrackSource:
    """A recording with a reference path per track. `routes` (track -> route id
    in `road_map`) for tracks on a map route (generated: the generator's
    assignment; real: map-matched); `oracle_keys` the tracks whose path is
    their own track (module docstring)."""

    recording: Recording
    paths: dict[AgentKey, ReferencePath]
    routes: dict[AgentKey, str]
    road_map: RoadMap | None
    oracle_keys: frozenset[AgentKey] = frozenset()

    def samples(self, config: SampleConfig = SampleConfig()) -> list[Sample]:
        return build_samples(self.recording, self.paths, config, self.routes)


def companion_files(track_file: Path) -> tuple[Path, Path] | None:
    """(map file, assignment file) of a generated track file, or None when absent.
    The map file is the first of MAP_FILE_NAMES beside the track file."""
    match = _GENERATED_NAME.search(track_file.name)
    if match is None:
        return None
    routes_file = track_file.with_name(f"routes_{match['seed']}.csv")
    maps = [track_file.with_name(n) for n in MAP_FILE_NAMES if track_file.with_name(n).exists()]
    if maps and routes_file.exists():
        return maps[0], routes_file
    return None


def inferred_speed_limit_mps(recording: Recording) -> float:
    """A stand-in speed limit for a file that has none (module docstring)."""
    speeds = [t.speed_mps for t in recording.tracks if t.agent_type.is_vehicle]
    if not speeds:
        speeds = [t.speed_mps for t in recording.tracks]
    pooled = np.concatenate(speeds)
    moving = pooled[pooled > MOVING_SPEED_MPS]
    if len(moving) == 0:
        return MIN_INFERRED_LIMIT_MPS
    return max(float(np.percentile(moving, 95)), MIN_INFERRED_LIMIT_MPS)


def own_track_paths(
    recording: Recording,
    speed_limit_mps: float | None = None,
    keys: frozenset[AgentKey] | None = None,
) -> dict[AgentKey, ReferencePath]:
    """Each track's own full track as its reference path (only those in `keys`
    where given; the stand-in speed limit is the whole file's either way)."""
    limit = inferred_speed_limit_mps(recording) if speed_limit_mps is None else speed_limit_mps
    return {
        t.key: ReferencePath.from_track(str(t.key), t.xy_m, float(t.yaw_rad[0]), limit)
        for t in recording.tracks
        if keys is None or t.key in keys
    }


def route_paths(
    recording: Recording, road_map: RoadMap, assignment: dict[int, str], source: str
) -> tuple[dict[AgentKey, ReferencePath], dict[AgentKey, str]]:
    """Each track's route centreline (one shared path object per route)."""
    by_route = road_map.reference_paths()
    paths: dict[AgentKey, ReferencePath] = {}
    routes: dict[AgentKey, str] = {}
    for track in recording.tracks:
        # Assignment files name plain integer ids (the generator writes no prefixes).
        route_id = None if track.key.prefix else assignment.get(track.key.track_id)
        if route_id is None:
            raise MapFileError(f"{source}: track {track.key} has no route in the assignment file")
        paths[track.key] = by_route[route_id]
        routes[track.key] = route_id
    return paths, routes


def matched_paths(
    recording: Recording, road_map: RoadMap, speed_limit_mps: float | None = None
) -> tuple[dict[AgentKey, ReferencePath], dict[AgentKey, str], frozenset[AgentKey]]:
    """Each vehicle track's map-matched route (one shared path object per route);
    the own track for the others, named in the third element."""
    from replay.routes.candidates import RouteIndex
    from replay.routes.matching import match_track

    index = RouteIndex(road_map)
    by_route = road_map.reference_paths()
    paths: dict[AgentKey, ReferencePath] = {}
    routes: dict[AgentKey, str] = {}
    for track in recording.tracks:
        route_id = None
        if track.agent_type.is_vehicle:
            route_id = match_track(index, track.xy_m, track.yaw_rad)
        if route_id is not None:
            paths[track.key], routes[track.key] = by_route[route_id], route_id
    unmatched = frozenset(t.key for t in recording.tracks if t.key not in routes)
    paths |= own_track_paths(recording, speed_limit_mps, unmatched)
    return paths, routes, unmatched


def load_source(
    path: Path | str, speed_limit_mps: float | None = None, road_map: RoadMap | None = None
) -> TrackSource:
    """Read a track file and give every track its reference path (module
    docstring): a generated file's map and assignment beside it win over a
    given `road_map`."""
    track_file = Path(path)
    recording = read_recording(track_file)
    companions = companion_files(track_file)
    if companions is None and road_map is not None:
        paths, routes, oracle = matched_paths(recording, road_map, speed_limit_mps)
        return TrackSource(recording, paths, routes, road_map, oracle)
    if companions is None:
        paths = own_track_paths(recording, speed_limit_mps)
        return TrackSource(recording, paths, {}, None, frozenset(paths))
    map_file, routes_file = companions
    road_map = load_map(map_file)
    assignment = load_assignment(routes_file, road_map)
    paths, routes = route_paths(recording, road_map, assignment, str(routes_file))
    return TrackSource(recording, paths, routes, road_map)


def merge_sources(sources: Sequence[TrackSource]) -> TrackSource:
    """One source of the files of one recording (module docstring), their
    tracks in file order; ValueError naming the files where they are not one
    recording's."""
    if not sources:
        raise ValueError("merge_sources: no source")
    if len(sources) == 1:
        return sources[0]
    names = " + ".join(s.recording.source for s in sources)
    if any(s.road_map is not sources[0].road_map for s in sources[1:]):
        raise ValueError(f"{names}: the files lie on different maps, so they are not one recording")
    # the reader holds timestamp_ms - FRAME_PERIOD_MS x frame_id fixed per file
    # (per case in a challenge file): one recording's files agree on it
    clock: dict[int | None, tuple[int, str]] = {}  # case -> (offset ms, the file)
    owner: dict[AgentKey, str] = {}
    for s in sources:
        for track in s.recording.tracks:
            if track.key in owner:
                raise ValueError(
                    f"{names}: track {track.key} is in {owner[track.key]} and "
                    f"{s.recording.source}: files of one recording hold distinct tracks"
                )
            owner[track.key] = s.recording.source
            offset = int(track.timestamp_ms[0] - FRAME_PERIOD_MS * track.frame_ids[0])
            seen, where = clock.setdefault(track.key.case_id, (offset, s.recording.source))
            if offset != seen:
                raise ValueError(
                    f"{names}: the files' frames run on different clocks (timestamp_ms - "
                    f"{FRAME_PERIOD_MS} x frame_id: {where}: {seen} ms, {s.recording.source}: "
                    f"{offset} ms), so they are not one recording"
                )
    first = sources[0].recording
    recording = replace(
        first,
        source=names,
        tracks=tuple(t for s in sources for t in s.recording.tracks),
        extra_columns=tuple(dict.fromkeys(c for s in sources for c in s.recording.extra_columns)),
        defaulted_agent_type=any(s.recording.defaulted_agent_type for s in sources),
    )
    return TrackSource(
        recording,
        {k: v for s in sources for k, v in s.paths.items()},
        {k: v for s in sources for k, v in s.routes.items()},
        sources[0].road_map,
        frozenset(k for s in sources for k in s.oracle_keys),
    )


def load_sources(
    paths: Sequence[Path | str],
    speed_limit_mps: float | None = None,
    road_map: RoadMap | None = None,
) -> TrackSource:
    """`load_source` of each file, as one recording's (merge_sources): the
    files after the first on the map the first brought (a generated file's,
    beside it) unless `road_map` is given."""
    if not paths:
        raise ValueError("load_sources: no file")
    first = load_source(paths[0], speed_limit_mps, road_map)
    rest = [load_source(p, speed_limit_mps, first.road_map) for p in paths[1:]]
    return merge_sources([first, *rest])
