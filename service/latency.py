"""End-to-end latency of the service against a bare Zenoh echo (DESIGN.md section 6).

One run, on loopback (multicast scouting off), three processes:

- this process (the parent): replays a scene of N agents per frame on
  PREFIX/SCENE/obs (and answers the map query), and probes: a subscriber on
  PREFIX/SCENE/pred stamps each prediction's receipt (time.time_ns) before
  anything else; the payload is decoded after the run;
- the service in a child process of its own (multiprocessing, spawn) so that
  the parent's GIL never delays it: `service.daemon.Service` on its own
  session, models loaded from the models folder, one torch thread (the machine
  has two cores and three processes);
- a bare echo in a second child process (the same kind of process): it
  subscribes to ECHO/in and puts the same bytes on ECHO/out from Zenoh's
  callback. The parent sends it the same obs payloads (encoded and stamped the
  same way), so the echo measures the transport and the Python at both ends.

Timeline: a lead-in (default 3 s, paced) warms everything up (torch's first
pass, cvxpy's first compiles, route discovery) and is never measured; the
parent waits until its last frame is predicted. Then S seconds of frames: when
paced (speed > 0, period 100 ms / speed, absolute schedule), the echo of each
frame is sent half a period after it, so that both see the same machine at the
same time; at `speed 0` the frames go out as fast as the
parent can send them (a flood), the service keeping up by latest-wins (every
observation updates the tracks, only the newest is predicted), and the echo
runs after the service has drained, the same frames at 10 Hz (at most
ECHO_FRAMES_AT_SPEED_0). `throughput`: how long the measured frames took to
send and until the last one's prediction arrived.

The scene (`latency_scene`): exactly N agents in every frame, in real traffic:
copies of the roundabout side by side (COPY_OFFSET_M apart, route ids
"<route>@<copy>"), each with its own generated traffic (density 2, 20-30
vehicles at a time), of which a subset is replayed in "lanes": a lane follows
one vehicle until it leaves, then takes another vehicle present at that frame
(which appears mid-route, as if entering the sensor's range), each with a new
id. Every vehicle shown is where the simulation had it at that time, so none
overlap; new agents start on the Kalman model until they have a full history.
The models see coordinates centred on each agent, so the copies' offsets
change nothing for them.

Planner agents: `planner_agents` K > 0 keeps K agents on the planner
(ServeConfig.plan_agents: the lowest ids with a full history and a route,
replaced as they leave), the detector running as always. Agents whose detector
really fires join them; the result reports how many agents were on each source
per frame.

Measured per prediction received: end to end = receipt - obs t_send_ns
(encoding, transport, queue, pipeline, publication, transport back); obs
transit = t_recv_ns - t_send_ns (encoding and transport); the service's stages
(stages_ms: queue, tracks, detector, lstm, policy, planner, service = receive
-> publish); pred transit = receipt - t_pub_ns (encoding the prediction and
transport); the age of the newest prediction: the newest frame sent by then
minus the predicted frame, in frames and in send time. Counters come from the
service's final status: every observation it received (frames_in) is
predicted, skipped, rejected or lost to an internal error (counted), so "no
observation lost" is frames_in == frames sent.
"""

from __future__ import annotations

import bisect
import json
import math
import multiprocessing
import os
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TextIO

import numpy as np
import zenoh

from replay.maps import Boundary, RoadMap, Route
from replay.types import FRAME_PERIOD_MS
from service.daemon import percentiles
from service.models import DEFAULT_MODELS_DIR
from service.zenoh_session import free_port, loopback_config

if TYPE_CHECKING:
    from replay.arrays import FloatArray
    from replay.publisher import ReplayScene

