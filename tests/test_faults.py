"""The fault suite: the real service on real Zenoh sessions on loopback, with
one fault injected per test. One message must never stop the service, a
restarted publisher is served again, and maps are taken only from the stream
they belong to."""

from __future__ import annotations

import dataclasses
import queue
import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from replay.maps import Boundary, RoadMap
from replay.stream.publisher import ReplayPublisher
from replay.stream.scene import ReplayScene, synthetic_scene
from replay.stream.wire import MapFrame, decode_pred, encode_map, encode_obs, keys
from service.daemon import ServeConfig, Service
from service.models import load_models
from service.rerun_log import RerunLog

TIMEOUT_S = 20.0
BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture(scope="module")
def scene() -> ReplayScene:
    return synthetic_scene("merge", 0.3, seed=5, warmup_s=40.0)


def _service(session: zenoh.Session, models_dir: Path, **settings: object) -> Service:
    config = ServeConfig(instance="faults", status_period_s=0.2, **settings)  # type: ignore[arg-type]
    return Service(session, load_models(models_dir), config, log=None).start()


class Feed:
    """A hand-driven publisher of one scene: its map queryable and obs."""

    def __init__(self, session: zenoh.Session, scene: ReplayScene, epoch: int = 1) -> None:
        self.scene, self.epoch = scene, epoch
        k = keys("hp", scene.name)
        self.map_payload = encode_map(scene.map_frame(epoch))
        self.queryable = session.declare_queryable(
            k.map, lambda q: q.reply(k.map, self.map_payload), complete=True
        )
        self.obs_pub = session.declare_publisher(k.obs, congestion_control=BLOCK)
        self.map_pub = session.declare_publisher(k.map, congestion_control=BLOCK)
        self.preds: queue.Queue = queue.Queue()
        self.sub = session.declare_subscriber(
            k.pred, lambda s: self.preds.put(decode_pred(s.payload.to_bytes()))
        )
        deadline = time.monotonic() + TIMEOUT_S
        while not self.obs_pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)

    def send(self, index: int, **changes: object) -> None:
        obs = self.scene.obs(0, index, epoch=self.epoch)
        self.obs_pub.put(encode_obs(dataclasses.replace(obs, **changes) if changes else obs))

    def predicted_frames(self, want: int, last: int | None = None) -> list[int]:
        """Frames of the predictions received, waiting until `want` arrived
        and, given `last`, that frame's."""
        got: list[int] = []
        deadline = time.monotonic() + TIMEOUT_S
        while (len(got) < want or (last is not None and last not in got)) and (
            time.monotonic() < deadline
        ):
            try:
                got.append(self.preds.get(timeout=0.2).frame)
            except queue.Empty:
                pass
        return got

    def close(self) -> None:
        for entity in (self.sub, self.queryable, self.obs_pub, self.map_pub):
            entity.undeclare()


