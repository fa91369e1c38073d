"""Route candidates, the online route belief, map matching and `routes evaluate`
(replay/routes/): on the built-in maps, generated tracks and a two-lane road
built here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from replay.maps import RoadMap, Route
from replay.routes import BeliefConfig, RouteBelief, RouteIndex, match_track, match_track_detail
from replay.routes.belief import fit_route_prior
from replay.routes.bench import bench_belief
from replay.routes.candidates import Pairs
from replay.routes.evaluate import branch_points, ranked_credit
from replay.routes.raster import frenet_table
from replay.routes.together import WAY_TOLERANCE_M, RunTogether, together_table
from replay.routes.ways import route_ways
from replay.sources import companion_files, load_source
from replay.synth.dataset import generate
from replay.synth.maps_builtin import MAP_NAMES, build_map
from replay.synth.scenario import ScenarioConfig
from service.cli import main

DT_S = 0.1


@pytest.fixture(scope="module")
def indexes() -> dict[str, RouteIndex]:
    return {name: RouteIndex(build_map(name)) for name in MAP_NAMES}


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One short generated track file per built-in map."""
    out = tmp_path_factory.mktemp("routes-data")
    return {
        name: generate(ScenarioConfig(name, 1.5, 4, warmup_s=20.0), out).files.tracks
        for name in MAP_NAMES
    }