SCENE: Final = "latency"
ECHO_PREFIX: Final = "latency-echo"
ECHO_FRAMES_AT_SPEED_0: Final = 100
COPY_OFFSET_M: Final = 500.0  # between copies of the roundabout: far beyond any neighbour radius
LANE_MARGIN: Final = 2  # lanes per copy: the fewest vehicles present at once, less this
STAGES: Final = ("queue", "tracks", "detector", "lstm", "policy", "plans", "service")
# Benchmark targets (issue 5): ratios to the echo, absolute p99, freshness.
TARGET_P50_RATIO: Final = 4.0
TARGET_P99_RATIO: Final = 5.0
TARGET_P99_MS: Final = 10.0
TARGET_AGE_FRAMES: Final = 2
_NS_PER_MS: Final = 1_000_000


@dataclass(frozen=True)
class LatencyConfig:
    """One latency run (module docstring). `out` None writes no files."""

    agents: int = 50
    speed: float = 1.0
    seconds: float = 20.0
    planner_agents: int = 5
    out: Path | None = Path("runs/latency")
    models_dir: Path = DEFAULT_MODELS_DIR
    work_dir: Path = Path("runs")
    policy: str = "hybrid"
    detector: str = "cusum"
    lead_in_s: float = 3.0
    seed: int = 0
    torch_threads: int = 1
    ready_timeout_s: float = 120.0
    drain_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if self.agents < 1:
            raise ValueError(f"agents must be >= 1, got {self.agents}")
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"speed must be finite and >= 0, got {self.speed:g}")
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"seconds must be > 0, got {self.seconds:g}")
        if not 0 <= self.planner_agents <= self.agents:
            raise ValueError(f"planner_agents must be in [0, agents], got {self.planner_agents}")
        if not (math.isfinite(self.lead_in_s) and self.lead_in_s >= 0):
            raise ValueError(f"lead_in_s must be >= 0, got {self.lead_in_s:g}")
        if self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {self.torch_threads}")

    @property
    def measured_frames(self) -> int:
        return max(round(self.seconds * 1000 / FRAME_PERIOD_MS), 1)

    @property
    def lead_in_frames(self) -> int:
        return round(self.lead_in_s * 1000 / FRAME_PERIOD_MS)

    @property
    def stem(self) -> str:
        """The output files' name: latency_<N>agents_speed<X>."""
        return f"latency_{self.agents}agents_speed{self.speed:g}"


