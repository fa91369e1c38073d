"""One live run: track files replayed into `hybrid-predict serve`, as in production.

`run_live(LiveRun(...))`
1. starts `hybrid-predict serve` in its own process on a free loopback Zenoh
   port, with the run's models and policy, writing OUT/decisions.msgpack (and
   OUT/serve.rrd with `rerun`); its stderr goes to OUT/serve.log;
2. waits for the service's liveliness token (it subscribes before declaring it;
   `run_lives` starts several runs' services at once and waits for all);
3. replays each stream's track file (its map beside it, or `map_path`) at
   SPEED x 10 Hz with ground truth, side by side as scenes of their own (one
   replay.stream.publisher.ReplayPublisher each, as `hybrid-predict replay
   FILE...` does), with the publisher's `noise` (mean, std per coordinate,
   seeded; truth stays clean), while probing what goes over the wire: every obs
   message the service receives (what it observed, against the recording) and
   every prediction (end-to-end latency, obs sent -> prediction received);
4. waits a second for the last predictions, stops serve with SIGTERM (it
   finishes the frame in hand and closes the log) and checks its exit status.

The result names the decision log and, per stream, the replay's stats, the
latency percentiles and `observed`: the distance between the positions (and
velocities) the obs messages carried and the recorded ones, per agent-frame (0
without noise, up to float32 rounding). `service.offline.evaluate` scores the
log against the files. A stale log in OUT is removed first, so a run that fails
leaves none behind.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np
import zenoh

from replay.stream.publisher import ReplayPublisher, ReplayStats
from replay.stream.scene import ReplayScene
from replay.stream.wire import check_name, decode_obs, decode_pred, status_key
from service.console import Console
from service.policy import Policy
from service.stats import percentiles
from service.zenoh_session import free_port, loopback_config

SERVE_START_TIMEOUT_S: Final = 120.0
SERVE_STOP_TIMEOUT_S: Final = 120.0
LAST_PREDICTIONS_S: Final = 1.0  # after the last frame, before SIGTERM
WAIT_FOR_SUBSCRIBER_S: Final = 30.0
INSTANCE: Final = "live"


@dataclass(frozen=True)
class LiveStream:
    """One replayed scene: `scene` its wire name, `noise` (mean, std) metres per
    coordinate (None: none), `map_path` a lanelet2 map for a recording without one."""

    tracks: Path
    scene: str
    map_path: Path | None = None
    noise: tuple[float, float] | None = None
    noise_seed: int = 0

    def __post_init__(self) -> None:
        check_name(self.scene)
        if self.noise is not None:
            mean, std = self.noise
            if not (np.isfinite(mean) and np.isfinite(std) and std >= 0):
                raise ValueError(f"noise must be MEAN,STD with STD >= 0, finite, got {self.noise}")


@dataclass(frozen=True)
class LiveRun:
    """Which streams to replay into which service (module docstring)."""

    models_dir: Path
    streams: tuple[LiveStream, ...]
    out_dir: Path
    policy: Policy = Policy.HYBRID
    speed: float = 2.0
    rerun: bool = False
    route_priors: tuple[Path, ...] = ()  # serve --route-prior (replay.routes.prior)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"replay speed must be > 0 (x 10 Hz), got {self.speed:g}")
        names = [s.scene for s in self.streams]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"a live run needs streams with distinct scene names, got {names}")


@dataclass(frozen=True)
class StreamResult:
    """What one stream of a run sent and what the service was seen to get."""

    scene: str
    replay: ReplayStats
    latency_ms: dict[str, float | int | None]
    predictions_received: int
    observed: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "scene": self.scene,
            "frames_sent": self.replay.frames_sent,
            "replay": self.replay.summary(),
            "latency_ms": self.latency_ms,
            "predictions_received": self.predictions_received,
            "observed": self.observed,
        }


@dataclass(frozen=True)
class LiveResult:
    """What a run produced and measured (module docstring)."""

    decisions: Path
    recording: Path | None
    serve_log: Path
    streams: tuple[StreamResult, ...]
    serve_summary: str
    seconds: float

    def to_json(self) -> dict[str, Any]:
        return {
            "decisions": str(self.decisions),
            "recording": None if self.recording is None else str(self.recording),
            "serve_log": str(self.serve_log),
            "streams": [s.to_json() for s in self.streams],
            "serve": self.serve_summary,
            "seconds": self.seconds,
        }


def load_scene(stream: LiveStream) -> ReplayScene:
    """The scene `hybrid-predict replay TRACKS [--map MAP] --scene NAME` publishes."""
    from replay.maps import load_map
    from replay.sources import load_source
    from replay.stream.scene import scene_from_source

    road_map = None if stream.map_path is None else load_map(stream.map_path)
    return scene_from_source(load_source(stream.tracks, road_map=road_map), stream.scene)


def observed_error(scene: ReplayScene, payloads: Sequence[bytes]) -> dict[str, Any]:
    """Per agent-frame, how far the obs messages' positions (m) and velocities
    (m/s) lie from the recording's (module docstring)."""
    position: list[np.ndarray] = [np.empty(0)]
    velocity: list[np.ndarray] = [np.empty(0)]
    for payload in payloads:
        seen = decode_obs(payload)
        clean = scene.obs(0, seen.frame - scene.first_frame)
        position.append(np.linalg.norm(seen.xy_m - clean.xy_m, axis=1))
        velocity.append(np.linalg.norm(seen.velocity_mps - clean.velocity_mps, axis=1))
    return {
        "frames": len(payloads),
        "position_m": percentiles(np.concatenate(position)),
        "velocity_mps": percentiles(np.concatenate(velocity)),
    }