def _drive(index: RouteIndex, rows: np.ndarray, s0_m: float, speed_mps: float, frames: int,
           d_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(frames, N, 2) positions and (frames, N) headings of agents driving routes `rows`."""
    s = s0_m + speed_mps * DT_S * np.arange(frames)[:, None] + np.zeros(len(rows))
    s = np.minimum(s, index.length_m[rows] - 1.0)
    which = np.broadcast_to(rows, s.shape)
    xy, heading = index.bank.point_and_heading(which.ravel(), s.ravel(), d_m)
    return xy.reshape(frames, len(rows), 2), heading.reshape(frames, len(rows))


def _two_lanes() -> RoadMap:
    """A straight eastbound road with two lanes 3.5 m apart, a route in each."""
    x = np.linspace(0.0, 300.0, 601)

    def lane(name: str, y: float) -> Route:
        xy = np.stack([x, np.full_like(x, y)], axis=1)
        return Route(f"{name}->{name}", name, name, xy, np.full(len(x), 13.0))

    return RoadMap(
        "two_lanes", (), {r.route_id: r for r in (lane("right", 0.0), lane("left", 3.5))}
    )


# ---- candidates -----------------------------------------------------------------------


@pytest.mark.parametrize("name", MAP_NAMES)
def test_an_agent_on_an_entry_arm_has_exactly_its_entry_routes(
    name: str, indexes: dict[str, RouteIndex]
) -> None:
    index = indexes[name]
    rows = np.arange(len(index))
    xy, heading = _drive(index, rows, 10.0, 0.0, 1)
    found = index.candidate_ids(xy[0], heading[0], np.full(len(rows), 8.0))
    for row, ids in zip(rows, found):
        entry = index.entry[row]
        assert set(ids) == {r for r, e in zip(index.route_ids, index.entry) if e == entry}


@pytest.mark.parametrize("name", MAP_NAMES)
def test_off_the_map_wrong_way_or_beside_the_lane_is_no_candidate(
    name: str, indexes: dict[str, RouteIndex]
) -> None:
    index = indexes[name]
    xy, heading = _drive(index, np.array([0]), 20.0, 0.0, 1)
    far = np.array([[0.0, 0.0], xy[0, 0] + [500.0, 0.0]])
    assert index.candidate_ids(far) == [[], []]
    # the way back along an entry lane, and 4 m to its left (oncoming lane or off the road)
    assert index.candidate_ids(xy[0], heading[0] + np.pi, np.array([8.0])) == [[]]
    aside, _ = _drive(index, np.array([0]), 20.0, 0.0, 1, d_m=4.0)  # left: the other way
    assert index.candidate_ids(aside[0], heading[0], np.array([8.0])) == [[]]


def test_shared_stretches_project_as_the_routes_themselves(indexes: dict[str, RouteIndex]) -> None:
    """Pairs on routes sharing a stretch are projected once, on the lowest route:
    s and d agree with each route's own projection to centimetres."""
    index = indexes["roundabout"]
    rng = np.random.default_rng(0)
    route = rng.integers(0, len(index), 400)
    s = rng.uniform(0.0, 1.0, 400) * index.length_m[route]
    xy, heading = index.bank.point_and_heading(route, s, rng.uniform(-2.0, 2.0, 400))
    agent, rows, hint, window = index.nearby(xy)
    pairs = index.project(agent, rows, xy, heading, hint, window)
    s_own, d_own = index.bank.project(rows, xy[agent], hint, window)
    near = np.abs(d_own) < 2.5
    assert np.abs(pairs.d_m - d_own)[near].max() < 0.05
    assert np.abs(pairs.s_m - s_own)[near].max() < 0.2
    assert index.shared_share > 0.5  # the circle and the entry arms are shared


@pytest.mark.parametrize("name", MAP_NAMES)
def test_the_raster_finds_every_route_near_a_point_as_projection_does(
    name: str, indexes: dict[str, RouteIndex]
) -> None:
    """The belief's table lookup (raster.py) against the exact projection: every
    gated candidate found, the same (s, d) to centimetres, routes sharing a
    stretch tied exactly, nothing off the map or at NaN."""
    index = indexes[name]
    rng = np.random.default_rng(1)
    n = 600
    route = rng.integers(0, len(index), n)
    s = rng.uniform(0.0, 1.0, n) * index.length_m[route]
    xy, heading = index.bank.point_and_heading(route, s, rng.uniform(-2.4, 2.4, n))
    heading = heading + rng.normal(0.0, 0.1, n)
    speed = np.full(n, 8.0)
    found = Pairs(*frenet_table(index).lookup(xy, heading))
    found = found.take(index.gate(found, speed))
    exact = index.candidates(xy, heading, speed)
    pairs_found = set(zip(found.agent.tolist(), found.route.tolist()))
    pairs_exact = set(zip(exact.agent.tolist(), exact.route.tolist()))
    # the gates' edges (|d| at 2.5 m, s at the end margin) may differ by the approximation
    assert len(pairs_exact - pairs_found) <= 0.01 * len(pairs_exact)
    assert len(pairs_found - pairs_exact) <= 0.01 * len(pairs_exact)
    own = found.route == route[found.agent]
    s_own, d_own = index.bank.project(found.route[own], xy[found.agent[own]], found.s_m[own], 2.0)
    assert np.abs(found.s_m[own] - s_own).max() < 0.15
    assert np.abs(found.d_m[own] - d_own).max() < 0.05
    # on an entry arm (before any fork) its routes share the way: the very same d
    # and heading error for each
    rows = np.arange(len(index))
    arm_xy, arm_heading = _drive(index, rows, 10.0, 0.0, 1, d_m=0.3)
    arm = Pairs(*frenet_table(index).lookup(arm_xy[0], arm_heading[0] + 0.05))
    arm = arm.take(index.gate(arm, np.full(len(rows), 8.0)))
    for a in rows.tolist():
        mine = arm.agent == a
        assert {index.entry[r] for r in arm.route[mine].tolist()} == {index.entry[a]}
        assert len(set(arm.d_m[mine].tolist())) == 1
        assert len(set(arm.heading_error_rad[mine].tolist())) == 1
    off = np.array([[np.nan, np.nan], xy[0] + [5000.0, 0.0], xy[0] - [0.0, 5000.0]])
    assert len(frenet_table(index).lookup(off, np.zeros(3))[0]) == 0


# ---- the belief -----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_an_agent_that_commits_to_an_exit_ends_on_its_route(
    name: str, indexes: dict[str, RouteIndex]
) -> None:
    index = indexes[name]
    rows = np.arange(len(index))
    frames = int(index.length_m.max() / (8.0 * DT_S)) + 1
    xy, heading = _drive(index, rows, 2.0, 8.0, frames, d_m=0.2)
    belief = RouteBelief(index)
    ids = [f"agent{r}" for r in rows]
    entry_share = None
    for k in range(frames):
        result = belief.update(ids, xy[k], heading[k], np.full(len(rows), 8.0))
        if k == 5:  # still on the entry arm: the entry's routes, alike
            entry_share = result.top_probability[:, 0]
    assert entry_share is not None
    assert np.allclose(entry_share, 1.0 / np.array([index.entry.count(e) for e in index.entry]))
    assert result.best_route_ids() == list(index.route_ids)
    assert (result.best_probability > 0.9).all()
    top = result.top(0)
    assert top[0][0] == index.route_ids[0] and len(top) == min(3, int(result.candidates[0]))
    assert sum(belief.probabilities(ids[0]).values()) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("road", "lane", "other"),
    [("two_lanes", "right->right", "left->left"),
     ("merge", "west_left->east_left", "west_right->east_right")],
)  # fmt: skip
def test_a_lane_change_moves_the_belief(road: str, lane: str, other: str) -> None:
    """6 s in one lane, 3 s across (a cosine), on in the next lane to the side."""
    index = RouteIndex(_two_lanes() if road == "two_lanes" else build_map("merge"))
    belief = RouteBelief(index)
    speed, frames = 12.0, 150
    s = 10.0 + speed * DT_S * np.arange(frames)
    side = 3.5 if road == "two_lanes" else -3.5
    u = np.clip((np.arange(frames) - 60) / 30.0, 0.0, 1.0)
    d = side * (1 - np.cos(np.pi * u)) / 2
    rows = np.full(frames, index.row_of[lane])
    xy, tangent = index.bank.point_and_heading(rows, s, d)
    heading = tangent + np.arctan2(np.gradient(d), speed * DT_S)
    p_other = []
    for k in range(frames):
        result = belief.update([7], xy[k : k + 1], heading[k : k + 1], np.array([speed]))
        p_other.append(belief.probabilities(7).get(other, 0.0))
    assert max(p_other[:70]) < 0.01  # in its lane, and a metre towards the other
    assert min(p_other[90:]) > 0.99  # two thirds across and on
    assert result.best(0) == other