# --------------------------------------------------------------------------- scene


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
    (module docstring, "The scene"): copies of the roundabout side by side,
    COPY_OFFSET_M apart, each with lanes of its own generated traffic."""
    from replay.publisher import ReplayScene, synthetic_scene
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


# ---------------------------------------------------------------- child processes


def _service_main(
    conn: Connection,
    port: int,
    models_dir: str,
    settings: dict[str, Any],
    planner_agents: int,
    torch_threads: int,
    quiet: bool,
) -> None:
    """The service child: its own session, models and Service ('serve: ' lines on
    stderr unless quiet); 'stop' -> its final status."""
    try:
        import torch

        torch.set_num_threads(torch_threads)
        from service.daemon import ServeConfig, Service
        from service.models import load_models

        models = load_models(Path(models_dir))
        config = ServeConfig(**settings, plan_agents=planner_agents)
        session = zenoh.open(loopback_config(port, listen=False))
        service = Service(session, models, config, log=None if quiet else sys.stderr)
        service.start()
    except BaseException as exc:
        conn.send(("error", f"service: {type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid()))
    try:
        conn.recv()
    except EOFError:  # the parent went away: stop all the same
        pass
    status = service.stop()
    try:
        conn.send(("status", status))
    finally:
        session.close()


def _echo_main(conn: Connection, port: int, in_key: str, out_key: str) -> None:
    """The echo child: every sample on in_key is put, same bytes, on out_key."""
    try:
        session = zenoh.open(loopback_config(port, listen=False))
        pub = session.declare_publisher(
            out_key,
            congestion_control=zenoh.CongestionControl.BLOCK,  # as the service's, below
            reliability=zenoh.Reliability.RELIABLE,
        )
        echoed = [0]

        def on_sample(sample: zenoh.Sample) -> None:
            pub.put(sample.payload.to_bytes())
            echoed[0] += 1

        sub = session.declare_subscriber(in_key, on_sample)
    except BaseException as exc:
        conn.send(("error", f"echo: {type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid()))
    try:
        conn.recv()
    except EOFError:
        pass
    sub.undeclare()
    pub.undeclare()
    conn.send(("status", {"echoed": echoed[0]}))
    session.close()


@dataclass
class _Child:
    process: Any
    conn: Connection
    name: str

    def expect(self, kind: str, timeout_s: float) -> Any:
        if not self.conn.poll(timeout_s):
            raise RuntimeError(f"{self.name}: no {kind!r} within {timeout_s:g} s")
        try:
            got, value = self.conn.recv()
        except EOFError:
            raise RuntimeError(
                f"{self.name}: exited (code {self.process.exitcode}) before {kind!r}"
            ) from None
        if got == "error":
            raise RuntimeError(value)
        if got != kind:
            raise RuntimeError(f"{self.name}: sent {got!r}, expected {kind!r}")
        return value

    def finish(self, timeout_s: float) -> Any:
        """Ask the child to stop; its last message (None if it never came)."""
        try:
            self.conn.send("stop")
            value = self.expect("status", timeout_s)
        except (OSError, RuntimeError):
            value = None
        self.process.join(10.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)
        self.conn.close()
        return value


def _start(ctx: Any, name: str, target: Any, *args: Any) -> _Child:
    parent, child = ctx.Pipe()
    process = ctx.Process(target=target, args=(child, *args), name=name, daemon=True)
    process.start()
    child.close()
    return _Child(process, parent, name)


# -------------------------------------------------------------------- the probe


@dataclass
class _Probe:
    """What the parent receives: (receipt time.time_ns, payload), stamped first."""

    preds: list[tuple[int, bytes]] = field(default_factory=list)
    echoes: list[tuple[int, bytes]] = field(default_factory=list)
    last_pred: threading.Event = field(default_factory=threading.Event)
    waiting_for: int = -1

    def on_pred(self, sample: zenoh.Sample) -> None:
        t = time.time_ns()
        payload = sample.payload.to_bytes()
        self.preds.append((t, payload))
        if self.waiting_for >= 0 and _frame_of(payload) >= self.waiting_for:
            self.last_pred.set()

    def on_echo(self, sample: zenoh.Sample) -> None:
        t = time.time_ns()
        self.echoes.append((t, sample.payload.to_bytes()))

    def wait_for_frame(self, frame: int, timeout_s: float) -> bool:
        self.last_pred.clear()
        self.waiting_for = frame
        if any(_frame_of(p) >= frame for _, p in list(self.preds)):
            return True
        return self.last_pred.wait(timeout_s)


def _frame_of(payload: bytes) -> int:
    import msgpack

    doc = msgpack.unpackb(payload, raw=False)
    return int(doc.get("frame", -1)) if isinstance(doc, dict) else -1


@dataclass
class _Sent:
    frame: int
    t_send_ns: int
    nbytes: int


def _sleep_until(due_ns: int) -> None:
    wait = due_ns - time.monotonic_ns()
    if wait > 0:
        time.sleep(wait / 1e9)


def _send(
    scene: ReplayScene,
    indices: range,
    period_ns: int,
    obs_pub: zenoh.Publisher | None,
    echo_pub: zenoh.Publisher | None,
) -> tuple[list[_Sent], list[_Sent]]:
    """Frames `indices` of the scene on an absolute schedule from now (all at once
    when period_ns is 0), to the service and/or the echo; with both and a
    period, each frame's echo half a period after it."""
    from replay.wire import encode_obs

    sent: list[_Sent] = []
    echoed: list[_Sent] = []
    t0 = time.monotonic_ns()
    first = scene.frame_id(0, indices[0]) if len(indices) else 0
    for index in indices:
        obs = scene.obs(0, index)
        due = t0 + (obs.frame - first) * period_ns
        if obs_pub is not None:
            if period_ns:
                _sleep_until(due)
            t = time.time_ns()
            payload = encode_obs(obs, t)
            obs_pub.put(payload)
            sent.append(_Sent(obs.frame, t, len(payload)))
        if echo_pub is not None:
            if period_ns:
                _sleep_until(due + (period_ns // 2 if obs_pub is not None else 0))
            t = time.time_ns()
            payload = encode_obs(obs, t)
            echo_pub.put(payload)
            echoed.append(_Sent(obs.frame, t, len(payload)))
    return sent, echoed


def _wait_matching(publisher: zenoh.Publisher, what: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status: object = publisher.matching_status
        if bool(getattr(status, "matching", status)):
            return
        time.sleep(0.02)
    raise RuntimeError(f"{what}: no subscriber matched within {timeout_s:g} s")


# -------------------------------------------------------------------- statistics


def _ratio(a: float | int | None, b: float | int | None) -> float | None:
    return None if a is None or b is None or b <= 0 else float(a) / float(b)


def _analyse(
    config: LatencyConfig,
    scene: ReplayScene,
    sent: list[_Sent],
    echo_sent: list[_Sent],
    probe: _Probe,
    measured_from: int,
    status: dict[str, Any] | None,
    echo_status: dict[str, Any] | None,
    timings: dict[str, float],
) -> dict[str, Any]:
    from replay.wire import decode_obs, decode_pred

    send_times = [s.t_send_ns for s in sent]
    frame_ids = [s.frame for s in sent]
    t_send_of = {s.frame: s.t_send_ns for s in sent}
    e2e: list[float] = []
    transit_in: list[float] = []
    transit_out: list[float] = []
    age_frames: list[int] = []
    age_ms: list[float] = []
    stages: dict[str, list[float]] = {}
    sources: dict[str, list[int]] = {s: [] for s in ("e2e", "plan", "cv")}
    predicted: set[int] = set()
    for t_r, payload in probe.preds:
        pred = decode_pred(payload)
        predicted.add(pred.frame)
        if pred.frame < measured_from:
            continue
        e2e.append((t_r - pred.t_send_ns) / _NS_PER_MS)
        transit_in.append((pred.t_recv_ns - pred.t_send_ns) / _NS_PER_MS)
        transit_out.append((t_r - pred.t_pub_ns) / _NS_PER_MS)
        for name, value in pred.stages_ms.items():
            stages.setdefault(name, []).append(value)
        by_source: Counter[str] = Counter(pred.sources)
        for name, values in sources.items():
            values.append(by_source[name])
        newest = bisect.bisect_right(send_times, t_r) - 1
        if newest >= 0:
            age_frames.append(frame_ids[newest] - pred.frame)
            age_ms.append((send_times[newest] - t_send_of.get(pred.frame, t_r)) / _NS_PER_MS)
    echo_ms = []
    for t_r, payload in probe.echoes:
        obs = decode_obs(payload)
        if obs.frame >= measured_from:
            echo_ms.append((t_r - obs.t_send_ns) / _NS_PER_MS)
    measured_sent = [s for s in sent if s.frame >= measured_from]
    measured_echo = [s for s in echo_sent if s.frame >= measured_from]
    frames_in = None if status is None else status["frames_in"]
    rejected = {} if status is None else dict(status["rejected"])
    e2e_stats, echo_stats = percentiles(e2e), percentiles(echo_ms)
    stage_stats = {
        name: percentiles(stages[name]) for name in (*STAGES, *sorted(stages)) if name in stages
    }
    age = {"frames": percentiles(age_frames), "ms": percentiles(age_ms)}
    counts = {
        "frames_sent": len(sent),
        "frames_sent_measured": len(measured_sent),
        "frames_in": frames_in,
        "frames_predicted": None if status is None else status["frames_predicted"],
        "frames_skipped": None if status is None else status["frames_skipped"],
        "rejected": rejected,
        "internal_errors": None if status is None else status["counters"].get("internal_errors", 0),
        "unprocessed_at_exit": None
        if status is None
        else status["counters"].get("unprocessed_at_exit", 0),
        "preds_received": len(probe.preds),
        "preds_received_measured": len(e2e),
        "sent_frames_not_predicted": len(set(frame_ids) - predicted),
        "echo_sent": len(measured_echo),
        "echo_received": len(echo_ms),
        "echoed_by_child": None if echo_status is None else echo_status.get("echoed"),
    }
    ratio_p50 = _ratio(e2e_stats["p50"], echo_stats["p50"])
    ratio_p99 = _ratio(e2e_stats["p99"], echo_stats["p99"])
    no_loss = frames_in is not None and frames_in == len(sent)
    age_max = age["frames"]["max"]
    targets = {
        "p50_ratio": {
            "target": TARGET_P50_RATIO,
            "value": ratio_p50,
            "met": ratio_p50 is not None and ratio_p50 <= TARGET_P50_RATIO,
        },
        "p99_ratio": {
            "target": TARGET_P99_RATIO,
            "value": ratio_p99,
            "met": ratio_p99 is not None and ratio_p99 <= TARGET_P99_RATIO,
        },
        "p99_ms": {
            "target": TARGET_P99_MS,
            "value": e2e_stats["p99"],
            "met": e2e_stats["p99"] is not None and e2e_stats["p99"] <= TARGET_P99_MS,
        },
        "age_frames": {
            "target": TARGET_AGE_FRAMES,
            "value": age_max,
            "met": age_max is not None and age_max < TARGET_AGE_FRAMES,
        },
        "no_observation_lost": {"target": True, "value": no_loss, "met": no_loss},
    }
    per_frame = [len(scene.obs(0, i)) for i in range(len(scene))]
    payload_bytes = [s.nbytes for s in measured_sent] or [s.nbytes for s in sent]
    return {
        "version": 1,
        "kind": "latency",
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        "scene": {
            "agents_per_frame": {"min": int(min(per_frame)), "max": int(max(per_frame))},
            "pieces": len(scene.tracks),
            "routes": len(scene.road_map.routes),
            "frames_lead_in": config.lead_in_frames,
            "frames_measured": config.measured_frames,
            "payload_bytes_p50": float(np.median(payload_bytes)) if payload_bytes else None,
        },
        "e2e_ms": e2e_stats,
        "echo_ms": echo_stats,
        "ratio": {"p50": ratio_p50, "p99": ratio_p99},
        "stages_ms": {
            "obs_transit": percentiles(transit_in),
            **stage_stats,
            "pred_transit": percentiles(transit_out),
        },
        "age_of_newest_prediction": age,
        "agents_by_source": {name: percentiles(v) for name, v in sources.items()},
        "counts": counts,
        "throughput": _throughput(len(measured_sent), timings),
        "targets": targets,
        "timings_s": timings,
        "service_status": status,
        "samples": {
            "e2e_ms": [round(v, 4) for v in e2e],
            "echo_ms": [round(v, 4) for v in echo_ms],
        },
    }


def _throughput(frames: int, timings: dict[str, float]) -> dict[str, float | None]:
    """How fast the measured frames went out, and were served: sent until the
    last one's prediction was received."""
    send, drain = timings.get("send"), timings.get("drain")
    return {
        "send_s": send,
        "send_to_last_prediction_s": None if send is None or drain is None else send + drain,
        "frames_per_s_sent": None if not send else frames / send,
        "frames_per_s_served": None if send is None or not drain else frames / (send + drain),
    }


# --------------------------------------------------------------------------- run


def run_latency(config: LatencyConfig, log: TextIO | None = sys.stderr) -> dict[str, Any]:
    """One latency run (module docstring): the result as a JSON-able dict; with
    `config.out`, also written there as JSON and a PNG (`result["files"]`)."""
    from replay.wire import encode_map, keys

    started = time.perf_counter()

    def say(text: str) -> None:
        if log is not None:
            print(f"latency: {text} ({time.perf_counter() - started:.1f} s)", file=log, flush=True)

    if not config.models_dir.exists():
        from service.models import ensure_models

        ensure_models(config.models_dir, config.work_dir, log=log)
    lead, measured = config.lead_in_frames, config.measured_frames
    scene = latency_scene(config.agents, lead + measured, config.seed)
    say(f"scene of {config.agents} agents x {lead + measured} frames, {len(scene.tracks)} pieces")
    scene_keys = keys("hp", scene.name)
    echo_in, echo_out = f"{ECHO_PREFIX}/in", f"{ECHO_PREFIX}/out"
    port = free_port()
    session = zenoh.open(loopback_config(port, listen=True))
    probe = _Probe()
    ctx = multiprocessing.get_context("spawn")
    children: list[_Child] = []
    entities: list[Any] = []
    status: dict[str, Any] | None = None
    echo_status: dict[str, Any] | None = None
    sent: list[_Sent] = []
    echo_sent: list[_Sent] = []
    timings: dict[str, float] = {}
    try:
        entities.append(session.declare_subscriber(scene_keys.pred, probe.on_pred))
        entities.append(session.declare_subscriber(echo_out, probe.on_echo))
        map_payload = encode_map(scene.map_frame())

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(scene_keys.map, map_payload)
            except zenoh.ZError:  # the querier went away
                pass

        entities.append(session.declare_queryable(scene_keys.map, on_query, complete=True))
        settings = {
            "prefix": "hp",
            "instance": f"latency-{os.getpid()}",
            "scenes": scene.name,
            "detector": config.detector,
            "policy": config.policy,
            # every prediction reaches the probe (DROP may lose one on a loaded
            # machine); the latency is the same while Zenoh's queue has room
            "block_when_congested": True,
        }
        service = _start(
            ctx,
            "latency-service",
            _service_main,
            port,
            str(config.models_dir),
            settings,
            config.planner_agents,
            config.torch_threads,
            log is None,
        )
        children.append(service)
        echo = _start(ctx, "latency-echo", _echo_main, port, echo_in, echo_out)
        children.append(echo)
        echo.expect("ready", config.ready_timeout_s)
        service.expect("ready", config.ready_timeout_s)
        timings["start"] = time.perf_counter() - started
        say("service and echo ready")
        # BLOCK in every mode: it only holds the sender while Zenoh's queue is full,
        # which the service's callback (it queues and returns) empties at once; DROP
        # also loses a frame when the queue is briefly unavailable on a loaded machine
        congestion = zenoh.CongestionControl.BLOCK
        reliable = zenoh.Reliability.RELIABLE
        obs_pub = session.declare_publisher(
            scene_keys.obs, congestion_control=congestion, reliability=reliable
        )
        echo_pub = session.declare_publisher(
            echo_in, congestion_control=congestion, reliability=reliable
        )
        map_pub = session.declare_publisher(
            scene_keys.map, congestion_control=zenoh.CongestionControl.BLOCK, reliability=reliable
        )
        entities += [obs_pub, echo_pub, map_pub]
        _wait_matching(obs_pub, "service", 10.0)
        _wait_matching(echo_pub, "echo", 10.0)
        map_pub.put(map_payload)

        period = round(FRAME_PERIOD_MS * _NS_PER_MS / (config.speed or 1.0))
        if lead:
            s, e = _send(scene, range(lead), period, obs_pub, echo_pub)
            sent += s
            echo_sent += e
            if not probe.wait_for_frame(sent[-1].frame, config.drain_timeout_s):
                say("the lead-in's last frame was not predicted in time; measuring anyway")
        timings["lead_in"] = time.perf_counter() - started - timings["start"]
        say(f"lead-in done ({lead} frames); measuring {measured} frames")
        t_measure = time.perf_counter()
        frames = range(lead, lead + measured)
        if config.speed > 0:
            s, e = _send(scene, frames, period, obs_pub, echo_pub)
            sent += s
            echo_sent += e
        else:
            s, _ = _send(scene, frames, 0, obs_pub, None)
            sent += s
        timings["send"] = time.perf_counter() - t_measure
        drained = probe.wait_for_frame(sent[-1].frame, config.drain_timeout_s)
        timings["drain"] = time.perf_counter() - t_measure - timings["send"]
        if not drained:
            say(f"the last frame was not predicted within {config.drain_timeout_s:g} s")
        if config.speed == 0:
            echo_frames = range(lead, lead + min(measured, ECHO_FRAMES_AT_SPEED_0))
            _, e = _send(scene, echo_frames, FRAME_PERIOD_MS * _NS_PER_MS, None, echo_pub)
            echo_sent += e
        deadline = time.monotonic() + 2.0
        while len(probe.echoes) < len(echo_sent) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)
        status = service.finish(30.0)
        echo_status = echo.finish(10.0)
        children = []
    finally:
        for child in children:
            child.finish(5.0)
        for entity in entities:
            entity.undeclare()
        session.close()
    measured_from = scene.frame_id(0, lead) if lead < len(scene) else 0
    result = _analyse(
        config, scene, sent, echo_sent, probe, measured_from, status, echo_status, timings
    )
    if config.out is not None:
        result["files"] = write_outputs(result, config.out, config.stem)
    say("done")
    return result


# ----------------------------------------------------------------------- output


def _ms(value: float | int | None, width: int = 8) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}.2f}"


