"""The replay publisher over real Zenoh sessions on loopback (multicast scouting
off, a fresh port and key prefix per test), its scenes, and `hybrid-predict replay`."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from replay.interaction import write_recording
from replay.maps import RoadMap, Route
from replay.sources import load_source
from replay.stream.publisher import ReplayPublisher
from replay.stream.scene import ReplayScene, scene_from_source, synthetic_scene, wire_ids
from replay.stream.wire import decode_map, decode_obs, decode_truth, encode_map, keys
from replay.types import AgentKey, AgentType, Recording, Track, TrackFormat, scene_frames
from service.cli import main
from service.zenoh_session import free_port, loopback_config

TIMEOUT_S = 10.0
ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------- helpers


def line_track(track_id: int, frames: np.ndarray, y: float, case: int | None = None) -> Track:
    frames = np.asarray(frames, dtype=np.int64)
    n = len(frames)
    return Track(
        key=AgentKey(case, track_id),
        agent_type=AgentType.CAR,
        frame_ids=frames,
        timestamp_ms=frames * 100,
        xy_m=np.stack([frames * 1.0, np.full(n, y)], axis=1),
        velocity_mps=np.tile([10.0, 0.0], (n, 1)),
        heading_rad=np.zeros(n),
        length_m=4.5,
        width_m=1.8,
    )


def lines_scene(name: str = "lines") -> ReplayScene:
    """Three cars on straight lines; frames 1-50 with a gap at 21-25 (nobody there)."""
    route = Route(
        "r0", "west", "east", np.array([[-10.0, 0.0], [200.0, 0.0]]), np.array([15.0, 15.0])
    )
    tracks = [
        line_track(1, np.arange(1, 21), 0.0),
        line_track(2, np.r_[5:21, 26:51], 3.5),
        line_track(7, np.arange(30, 51), -3.5),
    ]
    # routes published (a comparison run's oracle): the loop test checks they survive a pass
    road_map = RoadMap("lines", (), {"r0": route})
    return ReplayScene(name, road_map, tracks, [1, 2, 7], ["r0"] * 3, publish_routes=True)


class Collector:
    """A subscriber that decodes what it receives into a queue."""

    def __init__(self, session: zenoh.Session, key: str, decode: Callable[[bytes], Any]) -> None:
        self.queue: queue.Queue[Any] = queue.Queue()
        self.subscriber = session.declare_subscriber(
            key, lambda sample: self.queue.put(decode(sample.payload.to_bytes()))
        )

    def take(self, n: int, timeout_s: float = TIMEOUT_S) -> list[Any]:
        return [self.queue.get(timeout=timeout_s) for _ in range(n)]

    def rest(self) -> list[Any]:
        out = []
        while not self.queue.empty():
            out.append(self.queue.get_nowait())
        return out


@pytest.fixture
def net() -> Iterator[tuple[zenoh.Session, zenoh.Session, str, int]]:
    """(subscriber session, publisher session, key prefix, port)."""
    port = free_port()
    listener = zenoh.open(loopback_config(port, listen=True))
    connector = zenoh.open(loopback_config(port, listen=False))
    try:
        yield listener, connector, f"t{port}", port
    finally:
        connector.close()
        listener.close()


@pytest.fixture(scope="module")
def merge_scene() -> ReplayScene:
    return synthetic_scene("merge", minutes=0.2, seed=1, warmup_s=20.0)


def run_in_thread(publisher: ReplayPublisher, stop: threading.Event) -> threading.Thread:
    thread = threading.Thread(target=publisher.run, args=(stop, TIMEOUT_S), daemon=True)
    thread.start()
    return thread


# ------------------------------------------------------------- over Zenoh


def test_every_frame_arrives_in_order_and_matches_the_recording(net, merge_scene) -> None:
    sub, pub, prefix, _ = net
    obs = Collector(sub, keys(prefix, merge_scene.name).obs, decode_obs)
    stats = ReplayPublisher(pub, merge_scene, prefix=prefix, speed=0).run(None, TIMEOUT_S)
    expected = scene_frames(merge_scene.tracks)
    got = obs.take(len(expected))
    assert stats.frames_sent == len(expected) and obs.rest() == []
    assert stats.heard_at_start and stats.heard_at_end and "heard" not in stats.summary()
    assert [o.frame for o in got] == [f.frame_id for f in expected]
    assert all(a.t_send_ns <= b.t_send_ns for a, b in zip(got, got[1:]))
    for o, f in zip(got, expected):
        assert o.scene == merge_scene.name and o.t_data_ms == f.timestamp_ms
        assert o.ids == tuple(k.track_id for k in f.keys)
        assert o.agent_types == f.agent_types
        assert o.routes == (None,) * len(f.keys)  # the service infers them
        np.testing.assert_allclose(o.xy_m, f.xy_m, atol=1e-3)
        np.testing.assert_allclose(o.velocity_mps, f.velocity_mps, atol=1e-4)
        np.testing.assert_allclose(o.yaw_rad, f.heading_rad, atol=1e-5)
        np.testing.assert_allclose(o.length_m, f.length_m, atol=1e-5)


def test_a_replay_nobody_hears_says_so(net, merge_scene) -> None:
    _, pub, _, _ = net
    stats = ReplayPublisher(pub, merge_scene, prefix="nobody", speed=0).run(None, 0.0)
    assert stats.frames_sent > 0 and stats.heard_at_start is False
    assert stats.heard_at_end is False and "NO SUBSCRIBER heard it" in stats.summary()


def test_map_is_published_and_answered_and_the_publisher_is_alive(net) -> None:
    sub, pub, prefix, _ = net
    scene = lines_scene()
    k = keys(prefix, scene.name)
    published = Collector(sub, k.map, decode_map)
    obs = Collector(sub, k.obs, decode_obs)
    stop = threading.Event()
    thread = run_in_thread(ReplayPublisher(pub, scene, prefix=prefix, speed=1, loop=True), stop)
    try:
        obs.take(1)
        assert published.take(1)[0].road_map.routes.keys() == {"r0"}
        replies = list(sub.get(k.map, timeout=TIMEOUT_S))
        assert len(replies) == 1 and replies[0].ok is not None
        payload = replies[0].ok.payload.to_bytes()
        road_map = RoadMap.from_json(msgpack.unpackb(payload)["map"])
        np.testing.assert_allclose(road_map.routes["r0"].xy_m, scene.road_map.routes["r0"].xy_m)
        assert decode_map(payload).scene == scene.name
        alive = list(sub.liveliness().get(k.alive, timeout=TIMEOUT_S))
        assert [str(r.ok.key_expr) for r in alive if r.ok is not None] == [k.alive]
    finally:
        stop.set()
        thread.join(TIMEOUT_S)
    assert not thread.is_alive()


def test_truth_agrees_with_the_recording(net, merge_scene) -> None:
    sub, pub, prefix, _ = net
    truth = Collector(sub, keys(prefix, merge_scene.name).truth, decode_truth)
    stats = ReplayPublisher(pub, merge_scene, prefix=prefix, speed=0, truth=True).run(
        None, TIMEOUT_S
    )
    assert stats.truth_sent == len(merge_scene)
    rows = {t.key.track_id: dict(zip(t.frame_ids.tolist(), t.xy_m)) for t in merge_scene.tracks}
    messages = truth.take(len(merge_scene))
    for message in messages:
        want_valid = np.zeros((len(message), 30), bool)
        want_xy = np.zeros((len(message), 30, 2))
        for i, agent in enumerate(message.ids):
            for k in range(30):
                xy = rows[agent].get(message.frame + k + 1)
                if xy is not None:
                    want_valid[i, k], want_xy[i, k] = True, xy
        np.testing.assert_array_equal(message.future_valid, want_valid)
        np.testing.assert_allclose(message.future_xy_m, want_xy, atol=1e-3)
    valid = np.concatenate([m.future_valid for m in messages])
    assert valid.any() and not valid.all()


def test_frames_follow_the_absolute_schedule(net) -> None:
    sub, pub, prefix, _ = net
    scene = lines_scene()
    obs = Collector(sub, keys(prefix, scene.name).obs, decode_obs)
    stats = ReplayPublisher(pub, scene, prefix=prefix, speed=10).run(None, TIMEOUT_S)
    got = obs.take(len(scene))
    assert stats.period_ns == 10_000_000
    errors_ms = np.array(
        [(o.t_send_ns - stats.t0_ns - (o.frame - 1) * stats.period_ns) / 1e6 for o in got]
    )
    # every frame, on time: the gap's (nobody there) as empty observations
    assert [o.frame for o in got] == list(range(1, 51))
    assert [len(o.ids) for o in got[20:25]] == [0] * 5 and all(len(o.ids) for o in got[25:])
    assert errors_ms.min() > -2.0, errors_ms  # never early
    assert np.median(errors_ms) < 5.0, errors_ms  # on time, typically
    assert errors_ms[-10:].mean() < 15.0, errors_ms  # no drift accumulates
    assert stats.max_lateness_ms < 1000 and 0.4 < stats.duration_s < 5.0


def test_a_late_frame_goes_out_at_once_and_the_schedule_holds(net, monkeypatch) -> None:
    sub, pub, prefix, _ = net
    scene = lines_scene()
    obs = Collector(sub, keys(prefix, scene.name).obs, decode_obs)
    publisher = ReplayPublisher(pub, scene, prefix=prefix, speed=10)
    prepare = publisher._frames.obs

    def slow_at_frame_5(loop: int, index: int):  # frame 5 takes 6 periods to prepare
        if index == 4:
            time.sleep(0.06)
        return prepare(loop, index)

    monkeypatch.setattr(publisher._frames, "obs", slow_at_frame_5)
    stats = publisher.run(None, TIMEOUT_S)
    got = obs.take(len(scene))
    late = [(o.t_send_ns - stats.t0_ns - (o.frame - 1) * stats.period_ns) / 1e6 for o in got]
    assert late[4] > 40 and stats.max_lateness_ms > 40 and stats.late_frames >= 1
    # frames 6-10 were due while frame 5 was prepared: sent at once, back to back
    assert all(b.t_send_ns >= a.t_send_ns for a, b in zip(got, got[1:]))
    assert np.median(late[15:]) < 5.0, late  # then on the original schedule again


def test_loops_keep_frames_increasing_and_ids_fresh(net) -> None:
    sub, pub, prefix, _ = net
    scene = lines_scene()
    obs = Collector(sub, keys(prefix, scene.name).obs, decode_obs)
    stop = threading.Event()
    thread = run_in_thread(ReplayPublisher(pub, scene, prefix=prefix, speed=0, loop=True), stop)
    try:
        got = obs.take(2 * len(scene) + 5)
    finally:
        stop.set()
        thread.join(TIMEOUT_S)
    frames = [o.frame for o in got]
    assert all(b > a for a, b in zip(frames, frames[1:]))
    assert scene.span == 50 and scene.id_stride == 10
    second = [o for o in got if 51 <= o.frame <= 100]
    assert second[0].frame == 51 and {i for o in second for i in o.ids} == {11, 12, 17}
    assert {r for o in second for r in o.routes} == {"r0"}
    np.testing.assert_allclose(second[0].xy_m, got[0].xy_m)


def test_noise_is_gaussian_and_velocity_follows_the_noisy_positions(net) -> None:
    sub, pub, prefix, _ = net
    scene = lines_scene()
    obs = Collector(sub, keys(prefix, scene.name).obs, decode_obs)
    ReplayPublisher(pub, scene, prefix=prefix, speed=0, noise=(0.5, 0.1), noise_seed=3).run(
        None, TIMEOUT_S
    )
    got = [o for o in obs.take(len(scene)) if o.ids]  # the gap's frames are empty
    clean = scene_frames(scene.tracks)
    offsets = np.concatenate([o.xy_m - f.xy_m for o, f in zip(got, clean, strict=True)])
    assert abs(offsets.mean() - 0.5) < 0.03 and abs(offsets.std() - 0.1) < 0.02
    previous: dict[int, tuple[int, np.ndarray]] = {}
    for o in got:
        for i, agent in enumerate(o.ids):
            if agent in previous and previous[agent][0] == o.frame - 1:
                want = (o.xy_m[i] - previous[agent][1]) / 0.1
                np.testing.assert_allclose(o.velocity_mps[i], want, atol=2e-2)
            previous[agent] = (o.frame, o.xy_m[i])


# ----------------------------------------------------------------- scenes


def test_wire_ids() -> None:
    plain = [AgentKey(None, 3), AgentKey(None, 12)]
    assert wire_ids(plain) == [3, 12]
    cases = [AgentKey(1, 1), AgentKey(1, 2), AgentKey(4, 1), AgentKey(4, 12)]
    assert wire_ids(cases) == [101, 102, 401, 412]
    mixed = [AgentKey(None, 1, "P"), AgentKey(None, 1), AgentKey(None, 2)]
    assert wire_ids(mixed) == [3, 1, 2]  # ranks in key order: 1 < 2 < P1


def test_a_real_file_gets_one_route_per_track(merge_scene, tmp_path: Path) -> None:
    path = tmp_path / "DR_TEST_merge.csv"  # no map or routes beside it: a "real" file
    write_recording(Recording("x", TrackFormat.VEHICLE, merge_scene.tracks), path)
    source = load_source(path)
    scene = scene_from_source(source, "real")
    assert scene.routes == tuple(f"track-{t.key.track_id}" for t in scene.tracks)
    back = decode_map(encode_map(scene.map_frame())).road_map
    assert back.boundaries == () and set(back.routes) == set(scene.routes)
    for track, route_id in zip(scene.tracks, scene.routes):
        # the receiver's reference path of the route is the track's own, s origin included
        mine, own = back.routes[route_id].reference_path(), source.paths[track.key]
        s = np.linspace(-20.0, own.end_s_m - 40.0, 25)
        np.testing.assert_allclose(mine.point(s), own.point(s), atol=0.05)
        np.testing.assert_allclose(mine.speed_limit_mps[0], own.speed_limit_mps[0], rtol=1e-4)


def test_routes_go_on_the_wire_only_for_comparison_runs_or_as_a_labelled_oracle(
    merge_scene, tmp_path: Path
) -> None:
    # a generated scene names no route unless asked to (--oracle-routes)
    assert all(r is None for r in merge_scene.obs(0, 5).routes) and not merge_scene.publish_routes
    oracle = ReplayScene(
        "oracle",
        merge_scene.road_map,
        merge_scene.tracks,
        merge_scene.ids,
        merge_scene.routes,
        publish_routes=True,
    )
    obs = oracle.obs(0, 5)
    truth = dict(zip(oracle.ids.tolist(), oracle.routes))
    assert obs.routes == tuple(truth[i] for i in obs.ids) and None not in obs.routes
    # a file with no map: its only routes are the tracks' own, sent and labelled an oracle
    path = tmp_path / "DR_TEST_merge.csv"
    write_recording(Recording("x", TrackFormat.VEHICLE, merge_scene.tracks), path)
    scene = scene_from_source(load_source(path), "real")
    assert scene.oracle_routes_only and None not in scene.obs(0, 5).routes
    # with its map: the map's routes, the matched ones kept as the truth, none sent
    with_map = scene_from_source(load_source(path, road_map=merge_scene.road_map), "real")
    assert not with_map.oracle_routes_only and with_map.road_map is merge_scene.road_map
    assert all(r is None for r in with_map.obs(0, 5).routes)
    assert sum(a == b for a, b in zip(with_map.routes, merge_scene.routes)) >= 0.8 * len(
        merge_scene.routes
    )


def test_a_recording_off_its_given_map_is_warned_of(
    merge_scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """replay FILE --map: where most vehicle tracks follow none of the map's
    routes (another place's map, a wrong origin), replay says so; on its own
    map it does not."""
    from replay.lanelet.write import write_lanelet_map
    from replay.synth.maps_builtin import build_map
    from service.cli import build_parser
    from service.commands.replay import _scenes

    path = tmp_path / "vehicle_tracks_000.csv"
    write_recording(Recording("x", TrackFormat.VEHICLE, merge_scene.tracks), path)
    for name, road_map in (
        ("merge", merge_scene.road_map),
        ("roundabout", build_map("roundabout")),
    ):
        map_path = tmp_path / f"{name}.osm"
        write_lanelet_map(road_map, map_path)
        args = build_parser().parse_args(["replay", str(path), "--map", str(map_path)])
        _scenes(args)
        err = capsys.readouterr().err
        warned = [line for line in err.splitlines() if "warning" in line]
        if name == "merge":
            assert warned == []
        else:
            (line,) = warned
            assert f"{len(merge_scene.tracks)} of {len(merge_scene.tracks)} vehicle tracks" in line
            assert str(map_path) in line and "--origin" in line


def test_replay_scene_makes_one_recording_s_files_one_scene(merge_scene, tmp_path: Path) -> None:
    """replay V P --scene NAME: one scene holding both files' agents in the
    same frames; without --scene, a scene per file."""
    from service.cli import build_parser
    from service.commands.replay import _scenes

    cars = tmp_path / "vehicle_tracks_000.csv"
    write_recording(Recording("v", TrackFormat.VEHICLE, merge_scene.tracks), cars)
    walker = Track(
        AgentKey(None, 1, "P"),
        AgentType.PEDESTRIAN_BICYCLE,
        merge_scene.tracks[0].frame_ids,
        merge_scene.tracks[0].timestamp_ms,
        merge_scene.tracks[0].xy_m + [0.0, 6.0],
        merge_scene.tracks[0].velocity_mps * 0.1,
    )
    people = tmp_path / "pedestrian_tracks_000.csv"
    write_recording(Recording("p", TrackFormat.PEDESTRIAN, (walker,)), people)
    from replay.lanelet.write import write_lanelet_map

    write_lanelet_map(merge_scene.road_map, tmp_path / "m.osm")
    files = [str(cars), str(people), "--map", str(tmp_path / "m.osm")]
    (one,) = _scenes(build_parser().parse_args(["replay", *files, "--scene", "rec"]))
    frame = one.obs(0, int(walker.frame_ids[0]) - one.first_frame)
    assert one.name == "rec" and len(one.tracks) == len(merge_scene.tracks) + 1
    assert {t.is_vehicle for t in frame.agent_types} == {True, False}
    two = _scenes(build_parser().parse_args(["replay", *files]))
    assert [s.name for s in two] == ["vehicle_tracks_000", "pedestrian_tracks_000"]


def test_challenge_cases_play_one_after_another(tmp_path: Path) -> None:
    tracks = [
        line_track(1, np.arange(1, 41), 0.0, case=3),
        line_track(2, np.arange(11, 41), 3.0, case=3),
        line_track(1, np.arange(1, 41), 6.0, case=5),
    ]
    path = tmp_path / "challenge.csv"
    write_recording(Recording("c", TrackFormat.CHALLENGE_VEHICLE, tuple(tracks)), path)
    scene = scene_from_source(load_source(path), "challenge")
    assert list(scene.ids) == [31, 32, 51] and scene.span == 80
    frames = [scene.frame_id(0, i) for i in range(len(scene))]
    assert frames == list(range(1, 81))
    late = scene.obs(0, frames.index(41))
    assert late.ids == (51,) and late.t_data_ms == 4100
    np.testing.assert_allclose(late.xy_m, [[1.0, 6.0]])
    truth = scene.truth(0, frames.index(40))  # the last frame of case 3 sees no future
    assert truth.ids == (31, 32) and not truth.future_valid.any()


# -------------------------------------------------------------------- CLI


def test_replay_help_has_examples(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["replay", "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "hybrid-predict replay --synthetic" in text
    for option in ("--speed", "--loop", "--noise", "--truth", "--connect", "--zenoh-config"):
        assert option in text


@pytest.mark.parametrize(
    "argv, message",
    [
        (["replay"], "FILE... or --synthetic"),
        (["replay", "x.csv", "--synthetic", "merge"], "FILE... or --synthetic"),
        (["replay", "--synthetic", "moon"], "unknown map"),
        (["replay", "--synthetic", "merge", "--noise", "0.5"], "--noise"),
        (["replay", "--synthetic", "merge", "--speed", "-1"], "--speed"),
        (["replay", "--synthetic", "merge", "--scene", "a/b"], "--scene"),
        (["replay", "--synthetic", "merge", "--prefix", "hp/*"], "--prefix"),
        (["replay", "missing.csv"], "missing.csv"),
    ],
)
def test_replay_usage_errors(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_a_bad_zenoh_config_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "zenoh.json5"
    bad.write_text("{mode: ")
    assert (
        main(["replay", "--synthetic", "merge", "--minutes", "0.1", "--zenoh-config", str(bad)])
        == 2
    )
    assert "--zenoh-config" in capsys.readouterr().err
    assert main(["replay", "--synthetic", "merge", "--minutes", "0.1", "--connect", "nope"]) == 2
    assert "--connect nope" in capsys.readouterr().err


def _cli(port: int, prefix: str, tmp_path: Path, *extra: str) -> subprocess.Popen[str]:
    config = tmp_path / "zenoh.json5"
    config.write_text(
        "{mode: 'peer', scouting: {multicast: {enabled: false}}, listen: {endpoints: []}}"
    )
    entry = "import sys; from service.cli import main; sys.exit(main())"  # the console script
    argv = [sys.executable, "-c", entry, "replay", "--synthetic", "merge"]
    argv += ["--minutes", "0.1", "--prefix", prefix, "--zenoh-config", str(config)]
    argv += ["--connect", f"tcp/127.0.0.1:{port}", "--wait-subscriber", str(TIMEOUT_S), *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(argv, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)


def test_cli_replays_a_tiny_scene(net, tmp_path: Path) -> None:
    sub, _, prefix, port = net
    obs = Collector(sub, keys(prefix, "merge-0").obs, decode_obs)
    truth = Collector(sub, keys(prefix, "merge-0").truth, decode_truth)
    proc = _cli(port, prefix, tmp_path, "--speed", "0", "--truth")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = err.strip().splitlines()[-1]
    assert summary.startswith("replay merge-0: ") and " frames" in summary
    sent = int(summary.split(": ")[1].split(" frames")[0])
    got = obs.take(sent)
    assert sent > 10 and [o.frame for o in got] == sorted(o.frame for o in got)
    assert len(truth.take(sent)) == sent


def test_cli_stops_cleanly_on_sigterm(net, tmp_path: Path) -> None:
    sub, _, prefix, port = net
    obs = Collector(sub, keys(prefix, "merge-0").obs, decode_obs)
    proc = _cli(port, prefix, tmp_path, "--speed", "5", "--loop")
    try:
        obs.take(3, timeout_s=60)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped" in err.strip().splitlines()[-1]