def test_an_agent_with_no_candidate_gets_none_and_forget_drops_it(
    indexes: dict[str, RouteIndex],
) -> None:
    index = indexes["intersection"]
    belief = RouteBelief(index)
    xy, heading = _drive(index, np.array([0, 1]), 5.0, 0.0, 1)
    pts = np.array([xy[0, 0], [0.0, 0.0]])
    result = belief.update(["a", "b"], pts, np.array([heading[0, 0], 0.0]), np.array([5.0, 5.0]))
    assert result.candidates.tolist() == [3, 0]
    assert result.best(1) is None and result.top(1) == []
    assert np.isnan(result.best_probability[1]) and np.isnan(result.best_s_m[1])
    # the agent leaves the map: its routes are dropped; gone, it is forgotten
    result = belief.update(["a"], np.array([[0.0, 0.0]]), np.array([0.0]), np.array([5.0]))
    assert result.candidates.tolist() == [0] and belief.probabilities("a") == {}
    belief.update(["b"], xy[0, :1], heading[0, :1], np.array([5.0]))
    belief.forget(["b", "never-seen"])
    assert belief.probabilities("b") == {} and "b" not in belief.agents()
    with pytest.raises(ValueError, match="distinct"):
        belief.update(["c", "c"], xy[0], heading[0], np.array([5.0, 5.0]))


def test_an_agent_missing_frames_is_found_again_further_on(indexes: dict[str, RouteIndex]) -> None:
    index = indexes["roundabout"]
    rows = np.array([index.row_of["east->west"]])
    xy, heading = _drive(index, rows, 5.0, 8.0, 160)
    belief = RouteBelief(index, BeliefConfig(top_k=4))
    for k in list(range(0, 100)) + list(range(130, 160)):  # 3 s unseen on the circle
        result = belief.update([1], xy[k], heading[k], np.array([8.0]), frame_id=k)
    assert result.best(0) == "east->west"
    assert abs(result.best_s_m[0] - (5.0 + 8.0 * DT_S * 159)) < 0.5


def test_unknown_heading_and_standing_agents_still_get_candidates(
    indexes: dict[str, RouteIndex],
) -> None:
    index = indexes["merge"]
    xy, _ = _drive(index, np.arange(3), 30.0, 0.0, 1)
    result = RouteBelief(index).update([0, 1, 2], xy[0], np.full(3, np.nan), np.full(3, np.nan))
    assert result.candidates.tolist() == [1, 1, 1]
    assert result.best_route_ids() == list(index.route_ids)