def format_table(result: dict[str, Any]) -> str:
    """The printed summary of a result."""
    c, counts = result["config"], result["counts"]
    speed = "as fast as possible" if c["speed"] == 0 else f"{10 * c['speed']:g} Hz"
    lines = [
        f"latency: {c['agents']} agents at {speed} for {c['seconds']:g} s "
        f"(+{c['lead_in_s']:g} s lead-in, not measured), policy {c['policy']} ({c['detector']}), "
        f"{c['planner_agents']} agents held on the planner; "
        f"obs payload {result['scene']['payload_bytes_p50'] or 0:.0f} B",
        f"  {'ms':<22}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}{'n':>7}",
    ]
    for label, stats in (("end to end", result["e2e_ms"]), ("bare zenoh echo", result["echo_ms"])):
        lines.append(
            f"  {label:<22}{_ms(stats['p50'])}{_ms(stats['p90'])}{_ms(stats['p99'])}"
            f"{_ms(stats['max'])}{stats['n']:>7}"
        )
    r = result["ratio"]
    lines.append(f"  {'e2e / echo':<22}{_ratio_text(r['p50'])}{'':>8}{_ratio_text(r['p99'])}")
    lines.append(f"  stages (ms){'':<11}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}")
    labels = {
        "obs_transit": "obs send -> receive",
        "service": "service recv -> pub",
        "pred_transit": "pred encode + transit",
        "queue": "queue (recv -> start)",
    }
    for name, stats in result["stages_ms"].items():
        lines.append(
            f"    {labels.get(name, name):<20}{_ms(stats['p50'])}{_ms(stats['p90'])}"
            f"{_ms(stats['p99'])}{_ms(stats['max'])}"
        )
    by_source = result["agents_by_source"]
    lines.append(
        "  agents per prediction: "
        + ", ".join(
            f"{name} p50 {_count(s['p50'])} (max {_count(s['max'])})"
            for name, s in by_source.items()
        )
    )
    lines.append(
        f"  frames: sent {counts['frames_sent']}, received by the service "
        f"{_count(counts['frames_in'])}, predicted {_count(counts['frames_predicted'])}, "
        f"skipped {_count(counts['frames_skipped'])}, rejected "
        f"{counts['rejected'] or 'none'}, internal errors {_count(counts['internal_errors'])}; "
        f"predictions received {counts['preds_received']}; "
        f"echoes {counts['echo_received']}/{counts['echo_sent']}"
    )
    rate = result["throughput"]
    if c["speed"] == 0 and rate["send_to_last_prediction_s"] is not None:
        lines.append(
            f"  {counts['frames_sent_measured']} frames sent in {rate['send_s']:.3f} s "
            f"({rate['frames_per_s_sent']:.0f}/s); the last one predicted "
            f"{rate['send_to_last_prediction_s']:.2f} s after the first was sent: "
            f"{rate['frames_per_s_served']:.0f} frames/s through the service"
        )
    age = result["age_of_newest_prediction"]
    lines.append(
        f"  age of the newest prediction (frames): p50 {_count(age['frames']['p50'])}, "
        f"p99 {_count(age['frames']['p99'])}, max {_count(age['frames']['max'])}; "
        f"(send time, ms) p99 {_ms(age['ms']['p99'], 0)}, max {_ms(age['ms']['max'], 0)}"
    )
    t = result["targets"]
    lines.append(
        "  targets (benchmark): "
        + "; ".join(
            f"{text} {'met' if t[key]['met'] else 'NOT met'}"
            for key, text in (
                ("p50_ratio", f"p50 <= {TARGET_P50_RATIO:g}x echo"),
                ("p99_ratio", f"p99 <= {TARGET_P99_RATIO:g}x echo"),
                ("p99_ms", f"p99 <= {TARGET_P99_MS:g} ms"),
                ("age_frames", f"age < {TARGET_AGE_FRAMES} frames"),
                ("no_observation_lost", "no observation lost"),
            )
        )
    )
    for name in result.get("files", []):
        lines.append(f"  wrote {name}")
    return "\n".join(lines)