def _wait_until(service: Service, done: Callable[[dict], bool]) -> dict:
    """The service's status once `done(status)`, or at the timeout."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        status = service.status()
        if done(status):
            return status
        time.sleep(0.05)
    return service.status()


def _wait(service: Service, key: str, at_least: int) -> dict:
    return _wait_until(service, lambda status: status[key] >= at_least)


def test_a_frame_id_far_ahead_neither_hangs_nor_locks_the_scene_out(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    server, client = sessions
    service = _service(server, service_models_dir)
    feed = Feed(client, scene)
    for i in range(5):
        feed.send(i)
    # the map in before the flood: unpaced frames held for it beyond HELD_FRAMES
    # would be dropped as map_pending on a loaded machine (a clean-clone CI run)
    feed.predicted_frames(1)
    feed.send(5, frame=2**62)  # a real frame's copy, frame id far ahead
    for i in range(5, 40):
        feed.send(i)
    frames = feed.predicted_frames(1, last=scene.frame_id(0, 39))
    status = service.stop()
    feed.close()
    assert status["rejected"] == {"frame_jump": 1}
    assert scene.frame_id(0, 39) in frames  # the scene goes on after it
    assert status["frames_predicted"] + status["frames_skipped"] == 40


def test_a_map_peer_that_never_answers_holds_up_no_other_scene(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    server, client = sessions
    service = _service(server, service_models_dir, map_query_timeout_s=2.0)
    silent: list[zenoh.Query] = []  # kept, never answered: the querier waits out its timeout
    ghost_maps = client.declare_queryable("hp/ghost-$*/map", silent.append, complete=True)
    ghosts = {}
    for g in range(20):
        name = f"ghost-{g}"
        ghosts[name] = client.declare_publisher(keys("hp", name).obs, congestion_control=BLOCK)
    feed = Feed(client, scene)
    for i in range(30):  # 10 Hz, with a new silent scene every 100 ms beside it
        name = f"ghost-{i % 20}"
        ghosts[name].put(encode_obs(dataclasses.replace(scene.obs(0, i, epoch=9), scene=name)))
        feed.send(i)
        time.sleep(0.1)
    frames = feed.predicted_frames(25)
    status = service.stop()
    feed.close()
    ghost_maps.undeclare()
    for pub in ghosts.values():
        pub.undeclare()
    assert len(frames) >= 25  # the real scene was served all along
    assert status["rejected"].get("frame_jump", 0) == 0
    assert silent  # the ghosts' map queries were made, and waited out


def test_a_restarted_publisher_is_served_again_at_once(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    server, client = sessions
    service = _service(server, service_models_dir)
    # the same recording replayed twice, by two publishers (two epochs)
    first = ReplayPublisher(client, scene, speed=8.0)
    first.run(wait_for_subscriber_s=5.0)
    before = _wait(service, "frames_in", first.stats.frames_sent)
    received: queue.Queue = queue.Queue()
    sub = client.declare_subscriber(
        keys("hp", scene.name).pred, lambda s: received.put(decode_pred(s.payload.to_bytes()))
    )
    second = ReplayPublisher(client, scene, speed=8.0)
    second.run(wait_for_subscriber_s=5.0)
    sent = first.stats.frames_sent + second.stats.frames_sent
    status = _wait_until(  # every frame predicted or skipped for a newer one
        service, lambda s: s["frames_predicted"] + s["frames_skipped"] >= sent
    )
    last = scene.frame_id(0, len(scene) - 1)
    deadline = time.monotonic() + TIMEOUT_S
    again: list[int] = []
    while time.monotonic() < deadline and last not in again:  # its prediction in transit
        try:
            pred = received.get(timeout=0.1)
        except queue.Empty:
            continue
        if pred.epoch == second.epoch:
            again.append(pred.frame)
    service.stop()
    sub.undeclare()
    assert second.epoch != first.epoch and before["frames_predicted"] > 0
    assert status["counters"]["streams_restarted"] == 1
    assert status["rejected"] == {}  # none of its frames is refused as old
    # at 80 Hz latest wins skips frames, as many as the machine's load makes it
    # (counted as skipped, not refused): what the restart must not change is
    # that every frame is accounted for and the new stream is served from its
    # first frames to its last
    assert status["frames_predicted"] + status["frames_skipped"] == sent
    assert again[0] <= scene.frame_id(0, 10) < last
    assert again[-1] == last and again == sorted(set(again))


def test_forged_maps_are_not_kept_and_cannot_replace_the_stream_s_map(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    server, client = sessions
    service = _service(server, service_models_dir)
    feed = Feed(client, scene, epoch=3)
    feed.send(0)
    feed.predicted_frames(1)

    def forge(key: str, frame: MapFrame) -> None:
        client.put(key, encode_map(frame), congestion_control=BLOCK)

    moved = RoadMap(
        scene.road_map.name,
        tuple(Boundary(b.boundary_id, b.kind, b.xy_m + 1000.0) for b in scene.road_map.boundaries),
        {
            k: dataclasses.replace(r, xy_m=r.xy_m + 1000.0, lanelet_ids=())
            for k, r in scene.road_map.routes.items()
        },
    )
    # without the lanelet layer (a smaller message; its routes then name no lanelets)
    plain = RoadMap(
        scene.road_map.name,
        scene.road_map.boundaries,
        {k: dataclasses.replace(r, lanelet_ids=()) for k, r in scene.road_map.routes.items()},
    )
    for n in range(300):
        name = f"made-up-{n}"
        forge(keys("hp", name).map, MapFrame(name, 0, plain, 3))
    k = keys("hp", scene.name)
    forge(k.map, MapFrame(scene.name, 0, moved, 3))  # the stream's epoch: a replacement
    forge(k.map, MapFrame(scene.name, 0, moved, 4))  # another epoch
    time.sleep(1.0)
    for i in range(1, 6):
        feed.send(i)
    frames = feed.predicted_frames(1)
    _wait(service, "frames_in", 6)
    status = service.stop()
    feed.close()
    assert status["scenes_open"] == 1 and status["scenes"] == [scene.name]
    counters = status["counters"]
    # made-up scenes and the other epoch: not kept (a flood beyond the worker's pace is dropped)
    # (those still waiting when the service stops are counted too)
    not_kept = ("maps_unsolicited", "maps_dropped", "maps_unprocessed_at_exit")
    assert sum(counters.get(name, 0) for name in not_kept) == 300 + 1
    assert status["rejected"] == {"map_replaced": 1}
    assert frames and status["frames_predicted"] + status["frames_skipped"] == 6
    kept = service.pipeline.scenes[scene.name].road_map
    assert kept is not None and kept.to_json() == scene.road_map.to_json()


def test_a_frame_with_nobody_in_it_is_served_and_the_scene_goes_on(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    """A sensor that sees nobody for a while reports empty frames: each is
    predicted (an empty prediction), no frame is missing, and the agents seen
    again after them (forgotten meanwhile: 15 frames > DROP_AFTER_FRAMES) are
    predicted anew."""
    server, client = sessions
    service = _service(server, service_models_dir)
    feed = Feed(client, scene)
    nobody = {
        "ids": (),
        "agent_types": (),
        "routes": (),
        **{f: np.zeros((0, 2), np.float32) for f in ("xy_m", "velocity_mps")},
        **{f: np.zeros(0, np.float32) for f in ("yaw_rad", "length_m", "width_m")},
    }
    got: dict[int, int] = {}  # frame -> agents predicted

    def send_and_wait(i: int, **changes: object) -> None:
        feed.send(i, **changes)
        deadline = time.monotonic() + TIMEOUT_S
        while scene.frame_id(0, i) not in got and time.monotonic() < deadline:
            try:
                pred = feed.preds.get(timeout=0.2)
                got[pred.frame] = len(pred.ids)
            except queue.Empty:
                pass

    for i in range(50):  # one at a time: each frame predicted, none skipped as stale
        send_and_wait(i, **(nobody if 15 <= i < 30 else {}))
    status = service.stop()
    feed.close()
    assert status["counters"].get("internal_errors", 0) == 0 and status["rejected"] == {}
    assert status["frames_missing"] == 0
    assert [got.get(scene.frame_id(0, i)) for i in range(15, 30)] == [0] * 15
    assert got[scene.frame_id(0, 49)] == len(scene.obs(0, 49).ids) > 0


def test_missing_frames_are_counted(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    server, client = sessions
    service = _service(server, service_models_dir)
    feed = Feed(client, scene)
    sent = [0, 1, 2, 5, 6, 10]
    for i in sent:
        feed.send(i)
    feed.predicted_frames(1)
    _wait(service, "frames_in", len(sent))
    status = service.stop()
    feed.close()
    assert status["frames_missing"] == 2 + 3


def test_an_unreachable_viewer_is_reported_at_once_and_costs_no_shutdown(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        url = f"rerun+http://127.0.0.1:{probe.getsockname()[1]}/proxy"
    log = RerunLog(save_path=tmp_path / "a.rrd", connect_url=url)
    assert log.viewer_unreachable
    assert any("no viewer answers" in r.getMessage() for r in caplog.records)
    log.close()
    assert log.failure is None and (tmp_path / "a.rrd").is_file()


def test_a_killed_planner_process_is_started_again_and_no_frame_is_lost(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    import os
    import signal

    server, client = sessions
    service = _service(server, service_models_dir, plan_agents=2)
    feed = Feed(client, scene)
    assert service.planner is not None
    first_child = service.planner._process.pid

    def run(frames: range) -> list:
        preds = []
        for index in frames:
            feed.send(index)
            time.sleep(0.1)  # 10 Hz: the planner has time to answer
        while len(preds) < len(frames):
            try:
                preds.append(feed.preds.get(timeout=TIMEOUT_S))
            except queue.Empty:
                break
        return preds

    def planned_again(preds: list) -> bool:
        return any("plan" in p.sources for p in preds[20:])

    before = run(range(0, 40))
    assert first_child is not None
    os.kill(first_child, signal.SIGKILL)
    after = run(range(40, 100))
    end = 100
    # a new process starts slower on a loaded machine: more frames, until its
    # plans are published or the scene ends
    while not planned_again(after) and end + 20 <= len(scene):
        after += run(range(end, end + 20))
        end += 20
    status = service.stop()
    feed.close()
    # no frame lost: each predicted (in order) or counted as skipped (latest wins:
    # one that waited behind a slower one, as at the start while the map's
    # tables are built); from the kill on, every one predicted
    predicted = [p.frame for p in before + after]
    assert predicted == sorted(set(predicted))
    assert status["frames_in"] == status["frames_predicted"] + status["frames_skipped"] == end
    assert status["frames_predicted"] == len(predicted)
    assert [p.frame for p in after] == [scene.frame_id(0, i) for i in range(40, end)]
    assert any("plan" in p.sources for p in before)
    assert status["counters"]["planner_restarts"] == 1
    assert service.planner._process.pid != first_child
    # the new planner plans again: plans are published after the restart
    assert planned_again(after)
    assert status["counters"]["plans_solved"] > 0