def test_a_route_prior_favours_routes_before_their_fork(indexes: dict[str, RouteIndex]) -> None:
    index = indexes["intersection"]
    prior = fit_route_prior(index.route_ids, ["east->west"] * 8 + ["east->north"])
    assert sum(prior.values()) == pytest.approx(1.0) and min(prior.values()) > 0
    xy, heading = _drive(index, np.array([index.row_of["east->west"]]), 5.0, 8.0, 20)
    uniform, informed = RouteBelief(index), RouteBelief(index, route_prior=prior)
    for k in range(20):
        a = uniform.update([1], xy[k], heading[k], np.array([8.0]))
        b = informed.update([1], xy[k], heading[k], np.array([8.0]))
    assert a.top_probability[0] == pytest.approx([1 / 3] * 3)
    assert b.best(0) == "east->west" and b.best_probability[0] == pytest.approx(9 / 12)
    with pytest.raises(ValueError, match="unknown routes"):
        RouteBelief(index, route_prior={"nowhere": 1.0})


def test_bench_belief_reports_percentiles(indexes: dict[str, RouteIndex]) -> None:
    out = bench_belief(5, 10, build_map("merge"), warmup=2, verbose=False)
    assert out.frames == 10 and out.p50_ms <= out.p90_ms <= out.max_ms and out.cpu


# ---- map matching and evaluation -------------------------------------------------------


@pytest.mark.parametrize("name", MAP_NAMES)
def test_map_matching_recovers_the_generated_assignment(
    name: str, generated: dict[str, Path], indexes: dict[str, RouteIndex]
) -> None:
    source = load_source(generated[name])
    index = indexes[name]
    entered = 0
    for track in source.recording.tracks:
        given = source.routes[track.key]
        m = match_track_detail(index, track.xy_m, track.yaw_rad)
        s, _ = index.paths[index.row_of[given]].project_trajectory(track.xy_m[:1])
        if s[0] < 10.0:  # entered the map during the file: one route fits
            assert (m.route_id, m.ambiguous) == (given, ()), (track.key, given, m)
            entered += 1
        else:  # already inside at the first frame: other entries' routes may fit alike
            assert m.route_id == given or given in m.ambiguous, (track.key, given, m)
    assert entered >= 0.5 * len(source.recording.tracks)


def test_map_matching_refuses_what_fits_no_route(indexes: dict[str, RouteIndex]) -> None:
    index = indexes["intersection"]
    line = np.stack([np.linspace(0.0, 50.0, 100), np.zeros(100)], axis=1)
    assert match_track(index, line, np.zeros(100)) is None  # far from the map
    xy, heading = _drive(index, np.array([1]), 5.0, 0.0, 1)
    still = np.repeat(xy[0], 30, axis=0)
    assert match_track_detail(index, still, np.repeat(heading[0], 30)).reason == "stationary"
    xy, heading = _drive(index, np.array([1]), 5.0, 8.0, 40, d_m=3.2)  # beside the lane
    assert match_track(build_map("intersection"), xy[:, 0], heading[:, 0]) is None
    xy, heading = _drive(index, np.array([1]), 5.0, 8.0, 40, d_m=0.3)
    before_the_fork = match_track_detail(index, xy[:, 0], heading[:, 0])
    entry = index.entry[1]
    fits = {before_the_fork.route_id, *before_the_fork.ambiguous}
    assert fits == {r for r, e in zip(index.route_ids, index.entry) if e == entry}
    # ... unlike a track that runs past the fork
    xy, heading = _drive(index, np.array([1]), 5.0, 8.0, 100, d_m=0.3)
    assert match_track(index, xy[:, 0], heading[:, 0]) == index.route_ids[1]


def test_branch_points_and_tie_credit(indexes: dict[str, RouteIndex]) -> None:
    cross = branch_points(indexes["intersection"])
    assert all(40.0 < b < 47.0 for b in cross.values() if b is not None)
    assert set(branch_points(indexes["merge"]).values()) == {None}
    top = np.array([[2, 0, 1, -1], [0, 1, 2, 3], [3, -1, -1, -1]])
    p = np.array([[0.25, 0.25, 0.25, np.nan], [0.5, 0.2, 0.2, 0.1], [1.0, np.nan, np.nan, np.nan]])
    top1, top3 = ranked_credit(top, p, np.array([1, 2, 0]))
    assert top1.tolist() == pytest.approx([1 / 3, 0.0, 0.0])
    assert top3.tolist() == pytest.approx([1.0, 1.0, 0.0])


