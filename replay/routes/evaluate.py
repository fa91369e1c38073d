"""How well the online route belief knows an agent's route, replayed on track files.

Each file is replayed frame by frame (all its agents together, frame order; a
challenge file case by case) through one `RouteBelief`; vehicles only (other
agent types are counted, not scored: route prediction is for vehicles). The
truth is a generated file's track -> route assignment where every route it
names is in the map, else `match_track` of the whole track (a track with no
match, or an ambiguous one, is counted and not scored). Every track is matched
either way, and where there is an assignment the two are compared.

Scored are the agent-frames with at least `history_frames` (10: 1 s at 10 Hz)
observations of the agent, this one included: top-1 (the most probable route
is the true one) and top-3 accuracy, and the share with no candidate (counted
wrong). Routes that share their way have exactly equal probabilities there; a
tie across the cut is scored as a random tie-break would be, in expectation
(the true route tied with two others for first place: a third of a hit).
And the ways the service publishes (replay.routes.ways, ROUTE_MODES of
them): `first_way`, the true route runs the way of the most probable route
(the way the published predictions follow), and `in_ways`, it runs one of
the published ways (that or a mode); as the service publishes them, ties
broken in the belief's order.

The curve is against the distance to the branching point: the arc length of
the agent on its true route minus the route's branch point, where the route
parts from the last other route that shares its way from the start (its
centreline more than `branch_tolerance_m` from the other's). Also apart: the
agents seen from their route's entry on and those first seen more than 10 m
along it (in the map at a file's first frame, or out of sight before), whose
route only the part seen can tell. Routes that
share their start with no other route ("unshared": nothing to tell apart from
the start on) and routes that never part from another ("identical") are
reported apart.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np

from replay.arrays import FloatArray
from replay.maps import RoadMap
from replay.routes.belief import BeliefConfig, RouteBelief
from replay.routes.candidates import RouteIndex
from replay.routes.matching import MatchConfig, recording_truth
from replay.routes.prior import RoutePrior
from replay.routes.ways import ROUTE_MODES, Ways, route_ways
from replay.sources import load_source
from replay.types import HISTORY_FRAMES, AgentKey, Recording

BRANCH_TOLERANCE_M: Final = 0.25
BIN_EDGES_M: Final = (-30.0, -20.0, -10.0, 0.0, 10.0)
BIN_LABELS: Final = ("<-30", "-30..-20", "-20..-10", "-10..0", "0..10", ">10")
FIRST_SEEN_INSIDE_M: Final = 10.0  # a track first seen further along its route joined mid-route
UNSHARED: Final = "unshared"
IDENTICAL: Final = "identical"


@dataclass(frozen=True)
class EvaluateConfig:
    belief: BeliefConfig = field(default_factory=BeliefConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    history_frames: int = HISTORY_FRAMES
    branch_tolerance_m: float = BRANCH_TOLERANCE_M


def branch_points(
    index: RouteIndex, tolerance_m: float = BRANCH_TOLERANCE_M
) -> dict[str, float | None]:
    """Per route, the arc length where it parts from the last other route that
    shares its start (module docstring): None when none shares it, inf when one
    never parts from it."""
    out: dict[str, float | None] = {}
    for row, rid in enumerate(index.route_ids):
        path = index.paths[row]
        inside = (path.s_m >= 0.0) & (path.s_m <= index.length_m[row])
        xy, s_own = path.xy_m[inside], path.s_m[inside]
        start_heading = float(index.tangent_heading_rad(np.array([row]), np.array([0.0]))[0])
        branch: float | None = None
        for other, other_path in enumerate(index.paths):
            if other == row:
                continue
            s0, d0 = other_path.project(xy[:1])
            other_heading = index.tangent_heading_rad(np.array([other]), s0)[0]
            aligned = abs(math.remainder(float(other_heading) - start_heading, 2 * math.pi))
            if not (abs(d0[0]) <= tolerance_m and abs(s0[0]) <= 1.0 and aligned < 0.3):
                continue
            _, d = other_path.project_trajectory(xy, s_start_hint_m=float(s0[0]))
            apart = np.flatnonzero(np.abs(d) > tolerance_m)
            parts = math.inf if len(apart) == 0 else float(s_own[apart[0]])
            branch = parts if branch is None else max(branch, parts)
        out[rid] = branch
    return out


def ranked_credit(
    top_route: np.ndarray, top_probability: FloatArray, true_row: np.ndarray
) -> tuple[FloatArray, FloatArray]:
    """(M,) top-1 and top-3 credit of each scored row: 1 or 0, and a share where
    the true route ties with others across the cut (routes sharing their way
    have exactly equal probabilities): the expected hit of a random tie-break."""
    hit = top_route == true_row[:, None]
    found = hit.any(axis=1)
    p_true = np.where(found, np.nansum(np.where(hit, top_probability, 0.0), axis=1), np.nan)
    tol = 1e-9 * p_true[:, None] + 1e-12
    p = np.where(np.isnan(top_probability), -1.0, top_probability)
    above = (p > p_true[:, None] + tol).sum(axis=1)
    tied = (np.abs(p - p_true[:, None]) <= tol).sum(axis=1)
    out = []
    for k in (1, 3):
        credit = np.clip((k - above) / np.maximum(tied, 1), 0.0, 1.0)
        out.append(np.where(found, credit, 0.0))
    return out[0], out[1]


def distance_bin(distance_m: FloatArray) -> FloatArray:
    """Bin index (0 .. len(BIN_LABELS) - 1) of distances to the branch point."""
    return np.asarray(np.searchsorted(np.array(BIN_EDGES_M), distance_m, side="right"))


@dataclass
class _Tally:
    """Scored agent-frames of one group."""

    frames: int = 0
    top1: float = 0.0
    top3: float = 0.0
    no_candidate: int = 0
    best_probability: float = 0.0
    first_way: int = 0
    in_ways: int = 0

    def add(self, top1: np.ndarray, top3: np.ndarray, none: np.ndarray, p: np.ndarray,
            way: np.ndarray) -> None:  # fmt: skip
        self.frames += int(len(top1))
        self.top1 += float(top1.sum())
        self.top3 += float(top3.sum())
        self.no_candidate += int(none.sum())
        self.best_probability += float(np.nansum(p))
        self.first_way += int((way == 0).sum())
        self.in_ways += int((way >= 0).sum())

    def report(self) -> dict[str, Any]:
        share = (lambda k: round(k / self.frames, 4)) if self.frames else (lambda k: None)
        return {
            "frames": self.frames,
            "top1": share(self.top1),
            "top3": share(self.top3),
            "no_candidate": share(self.no_candidate),
            "mean_best_probability": share(self.best_probability),
            "first_way": share(self.first_way),
            "in_ways": share(self.in_ways),
        }


@dataclass
class _Run:
    """What a whole evaluation accumulates."""

    overall: _Tally = field(default_factory=_Tally)
    bins: dict[str, _Tally] = field(default_factory=lambda: {b: _Tally() for b in BIN_LABELS})
    bins_from_entry: dict[str, _Tally] = field(
        default_factory=lambda: {b: _Tally() for b in BIN_LABELS}
    )
    by_route: dict[str, _Tally] = field(default_factory=dict)
    unshared: _Tally = field(default_factory=_Tally)
    identical: _Tally = field(default_factory=_Tally)
    from_entry: _Tally = field(default_factory=_Tally)
    mid_route: _Tally = field(default_factory=_Tally)
    update_s: list[float] = field(default_factory=list)
    update_agents: list[int] = field(default_factory=list)
    vehicle_frames: int = 0
    vehicle_frames_no_candidate: int = 0
    skipped: Counter[str] = field(default_factory=Counter)


def evaluate_recording(
    recording: Recording,
    index: RouteIndex,
    assignment: dict[Any, str],
    config: EvaluateConfig,
    run: _Run,
    branches: dict[str, float | None],
    route_prior: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Replay one recording into `run`; the file's own summary."""
    truth, summary = recording_truth(recording, assignment, index, config.match)
    tracks = {t.key: t for t in recording.tracks}
    s_true: dict[AgentKey, FloatArray] = {}
    for key, rid in truth.items():
        s_true[key], _ = index.paths[index.row_of[rid]].project_trajectory(tracks[key].xy_m)
    last_frame = {t.key: t.last_frame for t in recording.tracks}
    for case_id in recording.case_ids:
        belief = RouteBelief(index, config.belief, route_prior)
        seen: Counter[AgentKey] = Counter()
        for frame in recording.frames(case_id):
            vehicle = np.array([t.is_vehicle for t in frame.agent_types], dtype=bool)
            run.skipped["not_a_vehicle"] += int((~vehicle).sum())
            rows = np.flatnonzero(vehicle)
            keys = [frame.keys[i] for i in rows]
            if keys:
                speed = np.hypot(*frame.velocity_mps[rows].T)
                t0 = time.perf_counter()
                result = belief.update(
                    keys, frame.xy_m[rows], frame.heading_rad[rows], speed, frame.frame_id
                )
                run.update_s.append(time.perf_counter() - t0)
                run.update_agents.append(len(keys))
                run.vehicle_frames += len(keys)
                run.vehicle_frames_no_candidate += int((result.candidates == 0).sum())
                ways = route_ways(result, index, speed, ROUTE_MODES)
                _score(run, result, ways, keys, seen, truth, s_true, branches, index, config)
            belief.forget([k for k in frame.keys if last_frame[k] == frame.frame_id])
    summary["tracks"] = len(recording.tracks)
    summary["vehicle_tracks"] = sum(t.agent_type.is_vehicle for t in recording.tracks)
    summary["scored_tracks"] = len(truth)
    return summary


