"""The prediction service over real Zenoh sessions on loopback (multicast
scouting off, a free port per test): end to end, forced failures switching to
the planner, bad input, status, and SIGTERM flushing (the CLI in a subprocess)."""

from __future__ import annotations

import dataclasses
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from replay.stream.publisher import ReplayPublisher
from replay.stream.scene import ReplayScene, synthetic_scene
from replay.stream.wire import decode_array, decode_pred, encode_obs, keys, status_key
from service.daemon import ServeConfig, Service
from service.decision_log import read_decision_log
from service.models import load_models
from service.plan_blend import CV, PLAN, SHARES
from service.zenoh_session import free_port, loopback_config

TIMEOUT_S = 20.0


@pytest.fixture(scope="module")
def scene() -> ReplayScene:
    return synthetic_scene("merge", 0.4, seed=3, warmup_s=40.0)


class Probe:
    """Collects the prediction and status messages a client session receives."""

    def __init__(self, session: zenoh.Session, instance: str) -> None:
        self.preds: queue.Queue = queue.Queue()
        self.status: queue.Queue = queue.Queue()
        self._subs = [
            session.declare_subscriber(
                "hp/*/pred", lambda s: self.preds.put(decode_pred(s.payload.to_bytes()))
            ),
            session.declare_subscriber(
                status_key("hp", instance),
                lambda s: self.status.put(msgpack.unpackb(s.payload.to_bytes())),
            ),
        ]

    def pred(self) -> object:
        return self.preds.get(timeout=TIMEOUT_S)

    def all_preds(self) -> list:
        out = []
        while not self.preds.empty():
            out.append(self.preds.get_nowait())
        return out


def _service(session: zenoh.Session, models_dir: Path) -> Service:
    config = ServeConfig(instance="test-1", status_period_s=0.2)
    return Service(session, load_models(models_dir), config, log=None)


def test_a_replay_is_predicted_end_to_end(
    sessions: tuple[zenoh.Session, zenoh.Session],
    scene: ReplayScene,
    service_models_dir: Path,
    tmp_path: Path,
) -> None:
    server, client = sessions
    log_path = tmp_path / "decisions.msgpack"
    service = Service(
        server,
        load_models(service_models_dir),
        # BLOCK: every prediction reaches the probe (DROP may lose one on a loaded machine)
        ServeConfig(instance="test-1", status_period_s=0.2, block_when_congested=True),
        decision_log_path=log_path,
        log=None,
    ).start()
    probe = Probe(client, "test-1")
    alive: queue.Queue = queue.Queue()
    token_sub = client.liveliness().declare_subscriber(
        status_key("hp", "test-1"), lambda s: alive.put((str(s.key_expr), s.kind)), history=True
    )
    assert alive.get(timeout=TIMEOUT_S) == (status_key("hp", "test-1"), zenoh.SampleKind.PUT)
    stats = ReplayPublisher(client, scene, speed=4.0).run(wait_for_subscriber_s=5.0)
    first = probe.pred()
    deadline = time.monotonic() + TIMEOUT_S
    while service.status()["frames_in"] < stats.frames_sent and time.monotonic() < deadline:
        time.sleep(0.05)
    status = service.stop()
    assert alive.get(timeout=TIMEOUT_S)[1] == zenoh.SampleKind.DELETE  # the token is withdrawn
    token_sub.undeclare()
    preds = [first, *probe.all_preds()]
    assert status["frames_in"] == stats.frames_sent  # nothing lost
    assert status["frames_predicted"] + status["frames_skipped"] == stats.frames_sent
    assert status["rejected"] == {}
    # how many of the 40 Hz frames are predicted rather than skipped depends on
    # the machine's load (latest wins; the latency benchmark measures it)
    assert len(preds) == status["frames_predicted"] > 0
    frames = [p.frame for p in preds]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    for pred in preds:
        assert pred.t_send_ns <= pred.t_recv_ns <= pred.t_pub_ns
        assert set(pred.sources) <= {"e2e", "plan", "cv"}
        assert np.all(np.isfinite(pred.mean_xy_m)) and np.all(pred.std_xy_m > 0)
        assert {"tracks", "detector", "lstm", "policy", "plans", "queue", "intake"} <= set(
            pred.stages_ms
        )
    sources = [s for p in preds for s in p.sources]
    assert sources.count("e2e") > sources.count("cv") > 0  # new agents start on cv
    # Every agent's published mean starts where it is now: within a few metres.
    index = {scene.frame_id(0, i): i for i in range(len(scene))}
    for pred in preds[::10]:
        obs = scene.obs(0, index[pred.frame])
        where = {a: i for i, a in enumerate(obs.ids)}
        now = np.stack([obs.xy_m[where[a]] for a in pred.ids])
        assert np.all(np.hypot(*(pred.mean_xy_m[:, 0] - now).T) < 3.0)
    statuses = []
    while not probe.status.empty():
        statuses.append(probe.status.get_nowait())
    assert statuses and statuses[-1]["frames_in"] == stats.frames_sent
    assert statuses[-1]["latency_ms"]["lstm"]["p50"] > 0
    records = list(read_decision_log(log_path))
    assert records[0]["kind"] == "header" and records[-1]["kind"] == "end"
    logged = [r for r in records if r["kind"] == "frame"]
    assert [r["frame"] for r in logged] == frames
    np.testing.assert_allclose(decode_array(logged[-1]["mean"], "mean"), preds[-1].mean_xy_m)


