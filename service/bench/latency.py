"""End-to-end latency of the service against a bare Zenoh echo.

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
same time; at `speed 0` the frames go out as fast as the parent can send them
(a flood), the service keeping up by latest-wins (every observation updates
the tracks, only the newest is predicted), and the echo runs after the service
has drained, the same frames at 10 Hz (at most ECHO_FRAMES_AT_SPEED_0).
`throughput`: how long the measured frames took to send and until the last
one's prediction arrived.

The scene: `service.bench.latency_scene`.

Planner agents: `planner_agents` K > 0 keeps K agents on the planner
(ServeConfig.plan_agents: the lowest ids with a full history and a route,
replaced as they leave), the detector running as always. Agents whose detector
really fires join them; the result reports how many agents were on each source
per frame.

What is measured, and the output: `service.bench.latency_report`.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TextIO

import zenoh

from replay.types import FRAME_PERIOD_MS
from service.bench.latency_config import LatencyConfig
from service.bench.latency_report import NS_PER_MS, Sent, analyse, write_outputs
from service.bench.latency_scene import latency_scene
from service.console import Console
from service.zenoh_session import free_port, loopback_config

if TYPE_CHECKING:
    from replay.stream.scene import ReplayScene

ECHO_PREFIX: Final = "latency-echo"
ECHO_FRAMES_AT_SPEED_0: Final = 100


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
    # not daemonic: the service starts a planner process of its own, which a
    # daemonic process may not; run_latency finishes every child in a finally
    process = ctx.Process(target=target, args=(child, *args), name=name, daemon=False)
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
) -> tuple[list[Sent], list[Sent]]:
    """Frames `indices` of the scene on an absolute schedule from now (all at once
    when period_ns is 0), to the service and/or the echo; with both and a
    period, each frame's echo half a period after it."""
    from replay.stream.wire import encode_obs

    sent: list[Sent] = []
    echoed: list[Sent] = []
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
            sent.append(Sent(obs.frame, t, len(payload)))
        if echo_pub is not None:
            if period_ns:
                _sleep_until(due + (period_ns // 2 if obs_pub is not None else 0))
            t = time.time_ns()
            payload = encode_obs(obs, t)
            echo_pub.put(payload)
            echoed.append(Sent(obs.frame, t, len(payload)))
    return sent, echoed


def _wait_matching(publisher: zenoh.Publisher, what: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status: object = publisher.matching_status
        if bool(getattr(status, "matching", status)):
            return
        time.sleep(0.02)
    raise RuntimeError(f"{what}: no subscriber matched within {timeout_s:g} s")


# --------------------------------------------------------------------------- run


def run_latency(config: LatencyConfig, log: TextIO | None = sys.stderr) -> dict[str, Any]:
    """One latency run (module docstring): the result as a JSON-able dict; with
    `config.out`, also written there as JSON and a PNG (`result["files"]`)."""
    from replay.stream.wire import encode_map, keys

    console = Console(log, "latency")
    say = console.say

    if not config.models_dir.exists():
        from service.offline.first_use import ensure_models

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
    sent: list[Sent] = []
    echo_sent: list[Sent] = []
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
            "detector": config.detector.value,
            "policy": config.policy.value,
            # every prediction reaches the probe (DROP may lose one on a loaded
            # machine); the latency is the same while Zenoh's queue has room
            "block_when_congested": True,
            "route_modes": config.route_modes,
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
        timings["start"] = console.elapsed_s()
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

        period = round(FRAME_PERIOD_MS * NS_PER_MS / (config.speed or 1.0))
        if lead:
            s, e = _send(scene, range(lead), period, obs_pub, echo_pub)
            sent += s
            echo_sent += e
            if not probe.wait_for_frame(sent[-1].frame, config.drain_timeout_s):
                say("the lead-in's last frame was not predicted in time; measuring anyway")
        timings["lead_in"] = console.elapsed_s() - timings["start"]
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
            _, e = _send(scene, echo_frames, FRAME_PERIOD_MS * NS_PER_MS, None, echo_pub)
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
    result = analyse(
        config,
        scene,
        sent,
        echo_sent,
        probe.preds,
        probe.echoes,
        measured_from,
        status,
        echo_status,
        timings,
    )
    if config.out is not None:
        result["files"] = write_outputs(result, config.out, config.stem)
    say("done")
    return result