class _Probe:
    """The obs messages and prediction latencies of one scene, from the wire."""

    def __init__(self, session: zenoh.Session, scene: str) -> None:
        self.obs: list[bytes] = []
        self.latency_ms: list[float] = []
        self._subscribers = [
            session.declare_subscriber(f"hp/{scene}/obs", self._on_obs),
            session.declare_subscriber(f"hp/{scene}/pred", self._on_pred),
        ]

    def _on_obs(self, sample: zenoh.Sample) -> None:
        self.obs.append(sample.payload.to_bytes())

    def _on_pred(self, sample: zenoh.Sample) -> None:
        received = time.time_ns()
        sent = decode_pred(sample.payload.to_bytes()).t_send_ns
        self.latency_ms.append((received - sent) / 1e6)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def _serve_command(run: LiveRun, port: int, decisions: Path, rrd: Path | None) -> list[str]:
    command = [
        *(sys.executable, "-m", "service.cli", "serve"),
        *("--models", str(run.models_dir), "--decision-log", str(decisions)),
        *("--instance", INSTANCE, "--policy", Policy(run.policy).value),
        *("--listen", f"tcp/127.0.0.1:{port}"),
    ]
    for prior in run.route_priors:
        command += ["--route-prior", str(prior)]
    return command + ([] if rrd is None else ["--rerun-save", str(rrd)])