def _veering(scene: ReplayScene, track_index: int, start_row: int) -> ReplayScene:
    """The scene with one agent leaving its route sideways at 4 m/s from a row on."""
    tracks = list(scene.tracks)
    t = tracks[track_index]
    heading = t.velocity_mps[start_row] / max(np.hypot(*t.velocity_mps[start_row]), 1e-6)
    side = np.array([-heading[1], heading[0]])
    drift = np.clip(np.arange(len(t)) - start_row, 0, None)[:, None] * 0.4 * side
    tracks[track_index] = dataclasses.replace(t, xy_m=t.xy_m + drift)
    return ReplayScene(scene.name, scene.road_map, tracks, scene.ids, scene.routes)


def test_a_failing_prediction_switches_that_agent_to_the_planner(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    server, client = sessions
    longest = int(np.argmax([len(t) for t in scene.tracks]))
    veer_row = 25
    veering = _veering(scene, longest, veer_row)
    agent = int(scene.ids[longest])
    veer_frame = int(scene.tracks[longest].frame_ids[veer_row])
    service = _service(server, service_models_dir).start()
    probe = Probe(client, "test-1")
    # 15 Hz: a plan older than 15 frames is not published, and on a machine whose
    # cores are all busy the niced planner process can take most of a second
    ReplayPublisher(client, veering, speed=1.5).run(wait_for_subscriber_s=5.0)
    probe.pred()
    time.sleep(0.5)
    status = service.stop()
    preds = probe.all_preds()
    mine = [(p.frame, p.sources[p.ids.index(agent)], p) for p in preds if agent in p.ids]
    on_plan = [(f, p) for f, src, p in mine if src == "plan"]
    assert status["switches"] >= 1 and on_plan, "the veering agent never reached the planner"
    assert status["plan_weight"].keys() == status["cv_weight"].keys() == {scene.name}
    shares = [status["plan_weight"][scene.name], status["cv_weight"][scene.name]]  # per scene
    assert shares in SHARES[:, [PLAN, CV]].tolist()
    # one failing agent among many does not tip the scene's record
    assert 0.0 < status["e2e_failure_share"][scene.name] < 0.5
    assert status["scenes_tipped"] == []
    first_plan_frame = on_plan[0][0]
    assert veer_frame < first_plan_frame <= veer_frame + 15  # caught within 1.5 s
    before = [src for f, src, _ in mine if f < veer_frame]
    assert before.count("plan") <= len(before) // 10  # hardly ever on the planner before
    _, pred = on_plan[0]
    i = pred.ids.index(agent)
    # the switch frame; the plan, solved after that frame was published, is out next
    assert pred.switched[i] and veer_frame < pred.since_frame[i] < first_plan_frame
    assert np.all(np.isfinite(pred.mean_xy_m[i])) and np.all(pred.std_xy_m[i] > 0)


def test_bad_input_is_rejected_by_reason_and_the_service_goes_on(
    sessions: tuple[zenoh.Session, zenoh.Session], scene: ReplayScene, service_models_dir: Path
) -> None:
    server, client = sessions
    service = _service(server, service_models_dir).start()
    probe = Probe(client, "test-1")
    k = keys("hp", scene.name)
    map_pub = client.declare_queryable(
        k.map, lambda q: q.reply(k.map, _map_payload(scene)), complete=True
    )
    # BLOCK: the 9 MB payload fills Zenoh's queue; DROP could lose the messages after it
    block = zenoh.CongestionControl.BLOCK
    obs_pub = client.declare_publisher(
        k.obs, reliability=zenoh.Reliability.RELIABLE, congestion_control=block
    )
    deadline = time.monotonic() + TIMEOUT_S
    while not obs_pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    good = [scene.obs(0, i) for i in range(12)]
    payloads = [
        encode_obs(good[0]),
        b"\xc1 not msgpack",
        msgpack.packb({"v": 1, "kind": "obs"}),
        msgpack.packb({"v": 99, "kind": "obs", "scene": scene.name, "frame": 1}),
        b"\x00" * (9 << 20),  # over the size limit
        encode_obs(good[0]),  # duplicate frame
        encode_obs(good[1]),
        encode_obs(dataclasses.replace(good[1], frame=good[1].frame)),
    ]
    for payload in payloads:
        obs_pub.put(payload)
    other = client.declare_publisher(keys("hp", "nowhere").obs, congestion_control=block)
    other.put(encode_obs(dataclasses.replace(good[2], scene="nowhere")))
    time.sleep(0.3)
    obs_pub.put(encode_obs(good[0]))  # out of order now
    obs_pub.put(encode_obs(good[3]))  # valid again
    probe.pred()
    served = ("frames_predicted", "frames_skipped")
    while sum(service.status()[k] for k in served) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    status = service.stop()
    map_pub.undeclare()
    assert status["rejected"].get("malformed", 0) == 1
    assert status["rejected"].get("schema", 0) + status["rejected"].get("version", 0) == 2
    assert status["rejected"].get("too_large", 0) == 1
    assert status["rejected"].get("duplicate_frame", 0) == 2
    assert status["rejected"].get("out_of_order", 0) == 1
    # "nowhere" has no map: its frame is held while its map is asked for, then refused
    nowhere = status["rejected"].get("unknown_scene", 0)
    assert nowhere + status["counters"].get("unprocessed_at_exit", 0) == 1
    # frames 0, 1 and 3 of the scene (0 and 1 held for the map, then served together)
    assert status["frames_predicted"] + status["frames_skipped"] == 3


def _map_payload(scene: ReplayScene) -> bytes:
    from replay.stream.wire import encode_map

    return encode_map(scene.map_frame())


def test_sigterm_flushes_the_recording_and_the_decision_log(
    scene: ReplayScene, service_models_dir: Path, tmp_path: Path
) -> None:
    port = free_port()
    rrd, log_path = tmp_path / "serve.rrd", tmp_path / "decisions.msgpack"
    serve = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--models",
            str(service_models_dir),
            "--rerun-save",
            str(rrd),
            "--decision-log",
            str(log_path),
            "--instance",
            "sig-1",
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        client = zenoh.open(loopback_config(port, listen=False))
        got_pred = threading.Event()
        sub = client.declare_subscriber("hp/*/pred", lambda s: got_pred.set())
        publisher = ReplayPublisher(client, scene, speed=3.0)
        stop = threading.Event()
        thread = threading.Thread(target=publisher.run, args=(stop, 15.0))
        thread.start()
        assert got_pred.wait(60.0), "no prediction from the serve process"
        serve.send_signal(signal.SIGTERM)
        _, err = serve.communicate(timeout=60)
        stop.set()
        thread.join()
        sub.undeclare()
        client.close()
    finally:
        if serve.poll() is None:
            serve.kill()
    assert serve.returncode == 0, err
    assert rrd.exists() and not list(tmp_path.glob(".*part"))
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True)
    assert verify.returncode == 0, verify.stderr
    records = list(read_decision_log(log_path))
    assert records[-1]["kind"] == "end" and records[-1]["frames"] >= 1
    assert "predicted" in err