def _score(
    run: _Run,
    result: Any,
    ways: Ways,
    keys: Sequence[AgentKey],
    seen: Counter[AgentKey],
    truth: dict[AgentKey, str],
    s_true: dict[AgentKey, FloatArray],
    branches: dict[str, float | None],
    index: RouteIndex,
    config: EvaluateConfig,
) -> None:
    picked, true_rows, distance, kinds, joined = [], [], [], [], []
    for i, key in enumerate(keys):
        seen[key] += 1
        rid = truth.get(key)
        if rid is None:
            continue
        if seen[key] < config.history_frames:
            continue
        picked.append(i)
        true_rows.append(index.row_of[rid])
        joined.append(float(s_true[key][0]) > FIRST_SEEN_INSIDE_M)
        branch = branches[rid]
        s = float(s_true[key][seen[key] - 1])
        if branch is None:
            kinds.append(UNSHARED)
            distance.append(math.nan)
        elif math.isinf(branch):
            kinds.append(IDENTICAL)
            distance.append(math.nan)
        else:
            kinds.append("")
            distance.append(s - branch)
    if not picked:
        return
    rows = np.array(picked)
    true_row = np.array(true_rows)
    top1, top3 = ranked_credit(result.top_route[rows], result.top_probability[rows], true_row)
    none = result.candidates[rows] == 0
    p = result.top_probability[rows, 0]
    # the published way holding the true route (0: the first; -1: none of them)
    hit = result.top_route[rows] == true_row[:, None]
    way = np.where(hit.any(axis=1), ways.member[rows, hit.argmax(axis=1)], -1)
    columns = (top1, top3, none, p, way)
    run.overall.add(*columns)
    late = np.array(joined)
    run.from_entry.add(*(c[~late] for c in columns))
    run.mid_route.add(*(c[late] for c in columns))
    kind = np.array(kinds)
    for name, tally in ((UNSHARED, run.unshared), (IDENTICAL, run.identical)):
        m = kind == name
        tally.add(*(c[m] for c in columns))
    branched = kind == ""
    bins = distance_bin(np.array(distance)[branched])
    b_columns = tuple(c[branched] for c in columns)
    b_late = late[branched]
    for b, label in enumerate(BIN_LABELS):
        m = bins == b
        run.bins[label].add(*(c[m] for c in b_columns))
        m &= ~b_late
        run.bins_from_entry[label].add(*(c[m] for c in b_columns))
    for r in np.unique(true_row).tolist():
        m = true_row == r
        tally = run.by_route.setdefault(index.route_ids[r], _Tally())
        tally.add(*(c[m] for c in columns))


