"""The scenario generator: maps, route relations, driver behaviour, invariants of the
written files, determinism and the command line."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from replay.interaction import read_recording
from replay.maps import RoadMap, Route, load_assignment, load_map, save_map
from replay.realism import motion_quantiles
from replay.samples import count_windows
from replay.synth import checks
from replay.synth.dataset import PRESETS, RunFiles, generate
from replay.synth.drivers import DriverConfig
from replay.synth.maps_builtin import MAP_NAMES, ORIGIN_M, build_map
from replay.synth.network import RouteNetwork
from replay.synth.scenario import ScenarioConfig, TrafficConfig
from replay.synth.simulate import FREE, SimulationResult, Simulator, simulate
from replay.types import AgentKey, AgentType, Recording, Track, TrackFormat
from service.cli import main

# ---- maps -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def maps() -> dict[str, RoadMap]:
    return {name: build_map(name) for name in MAP_NAMES}


@pytest.fixture(scope="module")
def networks(maps: dict[str, RoadMap]) -> dict[str, RouteNetwork]:
    return {name: RouteNetwork.build(m) for name, m in maps.items()}


def _max_curvature(route: Route) -> float:
    seg = np.diff(route.xy_m, axis=0)
    heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    return float(np.max(np.abs(np.diff(heading)) / np.hypot(*seg[1:].T)))


def test_roundabout_has_every_entry_exit_pair_and_gives_way_at_entries(
    maps: dict[str, RoadMap],
) -> None:
    m = maps["roundabout"]
    entries = {r.entry for r in m.routes.values()}
    assert len(entries) == 4
    assert {(r.entry, r.exit) for r in m.routes.values()} == {
        (a, b) for a in entries for b in entries
    }
    for r in m.routes.values():
        assert len(r.yield_s_m) == 1 and not r.stop_s_m
        centre = np.hypot(*(r.xy_m - ORIGIN_M).T) < 25.0
        on_circle, on_arm = r.speed_limit_mps[centre], r.speed_limit_mps[[0, -1]]
        assert on_circle.max() < on_arm.min()
        assert 7.0 <= on_circle.min() <= 9.0 and 11.0 <= on_arm.min() <= 14.0


def test_intersection_turns_left_straight_right_from_every_arm_and_stops(
    maps: dict[str, RoadMap], networks: dict[str, RouteNetwork]
) -> None:
    m, net = maps["intersection"], networks["intersection"]
    for entry in {r.entry for r in m.routes.values()}:
        mine = [r for r in m.routes.values() if r.entry == entry]
        turns = []
        for r in mine:
            seg = np.diff(r.xy_m, axis=0)
            heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
            turns.append(round(np.rad2deg(heading[-1] - heading[0])))
        assert sorted(turns) == [-90, 0, 90], entry
    for i, rid in enumerate(net.route_ids):
        (stop,) = m.routes[rid].stop_s_m
        starts = [z.start_s_m for j in range(net.n_routes) for z in net.zones(i, j)]
        assert starts and stop < min(starts), rid  # the stop line is before every conflict


def test_merge_ramp_joins_the_right_lane_and_gives_way(
    maps: dict[str, RoadMap], networks: dict[str, RouteNetwork]
) -> None:
    m, net = maps["merge"], networks["merge"]
    ramp, right = m.routes["ramp->east_right"], m.routes["west_right->east_right"]
    assert np.allclose(ramp.xy_m[-1], right.xy_m[-1])
    assert {r.route_id for r in m.routes.values()} == {
        "west_left->east_left", "west_right->east_right", "ramp->east_right"
    }  # fmt: skip
    i, j, left = (
        net.index(ramp.route_id),
        net.index(right.route_id),
        net.index("west_left->east_left"),
    )
    (zone,) = net.zones(i, j)
    assert zone.merge_s_m is not None and ramp.yield_s_m[0] <= zone.start_s_m
    assert net.yields[i, j, 0] and not net.yields[j, i, 0]
    assert not net.zones(i, left) and not net.zones(j, left)  # lanes side by side never meet


@pytest.mark.parametrize("name", MAP_NAMES)
def test_map_is_smooth_plausibly_placed_and_round_trips(
    name: str, maps: dict[str, RoadMap], tmp_path: Path
) -> None:
    m = maps[name]
    for r in m.routes.values():
        assert _max_curvature(r) < 1 / 6.0, r.route_id  # smooth, no kinks
        assert np.all((r.xy_m > 800) & (r.xy_m < 1200))
        assert r.speed_limit_mps.shape == (len(r.xy_m),)
    save_map(m, tmp_path / "map.json")
    back = load_map(tmp_path / "map.json")
    assert back.to_json() == m.to_json()
    assert set(back.routes) == set(m.routes)


def test_roundabout_entries_give_way_to_the_circle(networks: dict[str, RouteNetwork]) -> None:
    net = networks["roundabout"]
    i, j = net.index("east->north"), net.index("south->west")  # south->west passes east
    (zone,) = net.zones(i, j)
    assert zone.merge_s_m is not None  # the entry merges into the circle
    assert net.yields[i, j, 0] and not net.yields[j, i, net.partner[i, j, 0]]
    k = net.index("east->west")
    assert not net.zones(i, k)  # same entry lane: following, not a conflict


# ---- behaviour --------------------------------------------------------------------


def _straight_map(length_m: float = 2000.0, limit_mps: float = 15.0) -> RoadMap:
    n = int(length_m / 0.5) + 1
    xy = np.stack([np.linspace(0.0, length_m, n), np.zeros(n)], 1) + 1000.0
    return RoadMap("straight", (), {"a->b": Route("a->b", "a", "b", xy, np.full(n, limit_mps))})


def _scripted(name: str, road_map: RoadMap | None = None) -> Simulator:
    """A simulator with no random arrivals: vehicles come from `place` only."""
    return Simulator(ScenarioConfig(name, 1.0, 0, traffic=TrafficConfig({}, {})), road_map)


def test_idm_follower_settles_at_its_desired_gap_behind_a_steady_leader() -> None:
    sim = _scripted("straight", _straight_map())
    leader = sim.place("a->b", 80.0, 10.0, speed_factor=10.0 / 15.0)
    follower = sim.place("a->b", 20.0, 6.0, speed_factor=1.0)
    for _ in range(1200):
        sim.step()
    lead, fol = sim.vehicle(leader), sim.vehicle(follower)
    assert lead is not None and fol is not None
    d = sim.typical_driver()
    v, v0 = 10.0, 15.0
    expected = (d["min_gap"] + v * d["headway"]) / np.sqrt(1 - (v / v0) ** 4)  # IDM equilibrium
    gap = lead["s_m"] - fol["s_m"] - d["length"]
    assert fol["speed_mps"] == pytest.approx(v, abs=0.01)
    assert gap == pytest.approx(expected, rel=0.01)


def test_a_vehicle_stops_fully_at_the_stop_line_dwells_then_goes() -> None:
    sim = _scripted("intersection")
    route = sim.road_map.routes["east->west"]
    (stop,) = route.stop_s_m
    vid = sim.place("east->west", 5.0, 10.0, dwell=1.5)
    half = sim.typical_driver()["length"] / 2
    standing = 0
    fronts, speeds = [], []
    while (state := sim.vehicle(vid)) is not None and len(speeds) < 600:
        fronts.append(state["s_m"] + half)
        speeds.append(state["speed_mps"])
        standing += state["speed_mps"] == 0.0
        sim.step()
    fronts, speeds = np.array(fronts), np.array(speeds)
    at_line = np.abs(fronts - stop) < 1.0
    assert speeds[at_line].min() == 0.0
    assert standing >= 15  # 1.5 s of dwell at 10 Hz
    assert fronts[speeds == 0.0].max() <= stop + 0.3
    assert sim.vehicle(vid) is None  # it left


def test_all_way_stop_is_first_come_first_served() -> None:
    sim = _scripted("intersection")
    first = sim.place("east->west", 30.0, 8.0, dwell=0.5)
    second = sim.place("north->south", 20.0, 8.0, dwell=0.5)  # crossing, arrives later
    went: dict[int, int] = {}
    for k in range(900):
        for vid in (first, second):
            v = sim.vehicle(vid)
            if vid not in went and v is not None and v["state"] == FREE:
                went[vid] = k
        sim.step()
    assert went[first] < went[second]
    # and the second waited for the first to be clear of its path
    assert went[second] - went[first] > 20


def test_entering_vehicle_gives_way_to_circulating_traffic() -> None:
    sim = _scripted("roundabout")
    net = sim.net
    i, j = net.index("east->north"), net.index("south->west")
    (zone,) = net.zones(i, j)
    other = net.zones(j, i)[net.partner[i, j, 0]]
    yield_s = sim.road_map.routes["east->north"].yield_s_m[0]
    half = sim.typical_driver()["length"] / 2
    # the circulating car reaches the merge about when the entering one reaches the line
    entering = sim.place("east->north", yield_s - 20.0, 5.0)
    circulating = sim.place("south->west", other.merge_s_m - 25.0, 6.5)
    assert sim.vehicle(circulating)["state"] == FREE  # placed past its own entry
    passed: dict[int, int] = {}
    for k in range(600):
        for vid, merge in ((entering, zone.merge_s_m), (circulating, other.merge_s_m)):
            v = sim.vehicle(vid)
            if vid not in passed and v is not None and v["s_m"] + half >= merge:
                passed[vid] = k
        sim.step()
    assert passed[circulating] < passed[entering]


def test_drivers_slow_for_curves() -> None:
    sim = _scripted("roundabout")
    vid = sim.place("east->west", 3.0, 10.0, crit_gap=1.0)
    limit = sim.typical_driver()["lateral"]
    route = sim.road_map.routes["east->west"]
    path = route.reference_path()
    worst = 0.0
    speeds = []
    while (v := sim.vehicle(vid)) is not None:
        kappa = abs(float(path.curvature_per_m(v["s_m"])))
        worst = max(worst, v["speed_mps"] ** 2 * kappa)
        speeds.append(v["speed_mps"])
        sim.step()
    assert worst <= 1.15 * limit  # lateral acceleration v^2 kappa stays near the limit
    assert max(speeds) > 8.0  # while it drives faster on the arms


# ---- generated files: invariants, realism, determinism ----------------------------

SEEDS = (0, 1)


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, int], Path]:
    out = tmp_path_factory.mktemp("synth")
    runs = {}
    for name in MAP_NAMES:
        for seed in SEEDS:
            generate(ScenarioConfig(name, 2.5, seed), out)
            runs[(name, seed)] = out
    return runs


@pytest.mark.parametrize("name", MAP_NAMES)
@pytest.mark.parametrize("seed", SEEDS)
def test_written_recordings_keep_every_invariant(
    name: str, seed: int, generated: dict[tuple[str, int], Path]
) -> None:
    files = RunFiles.of(generated[(name, seed)], name, seed)
    recording = read_recording(files.tracks)
    road_map = load_map(files.road_map)
    assignment = load_assignment(files.routes, road_map)
    report = checks.check_recording(recording, road_map, assignment)
    assert report.overlaps == []
    assert report.too_fast == [] and report.max_speed_ratio < checks.SPEED_LIMIT_FACTOR
    assert report.too_hard == [] and report.max_abs_accel_mps2 <= checks.MAX_ACCEL_MPS2
    assert report.inconsistent == []
    assert report.no_stop == []
    assert report.not_through == []
    assert set(assignment) == {t.key.track_id for t in recording.tracks}
    types = {t.agent_type for t in recording.tracks}
    assert types <= {AgentType.CAR, AgentType.TRUCK}
    frames = np.concatenate([t.frame_ids for t in recording.tracks])
    assert frames.min() >= 1 and np.all(np.diff(recording.tracks[0].frame_ids) == 1)
    if name == "intersection":
        stopping = [
            t for t in recording.tracks if road_map.routes[assignment[t.key.track_id]].stop_s_m
        ]
        assert len(stopping) == len(recording.tracks)


def test_the_files_are_in_the_interaction_vehicle_format(
    generated: dict[tuple[str, int], Path],
) -> None:
    files = RunFiles.of(generated[("roundabout", 0)], "roundabout", 0)
    assert files.tracks.name == "vehicle_tracks_000.csv" and files.routes.name == "routes_000.csv"
    lines = files.tracks.read_text().splitlines()
    assert lines[0] == "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
    fields = lines[1].split(",")
    assert fields[2] == str(100 * int(fields[1])) and fields[3] in ("car", "truck")
    assert all(len(v.split(".")[1]) == 3 for v in fields[4:9])


def test_trucks_are_long_and_a_few(generated: dict[tuple[str, int], Path]) -> None:
    tracks = []
    for (name, seed), out in generated.items():
        tracks += read_recording(RunFiles.of(out, name, seed).tracks).tracks
    trucks = [t for t in tracks if t.agent_type is AgentType.TRUCK]
    assert 0 < len(trucks) < 0.15 * len(tracks)
    assert all(8.0 <= t.length_m <= 12.0 for t in trucks)
    assert all(t.length_m < 6.0 for t in tracks if t.agent_type is AgentType.CAR)


@pytest.mark.parametrize("name", ["roundabout"])
def test_motion_statistics_are_near_real_recordings(
    name: str, generated: dict[tuple[str, int], Path]
) -> None:
    tracks = []
    for seed in SEEDS:
        tracks += read_recording(RunFiles.of(generated[(name, seed)], name, seed).tracks).tracks
    q = motion_quantiles(tracks)
    assert q["speed_mps"]["p5"] < 0.5  # somebody is always waiting
    assert 4.5 <= q["speed_mps"]["p50"] <= 6.5
    assert 7.8 <= q["speed_mps"]["p95"] <= 10.0
    assert -1.6 <= q["accel_mps2"]["p5"] <= -0.8 and 0.8 <= q["accel_mps2"]["p95"] <= 1.6
    assert -1.8 <= q["jerk_mps3"]["p5"] <= -0.9 and 0.9 <= q["jerk_mps3"]["p95"] <= 1.8
    assert q["jerk_mps3"]["p75"] >= 0.3  # drivers are not jerk-free
    assert 0.25 <= q["yaw_rate_radps"]["p95"] <= 0.5 and q["yaw_rate_radps"]["p5"] <= -0.1


def test_same_arguments_same_bytes_other_seed_other_bytes(tmp_path: Path) -> None:
    config = ScenarioConfig("intersection", 1.0, 5)
    a, b = generate(config, tmp_path / "a"), generate(config, tmp_path / "b")
    for name in ("tracks", "road_map", "routes"):
        assert getattr(a.files, name).read_bytes() == getattr(b.files, name).read_bytes()
    c = generate(dataclasses.replace(config, seed=6), tmp_path / "c")
    assert c.files.tracks.read_bytes() != a.files.tracks.read_bytes()


def test_the_simulation_drains_and_an_unresolvable_jam_is_reported() -> None:
    result = simulate(ScenarioConfig("roundabout", 1.0, 3))
    assert isinstance(result, SimulationResult)
    assert result.arrivals >= len(result.recording.tracks) > 0
    # a vehicle that can never leave: parked at the end of a one-route map
    sim = Simulator(
        ScenarioConfig("straight", 0.1, 0, warmup_s=0, drain_limit_s=5.0,
                       traffic=TrafficConfig({}, {})),
        _straight_map(),
    )  # fmt: skip
    sim.place("a->b", 100.0, 0.0, speed_factor=1e-3)
    with pytest.raises(RuntimeError, match="deadlock"):
        sim.run()


# ---- the checker itself -------------------------------------------------------------


def _track(tid: int, xy: np.ndarray, heading: float, length: float = 4.5) -> Track:
    n = len(xy)
    frames = np.arange(1, n + 1)
    vel = np.gradient(xy, 0.1, axis=0)
    return Track(AgentKey(None, tid), AgentType.CAR, frames, 100 * frames, xy, vel,
                 np.full(n, heading), length, 1.8)  # fmt: skip


def test_the_overlap_check_finds_touching_boxes_and_passes_separate_ones() -> None:
    base = np.array([[1000.0, 1000.0]] * 3)
    crossing = Recording("t", TrackFormat.VEHICLE, (
        _track(1, base, 0.0), _track(2, base + [2.0, 1.0], np.pi / 2),
    ))  # fmt: skip
    assert checks.find_overlaps(crossing) != []
    apart = Recording("t", TrackFormat.VEHICLE, (
        _track(1, base, 0.0), _track(2, base + [0.0, 2.0], 0.0),
    ))  # fmt: skip
    assert checks.find_overlaps(apart) == []


def test_the_checker_catches_speeding_and_harsh_braking() -> None:
    road = _straight_map(limit_mps=10.0)
    t = np.arange(60) * 0.1
    fast = np.stack([1000 + 20.0 + 13.0 * t, np.full(60, 1000.0)], 1)  # 13 m/s in a 10 zone
    report = checks.check_recording(
        Recording("t", TrackFormat.VEHICLE, (_track(1, fast, 0.0),)), road, {1: "a->b"}
    )
    assert report.too_fast and not report.ok
    x = 1000 + 20.0 + np.cumsum(np.r_[np.full(30, 1.0), np.full(30, 0.4)])  # 10 -> 4 m/s at once
    harsh = np.stack([x, np.full(60, 1000.0)], 1)
    report = checks.check_recording(
        Recording("t", TrackFormat.VEHICLE, (_track(1, harsh, 0.0),)), road, {1: "a->b"}
    )
    assert report.too_hard


# ---- configuration and presets --------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"minutes": 0.0}, "minutes"), ({"seed": -1}, "seed"), ({"density": 0.0}, "density"),
     ({"map_name": "nowhere"}, "map_name")],
    ids=["minutes", "seed", "density", "map"],
)  # fmt: skip
def test_scenario_config_names_the_bad_value(kwargs: dict, field: str) -> None:
    args = {"map_name": "roundabout", "minutes": 1.0, "seed": 0} | kwargs
    with pytest.raises(ValueError, match=field):
        ScenarioConfig(**args)


def test_driver_config_names_the_bad_value() -> None:
    with pytest.raises(ValueError, match="headway_s"):
        DriverConfig(headway_s=(1.0, 0.3, 1.5, 2.0))
    with pytest.raises(ValueError, match="truck_share"):
        DriverConfig(truck_share=1.5)


def test_the_experiment_preset_covers_every_map_with_enough_samples(
    generated: dict[tuple[str, int], Path],
) -> None:
    """Samples per simulated minute, measured on the short runs above, times the
    preset's minutes: at least 40 000 windows (count_windows, stride 5) over the
    three maps, and a few thousand in each map (experiment II tests on each)."""
    preset = PRESETS["experiments"]
    assert {c.map_name for c in preset} == set(MAP_NAMES)
    assert len({(c.map_name, c.seed) for c in preset}) == len(preset)
    estimate = {}
    for name in MAP_NAMES:
        rate = np.mean([
            count_windows(read_recording(RunFiles.of(generated[(name, s)], name, s).tracks)) / 2.5
            for s in SEEDS
        ])  # fmt: skip
        estimate[name] = rate * sum(c.minutes for c in preset if c.map_name == name)
    assert sum(estimate.values()) >= 1.3 * 40_000, estimate
    assert min(estimate.values()) >= 4_000, estimate
    assert estimate["roundabout"] >= 30_000, estimate  # experiment I trains on a quarter of it


# ---- command line -----------------------------------------------------------------------


def test_cli_writes_the_three_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["synth", "--map", "merge", "--minutes", "0.5", "--seed", "7", "--out", str(tmp_path)]
    )
    assert code == 0
    files = RunFiles.of(tmp_path, "merge", 7)
    assert files.tracks.name == "vehicle_tracks_007.csv"
    recording = read_recording(files.tracks)
    assignment = load_assignment(files.routes, load_map(files.road_map))
    assert set(assignment) == {t.key.track_id for t in recording.tracks}
    assert "samples" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--map", "volcano"], "roundabout, intersection, merge"),
        (["--map", "merge", "--minutes", "0"], "--minutes"),
        (["--map", "merge", "--minutes", "-3"], "--minutes"),
        (["--map", "merge", "--seed", "-1"], "--seed"),
        (["--map", "merge", "--density", "0"], "--density"),
        (["--preset", "huge"], "quick, experiments"),
        ([], "--map"),
    ],
    ids=["map", "zero-minutes", "negative-minutes", "seed", "density", "preset", "nothing"],
)
def test_cli_rejects_bad_arguments(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["synth", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err
    assert not any(tmp_path.iterdir())


def test_cli_rejects_an_unwritable_out_dir(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    for out in (blocker, blocker / "below"):
        assert main(["synth", "--map", "merge", "--minutes", "0.5", "--out", str(out)]) == 2
        assert "--out" in capsys.readouterr().err


def test_cli_map_names_are_the_built_in_ones() -> None:
    from service.commands import synth

    assert synth.MAP_NAMES == MAP_NAMES
    assert synth.PRESET_NAMES == tuple(PRESETS)


def test_bench_synth_reports_simulated_over_wall_time(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "synth", "--minutes", "0.3", "--density", "1.0"]) == 0
    out = capsys.readouterr().out
    ratio = float(out.split("simulated / wall =")[1].split("x")[0])
    assert ratio > 1.0