def _ratio_text(value: float | None) -> str:
    return f"{'-':>8}" if value is None else f"{value:7.2f}x"


def _count(value: float | int | None) -> str:
    return "-" if value is None else f"{value:g}"


def json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON: {type(value).__name__}")


def write_outputs(result: dict[str, Any], out: Path, stem: str) -> list[str]:
    """OUT/STEM.json and OUT/STEM.png, each written under a temporary name and
    renamed; returns their paths."""
    from replay.maps import atomic_write_text

    json_path, png_path = out / f"{stem}.json", out / f"{stem}.png"
    _write_png(result, png_path)
    doc = dict(result, files=[str(json_path), str(png_path)])
    atomic_write_text(json_path, json.dumps(doc, indent=1, default=json_default) + "\n")
    return [str(json_path), str(png_path)]


def _write_png(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from service.figures import save_png

    e2e = np.asarray(result["samples"]["e2e_ms"], float)
    echo = np.asarray(result["samples"]["echo_ms"], float)
    fig, (ax, bars) = plt.subplots(1, 2, figsize=(11, 4.2), width_ratios=(3, 2))
    values = np.r_[e2e, echo]
    values = values[values > 0]
    if values.size:
        bins = np.geomspace(values.min() * 0.9, values.max() * 1.1, 60)
        for sample, colour, label, key in (
            (e2e, "#f28e2b", "end to end", "e2e_ms"),
            (echo, "#4e79a7", "bare Zenoh echo", "echo_ms"),
        ):
            stats = result[key]
            ax.hist(
                sample[sample > 0],
                bins=bins,
                histtype="step",
                lw=1.5,
                color=colour,
                label=f"{label}: p50 {_ms(stats['p50'], 0)}, p99 {_ms(stats['p99'], 0)} ms",
            )
            for q, style in (("p50", "--"), ("p99", ":")):
                if stats[q] is not None:
                    ax.axvline(stats[q], color=colour, ls=style, lw=1)
        ax.set_xscale("log")
    c = result["config"]
    ax.set_xlabel("latency (ms), obs send -> receipt")
    ax.set_ylabel("frames")
    ax.set_title(
        f"{c['agents']} agents, speed {c['speed']:g}, {c['planner_agents']} on the planner"
    )
    ax.legend(fontsize=8)
    names = list(result["stages_ms"])
    p50 = [result["stages_ms"][n]["p50"] or 0.0 for n in names]
    p99 = [result["stages_ms"][n]["p99"] or 0.0 for n in names]
    y = np.arange(len(names))
    bars.barh(y + 0.2, p99, height=0.4, color="#bab0ac", label="p99")
    bars.barh(y - 0.2, p50, height=0.4, color="#59a14f", label="p50")
    bars.set_yticks(y, names, fontsize=8)
    bars.invert_yaxis()
    bars.set_xlabel("ms")
    bars.set_title("per stage")
    bars.legend(fontsize=8)
    fig.tight_layout()
    try:
        save_png(fig, path)
    finally:
        plt.close(fig)