def _router_with_clients(n: int) -> tuple[zenoh.Session, list[zenoh.Session]]:
    """A Zenoh router on a free loopback port and `n` client sessions of it."""
    port = free_port()
    router_config = loopback_config(port, listen=True)
    router_config.insert_json5("mode", '"router"')
    router = zenoh.open(router_config)
    clients = []
    for _ in range(n):
        config = loopback_config(port, listen=False)
        config.insert_json5("mode", '"client"')
        clients.append(zenoh.open(config))
    return router, clients


def test_instances_split_the_scenes_by_key_expression(
    scene: ReplayScene, service_models_dir: Path
) -> None:
    """Two instances with disjoint --scenes joined through a Zenoh router: each
    serves only its own scenes, Zenoh doing the routing."""
    router, (first, second, client) = _router_with_clients(3)
    models = load_models(service_models_dir)
    services = [
        Service(session, models, ServeConfig(instance=name, scenes=pattern), log=None).start()
        for session, name, pattern in ((first, "east", "east-$*"), (second, "west", "west-$*"))
    ]
    short = [
        scene.tracks[i]
        for i in range(len(scene.tracks))
        if scene.tracks[i].frame_ids[0] < scene.first_frame + 60
    ]
    sent = {}
    for name in ("east-1", "west-1", "west-2"):
        renamed = ReplayScene(
            name, scene.road_map, short, scene.ids[: len(short)], scene.routes[: len(short)]
        )
        sent[name] = (
            # speed 0: congestion control BLOCK, so no frame is dropped on the way
            ReplayPublisher(client, renamed, speed=0.0).run(wait_for_subscriber_s=5.0).frames_sent
        )
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline and (
        services[0].status()["frames_in"] < sent["east-1"]
        or services[1].status()["frames_in"] < sent["west-1"] + sent["west-2"]
    ):
        time.sleep(0.05)
    east, west = (service.stop() for service in services)
    for session in (client, second, first, router):
        session.close()
    assert east["scenes"] == ["east-1"] and east["frames_in"] == sent["east-1"]
    assert west["scenes"] == ["west-1", "west-2"]
    assert west["frames_in"] == sent["west-1"] + sent["west-2"]