def test_routes_evaluate_reports_accuracy_as_json(
    generated: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    track_file = generated["intersection"]
    companions = companion_files(track_file)
    assert companions is not None
    map_file = companions[0]
    assert main(["routes", "evaluate", "--map", str(map_file), "--tracks", str(track_file),
                 "--json"]) == 0  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    for key in ("map", "routes", "history_frames", "files", "after_history",
                "by_distance_to_branch_m", "by_distance_to_branch_m_seen_from_entry",
                "from_entry", "first_seen_mid_route",
                "unshared_routes", "identical_routes", "by_route", "branch_points_m",
                "no_candidate_share", "matching", "route_prior", "config"):  # fmt: skip
        assert key in report, key
    assert list(report["by_distance_to_branch_m"]) == [
        "<-30", "-30..-20", "-20..-10", "-10..0", "0..10", ">10"
    ]  # fmt: skip
    overall = report["after_history"]
    assert set(overall) == {
        "frames", "top1", "top3", "no_candidate", "mean_best_probability", "first_way", "in_ways"
    }  # fmt: skip
    assert overall["frames"] > 0 and 0.0 <= overall["top1"] <= overall["top3"] <= 1.0
    by_distance = report["by_distance_to_branch_m"]
    assert by_distance["0..10"]["top1"] >= 0.9
    # the ways: far before the fork every route runs one way over the reach;
    # just before it the published ways (the first and the modes) hold the
    # true route where top-1 cannot tell it
    assert by_distance["<-30"]["first_way"] >= 0.95
    before = by_distance["-10..0"]
    assert before["in_ways"] >= 0.95 and before["in_ways"] >= before["top1"] + 0.3
    assert all(0.0 <= t["first_way"] <= t["in_ways"] <= 1.0 for t in by_distance.values())
    assert report["files"][0]["truth"] == "assignment"
    assert report["no_candidate_share"] == 0.0
    # the human-readable table, and a map given by name
    assert main(["routes", "evaluate", "--map", "intersection", "--tracks", str(track_file)]) == 0
    table = capsys.readouterr().out
    assert "branch 0..10 m" in table and "in ways" in table


def test_routes_evaluate_without_an_assignment_uses_map_matching(
    generated: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lone = tmp_path / "recording.csv"  # no routes file beside it
    lone.write_bytes(generated["merge"].read_bytes())
    assert main(["routes", "evaluate", "--map", "merge", "--tracks", str(lone), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["files"][0]["truth"] == "matched"
    assert report["unshared_routes"]["top1"] >= 0.95


def test_routes_evaluate_rejects_a_missing_map(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["routes", "evaluate", "--map", "nowhere.json", "--tracks", "x.csv"]) == 2
    assert "not a built-in map" in capsys.readouterr().err


def _parting_s_m(index: RouteIndex, q: int, r: int, s0_m: float, tolerance_m: float) -> float:
    """Route q's arc length from s0 on at which route r's centreline first lies
    more than tolerance_m off it: q's points every 5 cm projected exactly onto r."""
    s = np.arange(s0_m, index.length_m[q], 0.05)
    xy, _ = index.bank.point_and_heading(np.full(len(s), q), s)
    _, d = index.paths[r].project(xy)
    apart = np.flatnonzero(np.abs(d) > tolerance_m)
    return float(s[apart[0]]) if len(apart) else float(index.length_m[q])


def test_the_together_table_parts_routes_where_their_centrelines_do(
    indexes: dict[str, RouteIndex],
) -> None:
    """Where two routes part, by the table, is where their centrelines part
    by WAY_TOLERANCE_M, by exact projection, to within a sample step; routes
    that merge run together from the merge on; two lanes never do."""
    index = indexes["intersection"]
    table = together_table(index)
    q, others = index.row_of["east->west"], ("east->north", "east->south", "north->west")
    for name in others[:2]:  # the same approach, then a turn
        r = index.row_of[name]
        parting = _parting_s_m(index, q, r, 0.0, WAY_TOLERANCE_M)
        assert 20.0 < parting < index.length_m[q] - 20.0
        until = np.arange(5.0, parting + 10.0, 0.25)
        runs = table.runs_with(
            np.full(len(until), q), np.full(len(until), r), np.zeros(len(until)), until
        )
        last = until[runs].max()
        assert abs(last - parting) <= table.step_m, (name, last, parting)
    # another entry: never along the first 40 m; the same exit after the junction
    r = index.row_of["north->west"]
    assert not table.runs_with(np.array([q]), np.array([r]), np.array([0.0]), np.array([40.0]))[0]
    joined = _parting_s_m(index, q, r, index.length_m[q] - 1.0, 0.0)  # (no parting: the end)
    far = index.length_m[q] - 15.0
    assert table.runs_with(np.array([q]), np.array([r]), np.array([far]), np.array([joined]))[0]
    assert table.runs_with(np.array([q]), np.array([q]), np.array([0.0]), np.array([500.0]))[0]
    merge = indexes["merge"]
    ramp, right = merge.row_of["ramp->east_right"], merge.row_of["west_right->east_right"]
    s_end = merge.length_m[ramp]
    merged = together_table(merge).runs_with(
        np.array([ramp, ramp]),
        np.array([right, right]),
        np.array([5.0, s_end - 60.0]),
        np.array([30.0, s_end]),
    )
    assert merged.tolist() == [False, True]
    lanes = RouteIndex(_two_lanes())
    assert (
        not together_table(lanes)
        .runs_with(
            np.array([0, 1]), np.array([1, 0]), np.array([0.0, 100.0]), np.array([10.0, 110.0])
        )
        .any()
    )
    assert len(together_table(lanes)) == 0
    with pytest.raises(ValueError, match="step_m"):
        RunTogether(lanes, step_m=0.0)


def test_ways_group_the_routes_that_run_together_over_the_reach(
    indexes: dict[str, RouteIndex],
) -> None:
    """An intersection's approach: far from the junction its three routes run
    one way over a car's 3 s (one way, p 1); within reach of the junction they
    are three ways of 1/3, the most probable route's first; past it, one."""
    index = indexes["intersection"]
    row = index.row_of["east->north"]
    belief = RouteBelief(index, BeliefConfig(top_k=8))
    seen = {}
    for k in range(130):
        s = 2.0 + 8.0 * DT_S * k
        xy, heading = index.bank.point_and_heading(np.array([row]), np.array([s]), 0.2)
        frame = belief.update([1], xy, heading, np.array([8.0]))
        seen[round(s)] = (frame, route_ways(frame, index, np.array([8.0]), 3))
    far_frame, far = seen[2]
    assert far_frame.candidates[0] == 3 and far.probability[0, 0] == pytest.approx(1.0)
    assert np.isnan(far.probability[0, 1:]).all() and far.member[0, :3].tolist() == [0, 0, 0]
    near_frame, near = seen[26]
    assert near.probability[0] == pytest.approx([1 / 3] * 3)
    assert near.route[0, 0] == near_frame.top_route[0, 0]
    assert sorted(near.member[0, :3].tolist()) == [0, 1, 2]
    assert {index.route_ids[r] for r in near.route[0]} == {
        "east->north",
        "east->west",
        "east->south",
    }
    _, past = seen[max(seen)]
    assert index.route_ids[past.route[0, 0]] == "east->north" and (past.route[0, 1:] < 0).all()
    with pytest.raises(ValueError, match="max_ways"):
        route_ways(far_frame, index, np.array([8.0]), 0)


def test_routes_prior_counts_the_routes_the_tracks_took(
    generated: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`routes prior` counts each track's assigned route (add-one), saves the
    counts with the map's routes, and `routes evaluate --prior` starts the
    belief from that file; a prior of another map is refused by name."""
    from collections import Counter

    from replay.maps import load_assignment, load_map
    from replay.routes.prior import RoutePrior

    track_file = generated["intersection"]
    companions = companion_files(track_file)
    assert companions is not None
    map_file, routes_file = companions[0], companions[1]
    assert routes_file is not None
    road_map = load_map(map_file)
    out = tmp_path / "prior.json"
    assert main(["routes", "prior", "--map", str(map_file), "--tracks", str(track_file),
                 "--out", str(out)]) == 0  # fmt: skip
    assert "tracks counted" in capsys.readouterr().out
    prior = RoutePrior.load(out)
    taken = Counter(load_assignment(routes_file).values())
    n, r = sum(taken.values()), len(road_map.routes)
    assert prior.tracks == n > 0 and set(prior.weights) == set(road_map.routes)
    for rid, p in prior.weights.items():
        assert p == pytest.approx((taken[rid] + 1) / (n + r), abs=1e-6)
    assert prior.mismatch(road_map) is None
    assert main(["routes", "evaluate", "--map", str(map_file), "--tracks", str(track_file),
                 "--prior", str(out), "--json"]) == 0  # fmt: skip
    report = json.loads(capsys.readouterr().out)["route_prior"]
    assert report["file"] == str(out) and report["tracks"] == n
    assert report["weights"] == {rid: round(p, 4) for rid, p in prior.weights.items()}
    assert main(["routes", "evaluate", "--map", "merge", "--tracks", str(generated["merge"]),
                 "--prior", str(out)]) == 2  # fmt: skip
    assert "is not for map merge" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: [], "not a route prior"),
        (lambda d: {**d, "version": 9}, "version 9"),
        (lambda d: {**d, "tracks": -1}, '"tracks"'),
        (lambda d: {**d, "routes": []}, '"routes" must be a non-empty list'),
        (lambda d: {**d, "routes": d["routes"] + d["routes"][:1]}, r"routes\[12\]: \"id\""),
        (
            lambda d: {**d, "routes": [{**d["routes"][0], "p": -0.1}] + d["routes"][1:]},
            r"routes\[0\] \(east->north\): \"p\"",
        ),  # fmt: skip
        (
            lambda d: {**d, "routes": [{**d["routes"][0], "lanelets": "x"}] + d["routes"][1:]},
            r"routes\[0\] \(east->north\): \"lanelets\"",
        ),  # fmt: skip
        (lambda d: {**d, "routes": d["routes"][1:]}, "sum to"),
    ],
)
def test_a_bad_route_prior_file_is_refused_naming_the_field(
    tmp_path: Path,
    edit,  # noqa: ANN001
    message: str,
) -> None:
    from replay.routes.prior import PriorFileError, RoutePrior, route_signature

    road_map = build_map("intersection")
    n = len(road_map.routes)
    good = RoutePrior("intersection", dict.fromkeys(road_map.routes, 1 / n),
                      route_signature(road_map), 0, 1.0)  # fmt: skip
    path = tmp_path / "prior.json"
    good.save(path)
    assert RoutePrior.load(path).weights == pytest.approx(good.weights)
    path.write_text(json.dumps(edit(good.to_json())))
    with pytest.raises(PriorFileError, match=message) as raised:
        RoutePrior.load(path)
    assert str(path) in str(raised.value)
    path.write_text("{")
    with pytest.raises(PriorFileError, match="not JSON"):
        RoutePrior.load(path)


def test_a_route_prior_applies_only_to_the_routes_it_was_counted_for() -> None:
    from dataclasses import replace

    from replay.routes.prior import RoutePrior, prior_for, route_signature

    road_map = build_map("intersection")
    n = len(road_map.routes)
    prior = RoutePrior("intersection", dict.fromkeys(road_map.routes, 1 / n),
                       route_signature(road_map), 0, 1.0)  # fmt: skip
    assert prior_for(road_map, [prior]) is prior
    assert "not in the prior" in (prior.mismatch(build_map("roundabout")) or "")
    rid = next(iter(road_map.routes))
    moved = {**prior.lanelets, rid: (*prior.lanelets[rid], 99999)}
    assert "other lanelets" in (replace(prior, lanelets=moved).mismatch(road_map) or "")
    assert prior_for(road_map, [replace(prior, lanelets=moved)]) is None


def test_routes_prior_refuses_files_that_follow_none_of_the_maps_routes(
    generated: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "prior.json"
    assert main(["routes", "prior", "--map", "intersection", "--tracks", str(generated["merge"]),
                 "--out", str(out)]) == 2  # fmt: skip
    assert "follows a route of map intersection" in capsys.readouterr().err
    assert not out.exists()


def test_routes_evaluate_warns_when_the_tracks_follow_none_of_the_maps_routes(
    generated: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["routes", "evaluate", "--map", "merge", "--tracks",
                 str(generated["intersection"]), "--json"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert "vehicle tracks follow a route of merge: is it a recording of this map?" in err
    assert main(["routes", "evaluate", "--map", "merge", "--tracks", str(generated["merge"]),
                 "--json"]) == 0  # fmt: skip
    assert "warning" not in capsys.readouterr().err