def evaluate_files(
    road_map: RoadMap,
    track_files: Sequence[Path | str],
    config: EvaluateConfig = EvaluateConfig(),
    route_prior: RoutePrior | None = None,
) -> dict[str, Any]:
    """The report (one JSON-ready object) of `track_files` replayed on
    `road_map`; with `route_prior` (counted for this map's routes:
    replay.routes.prior), the belief starts from its route frequencies instead
    of uniform."""
    # every candidate ranked, so that ties across the top-3 cut are seen
    config = replace(config, belief=replace(config.belief, top_k=max(config.belief.top_k, 16)))
    index = RouteIndex(road_map, config.belief.candidates)
    branches = branch_points(index, config.branch_tolerance_m)
    prior: dict[str, float] | None = None
    prior_report: dict[str, Any] | None = None
    if route_prior is not None:
        why_not = route_prior.mismatch(road_map)
        if why_not is not None:
            raise ValueError(f"{route_prior.describe()} is not for map {road_map.name}: {why_not}")
        prior = route_prior.weights
        prior_report = {
            "file": route_prior.source or None,
            "files": list(route_prior.files),
            "tracks": route_prior.tracks,
            "weights": {rid: round(w, 4) for rid, w in prior.items()},
        }
    run = _Run()
    files = []
    for path in track_files:
        source = load_source(Path(path))
        summary = evaluate_recording(
            source.recording, index, source.routes, config, run, branches, prior
        )
        files.append({"file": str(path), **summary})
    matching: Counter[str] = Counter()
    for f in files:
        matching.update(f["matching"])
    return {
        "map": road_map.name,
        "routes": len(index),
        "history_frames": config.history_frames,
        "branch_tolerance_m": config.branch_tolerance_m,
        "files": files,
        "after_history": run.overall.report(),
        "by_distance_to_branch_m": {label: run.bins[label].report() for label in BIN_LABELS},
        "by_distance_to_branch_m_seen_from_entry": {
            label: run.bins_from_entry[label].report() for label in BIN_LABELS
        },
        "from_entry": run.from_entry.report(),
        "first_seen_mid_route": run.mid_route.report(),
        "unshared_routes": run.unshared.report(),
        "identical_routes": run.identical.report(),
        "by_route": {rid: run.by_route[rid].report() for rid in sorted(run.by_route)},
        "branch_points_m": {
            rid: (None if b is None else (b if math.isfinite(b) else "never"))
            for rid, b in branches.items()
        },
        "vehicle_frames": run.vehicle_frames,
        "no_candidate_share": (
            round(run.vehicle_frames_no_candidate / run.vehicle_frames, 4)
            if run.vehicle_frames
            else None
        ),
        "skipped_frames": dict(run.skipped),
        "update_ms": _timing(run),
        "matching": dict(matching),
        "route_prior": prior_report,
        "config": _config_json(config),
    }


def _timing(run: _Run) -> dict[str, Any] | None:
    """The belief's cost per frame in this replay (frames with vehicles)."""
    if not run.update_s:
        return None
    ms = np.array(run.update_s) * 1e3
    return {
        "frames": len(ms),
        "p50": round(float(np.percentile(ms, 50)), 3),
        "p90": round(float(np.percentile(ms, 90)), 3),
        "mean_agents": round(float(np.mean(run.update_agents)), 1),
        "max_agents": int(np.max(run.update_agents)),
    }


def _config_json(config: EvaluateConfig) -> dict[str, Any]:
    doc = asdict(config)
    return {k: v for k, v in doc.items() if k not in ("history_frames", "branch_tolerance_m")}