def test_a_scene_two_instances_serve_is_said_by_each(
    scene: ReplayScene, service_models_dir: Path
) -> None:
    """Two instances that both serve every scene (no --scenes split): each
    hears the other's status and says which of its scenes the other serves
    too (`scenes_also_served`); a status message that is not one is ignored."""
    import io

    router, (first, second, client) = _router_with_clients(3)
    models = load_models(service_models_dir)
    logs = [io.StringIO(), io.StringIO()]
    services = [
        Service(session, models, ServeConfig(instance=name, status_period_s=0.2), log=log).start()
        for session, name, log in ((first, "north", logs[0]), (second, "south", logs[1]))
    ]
    try:
        client.put("hp/status/forged", b"\xc1 not msgpack")
        client.put("hp/status/forged", msgpack.packb({"instance": 7, "scenes": "all"}))
        short = [t for t in scene.tracks if t.frame_ids[0] < scene.first_frame + 30]
        renamed = ReplayScene("shared-1", scene.road_map, short, scene.ids[: len(short)],
                              scene.routes[: len(short)])  # fmt: skip
        ReplayPublisher(client, renamed, speed=0.0).run(wait_for_subscriber_s=5.0)
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and not all(
            s.status()["scenes_also_served"] for s in services
        ):
            time.sleep(0.05)
        north, south = (s.status()["scenes_also_served"] for s in services)
        assert north == {"shared-1": ["south"]} and south == {"shared-1": ["north"]}
        time.sleep(0.5)  # a status period or two: said once, on the status thread
    finally:
        for service in services:
            service.stop()
        for session in (client, second, first, router):
            session.close()
    said = [line for line in logs[0].getvalue().splitlines() if "also served" in line]
    assert said == [
        "serve: scene shared-1 is also served by instance south: its subscribers get two "
        "predictions of each frame (give each instance its own --scenes)"
    ]