class _Service:
    """One run's serve process, started on construction, with a session to it;
    `replay` replays the run's streams into it and stops it, `close` kills it
    if it still runs."""

    def __init__(self, run: LiveRun, port: int) -> None:
        if not (run.models_dir / "manifest.json").is_file():
            raise ValueError(f"{run.models_dir}: not a models folder (no manifest.json)")
        self.run = run
        self.scenes = [load_scene(stream) for stream in run.streams]
        run.out_dir.mkdir(parents=True, exist_ok=True)
        self.decisions = run.out_dir / "decisions.msgpack"
        self.serve_log = run.out_dir / "serve.log"
        self.rrd = run.out_dir / "serve.rrd" if run.rerun else None
        self.decisions.unlink(missing_ok=True)
        self.started = time.perf_counter()
        self._err = self.serve_log.open("w")
        command = _serve_command(run, port, self.decisions, self.rrd)
        self.process = subprocess.Popen(command, stderr=self._err, stdout=subprocess.DEVNULL)
        self.session: zenoh.Session | None = None
        self.up = threading.Event()
        try:
            self.session = zenoh.open(loopback_config(port, listen=False))
            self._token = self.session.liveliness().declare_subscriber(
                status_key("hp", INSTANCE), lambda s: self.up.set(), history=True
            )
        except BaseException:
            self.close()
            raise

    def wait_until_up(self) -> None:
        if not self.up.wait(SERVE_START_TIMEOUT_S):
            raise RuntimeError(
                f"serve did not come up within {SERVE_START_TIMEOUT_S:g} s (see {self.serve_log})"
            )

    def replay(self, console: Console) -> LiveResult:
        """Replay the streams side by side with the probes on, wait for the last
        predictions, stop serve (module docstring)."""
        assert self.session is not None
        self.wait_until_up()
        streams = _replay(self.run, self.scenes, self.session, console)
        self._token.undeclare()
        self.session.close()
        self.session = None
        self.process.send_signal(signal.SIGTERM)
        self.process.wait(SERVE_STOP_TIMEOUT_S)
        self._err.close()
        lines = self.serve_log.read_text().strip().splitlines()
        if self.process.returncode != 0:
            tail = "\n".join(lines[-20:])
            raise RuntimeError(
                f"serve exited with {self.process.returncode} ({self.serve_log}):\n{tail}"
            )
        for stream in streams:
            console.say(stream.replay.summary())
        return LiveResult(
            decisions=self.decisions,
            recording=self.rrd,
            serve_log=self.serve_log,
            streams=tuple(streams),
            serve_summary=lines[-1] if lines else "",
            seconds=round(time.perf_counter() - self.started, 1),
        )

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        if self.session is not None:
            self.session.close()
            self.session = None
        self._err.close()


def _replay(
    run: LiveRun, scenes: Sequence[ReplayScene], session: zenoh.Session, console: Console
) -> list[StreamResult]:
    """Replay the scenes side by side with the probes on, then wait for the
    last predictions."""
    publishers = [
        ReplayPublisher(
            session, scene, speed=run.speed, truth=True, noise=s.noise, noise_seed=s.noise_seed
        )
        for s, scene in zip(run.streams, scenes)
    ]
    probes = [_Probe(session, scene.name) for scene in scenes]
    names = ", ".join(scene.name for scene in scenes)
    console.say(f"{Policy(run.policy).value} service up; replaying {names} at {run.speed:g}x")
    failures: list[str] = []

    def work(publisher: ReplayPublisher) -> None:
        try:
            publisher.run(wait_for_subscriber_s=WAIT_FOR_SUBSCRIBER_S)
        except Exception as exc:  # raised below, in the caller's thread
            failures.append(f"{publisher.scene.name}: {type(exc).__name__}: {exc}")

    threads = [threading.Thread(target=work, args=(p,), daemon=True) for p in publishers]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    time.sleep(LAST_PREDICTIONS_S)
    for probe in probes:
        probe.close()
    if failures:
        raise RuntimeError("replay failed: " + "; ".join(failures))
    return [
        StreamResult(
            scene.name,
            publisher.stats,
            percentiles(probe.latency_ms),
            len(probe.latency_ms),
            observed_error(scene, probe.obs),
        )
        for scene, publisher, probe in zip(scenes, publishers, probes)
    ]


def _free_ports(count: int) -> list[int]:
    ports: list[int] = []
    while len(ports) < count:
        port = free_port()
        if port not in ports:
            ports.append(port)
    return ports


def run_lives(
    runs: Sequence[LiveRun], log: TextIO | Console | None = sys.stderr
) -> list[LiveResult]:
    """Several runs (module docstring), their services started at once so that
    their start-ups (imports, models, the planner's warm-up) overlap; once every
    one is up they are replayed one after another, each stopped after its
    replay, so that no other service works while one is replayed. ValueError
    (or a track-file or map error) for a run that cannot start, RuntimeError
    when serve fails; every service is stopped either way."""
    console = Console.of(log, "live")
    services: list[_Service] = []
    try:
        for run, port in zip(runs, _free_ports(len(runs))):
            services.append(_Service(run, port))
        for service in services:
            service.wait_until_up()
        return [service.replay(console) for service in services]
    finally:
        for service in services:
            service.close()


def run_live(run: LiveRun, log: TextIO | Console | None = sys.stderr) -> LiveResult:
    """One run (module docstring, `run_lives`)."""
    return run_lives([run], log)[0]
