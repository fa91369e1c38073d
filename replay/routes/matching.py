"""Map matching of a whole recorded track: the route it drove, from the map.

The paper's "ground-truth route" protocol on real data, without the oracle of
a track's own future: the route is the one that explains the whole track best,

    argmin over routes r covering the track of mean_t d_r(t)^2,

with d_r(t) the lateral offset of the track's point t from r's centreline along
a continuous projection (`ReferencePath.project_trajectory`: no jumps to the
other leg of a U-turn). A route covers the track when the track's first and
last points project inside it (s in [-end_margin_m, length + end_margin_m]) and
the track runs forwards along it. Only routes that are candidates
(candidates.py) somewhere in the track's first and somewhere in its last
quarter are scored. No route, a track that hardly moves (no direction) or a
best mean |d| above `max_mean_abs_d_m` is no match (None).

Routes with the same geometry over the track's extent (a track first seen on a
roundabout's circle fits every entry's route to its exit) score alike: the
match names them in `ambiguous` (RMS offsets within `ambiguity_m` of the
best's), and the best is taken all the same (lowest RMS, then map order).

`recording_truth` gives the vehicle tracks of a recording their true routes:
a generated file's assignment, else the unambiguous match (what `routes
evaluate` scores against and `routes prior` counts).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from replay.arrays import FloatArray
from replay.geometry import arc_length_m
from replay.maps import RoadMap
from replay.routes.candidates import RouteIndex
from replay.types import AgentKey, Recording


@dataclass(frozen=True)
class MatchConfig:
    """max_mean_abs_d_m: the worst mean |d| of a match; end_margin_m: coverage
    slack at a route's ends; ambiguity_m: RMS offset difference under which two
    routes fit alike; min_travel_m: a track shorter than this has no direction;
    sample_step: every how many points the shortlist's candidates are looked up."""

    max_mean_abs_d_m: float = 2.0
    end_margin_m: float = 5.0
    ambiguity_m: float = 0.05
    min_travel_m: float = 1.0
    sample_step: int = 5


@dataclass(frozen=True)
class TrackMatch:
    """route_id the match (None: none, `reason` says why); rms_d_m and
    mean_abs_d_m of its lateral offsets; ambiguous: other routes that fit alike;
    scored: how many routes were scored."""

    route_id: str | None
    rms_d_m: float
    mean_abs_d_m: float
    ambiguous: tuple[str, ...] = ()
    scored: int = 0
    reason: str | None = None


def _index(road_map: RoadMap | RouteIndex) -> RouteIndex:
    return road_map if isinstance(road_map, RouteIndex) else RouteIndex(road_map)


def match_track_detail(
    road_map: RoadMap | RouteIndex,
    xy_m: FloatArray,
    heading_rad: FloatArray | None = None,
    config: MatchConfig = MatchConfig(),
) -> TrackMatch:
    """The match of a (T, 2) track with its (T,) headings (NaN or None: unknown)."""
    index = _index(road_map)
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    nan = float("nan")
    if len(xy) < 2 or float(arc_length_m(xy)[-1]) < config.min_travel_m:
        return TrackMatch(None, nan, nan, reason="stationary")
    heading = (
        np.full(len(xy), np.nan)
        if heading_rad is None
        else np.asarray(heading_rad, dtype=np.float64).reshape(-1)
    )
    sample = np.unique(np.r_[np.arange(0, len(xy), max(config.sample_step, 1)), len(xy) - 1])
    pairs = index.candidates(xy[sample], heading[sample])
    quarter = max(len(sample) // 4, 1)
    early = set(pairs.route[pairs.agent < quarter].tolist())
    late = set(pairs.route[pairs.agent >= len(sample) - quarter].tolist())
    shortlist = sorted(early & late)
    scores: list[tuple[float, float, int]] = []
    for row in shortlist:
        s, d = index.paths[row].project_trajectory(xy)
        length = float(index.length_m[row])
        covers = (
            s[0] >= -config.end_margin_m and s[-1] <= length + config.end_margin_m and s[-1] > s[0]
        )
        if covers:
            scores.append((float(np.sqrt(np.mean(d * d))), float(np.mean(np.abs(d))), row))
    if not scores:
        return TrackMatch(None, nan, nan, scored=0, reason="no_route")
    scores.sort()
    rms, mean_abs, row = scores[0]
    if mean_abs > config.max_mean_abs_d_m:
        return TrackMatch(None, rms, mean_abs, scored=len(scores), reason="too_far")
    alike = tuple(index.route_ids[r] for q, _, r in scores[1:] if q - rms <= config.ambiguity_m)
    return TrackMatch(index.route_ids[row], rms, mean_abs, alike, len(scores))


def match_track(
    road_map: RoadMap | RouteIndex,
    xy_m: FloatArray,
    heading_rad: FloatArray | None = None,
    config: MatchConfig = MatchConfig(),
) -> str | None:
    """The route a whole (T, 2) track drove (module docstring), or None."""
    return match_track_detail(road_map, xy_m, heading_rad, config).route_id


def recording_truth(
    recording: Recording,
    assignment: dict[Any, str],
    index: RouteIndex,
    config: MatchConfig = MatchConfig(),
) -> tuple[dict[AgentKey, str], dict[str, Any]]:
    """key -> true route id of every vehicle track of a recording that has one:
    its assignment (a generated file's routes file, when the map has every
    route it names), else its unambiguous match; and what the file's truth
    was (`truth`: assignment or matched; `matching`: the matches' counts)."""
    usable = bool(assignment) and all(r in index.row_of for r in assignment.values())
    truth: dict[AgentKey, str] = {}
    matching: Counter[str] = Counter()
    for track in recording.tracks:
        if not track.agent_type.is_vehicle:
            continue
        m = match_track_detail(index, track.xy_m, track.yaw_rad, config)
        matching["tracks"] += 1
        if m.route_id is None:
            matching[f"none_{m.reason}"] += 1
        elif m.ambiguous:
            matching["ambiguous"] += 1
        if usable:
            given = assignment.get(track.key)
            if given is None:
                continue
            truth[track.key] = given
            if m.route_id == given:
                matching["agree"] += 1
            elif given in m.ambiguous:
                matching["disagree_fits_alike"] += 1  # the given route fits as well
            else:
                matching["disagree"] += 1
        elif m.route_id is not None and not m.ambiguous:
            truth[track.key] = m.route_id
        else:
            matching["unscored"] += 1
    return truth, {"truth": "assignment" if usable else "matched", "matching": dict(matching)}
