"""`hybrid-predict demo`: the main job on the embedded default, in one command.

1. make sure the service's models exist (trained on generated data on first use);
2. generate a roundabout scenario as an INTERACTION track file (with its map);
3. start `hybrid-predict serve` (its own process, as in production) on a
   loopback Zenoh endpoint, writing OUT/demo.rrd and OUT/decisions.msgpack;
4. replay the file at SPEED x 10 Hz with ground truth, probing every
   prediction's end-to-end latency (obs send -> prediction receipt);
5. stop the service with SIGTERM (it flushes the recording and the log);
6. evaluate the decision log against the file: ADE/FDE by source, switches,
   switch delay; print it all, and write OUT/demo.json.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import zenoh

from replay.files import atomic_write_text
from replay.stream.wire import status_key
from service.policy import Policy
from service.stats import percentiles
from service.zenoh_session import free_port, loopback_config


@dataclass(frozen=True)
class DemoConfig:
    out_dir: Path = Path("runs/demo")
    models_dir: Path = Path("runs/service-models")
    work_dir: Path = Path("runs")
    map_name: str = "roundabout"
    minutes: float = 1.5
    seed: int = 7
    speed: float = 2.0
    policy: Policy = Policy.HYBRID


def run_demo(config: DemoConfig, log: TextIO | None = sys.stderr) -> dict[str, Any]:
    from replay.sources import load_source
    from replay.stream.publisher import ReplayPublisher
    from replay.stream.scene import scene_from_source
    from replay.synth.dataset import RunFiles
    from replay.synth.scenario import ScenarioConfig
    from service.console import Console
    from service.offline.evaluate import evaluate, format_table, load_track_scene
    from service.offline.training import ensure_models

    console = Console(log, "demo")
    say = console.say

    out = config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    ensure_models(config.models_dir, config.work_dir, log=log)
    say(f"models ready in {config.models_dir}")
    from replay.synth.dataset import generate

    scenario = ScenarioConfig(config.map_name, config.minutes, config.seed)
    files = RunFiles.of(out / "scene", config.map_name, config.seed)
    if not files.tracks.exists():
        generate(scenario, out / "scene")
    scene_name = f"{config.map_name}-{config.seed}"
    scene = scene_from_source(load_source(files.tracks), scene_name)
    say(f"scenario {files.tracks}: {len(scene.tracks)} vehicles, {len(scene)} frames")

    rrd, decisions = out / "demo.rrd", out / "decisions.msgpack"
    port = free_port()
    instance = "demo"
    serve = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--models",
            str(config.models_dir),
            "--rerun-save",
            str(rrd),
            "--decision-log",
            str(decisions),
            "--instance",
            instance,
            "--policy",
            Policy(config.policy).value,
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    latency_ms: list[float] = []
    try:
        session = zenoh.open(loopback_config(port, listen=False))
        alive = threading.Event()
        token = session.liveliness().declare_subscriber(
            status_key("hp", instance), lambda s: alive.set(), history=True
        )

        def on_pred(sample: zenoh.Sample) -> None:
            received = time.time_ns()
            from replay.stream.wire import decode_pred

            latency_ms.append((received - decode_pred(sample.payload.to_bytes()).t_send_ns) / 1e6)

        probe = session.declare_subscriber(f"hp/{scene_name}/pred", on_pred)
        if not alive.wait(120.0):
            raise RuntimeError("the service did not come up within 120 s")
        say(f"service up; replaying at {config.speed:g}x")
        stats = ReplayPublisher(session, scene, speed=config.speed, truth=True).run(
            wait_for_subscriber_s=30.0
        )
        time.sleep(1.0)  # the last predictions
        serve.send_signal(signal.SIGTERM)
        _, serve_err = serve.communicate(timeout=120)
        probe.undeclare()
        token.undeclare()
        session.close()
    finally:
        if serve.poll() is None:
            serve.kill()
    if serve.returncode != 0:
        raise RuntimeError(f"serve exited with {serve.returncode}: {serve_err[-2000:]}")
    say(stats.summary())
    report = evaluate([decisions], [load_track_scene(files.tracks, scene_name)], None)
    result = {
        "scene": scene_name,
        "frames_sent": stats.frames_sent,
        "latency_ms": percentiles(latency_ms),
        "predictions_received": len(latency_ms),
        "serve": serve_err.strip().splitlines()[-1] if serve_err.strip() else "",
        "evaluation": report,
        "files": {"recording": str(rrd), "decisions": str(decisions), "tracks": str(files.tracks)},
        "seconds": round(console.elapsed_s(), 1),
    }
    atomic_write_text(out / "demo.json", json.dumps(result, indent=1, default=float) + "\n")
    result["table"] = format_table(report)
    return result


def format_demo(result: dict[str, Any]) -> str:
    lat = result["latency_ms"]
    log = result["evaluation"]["logs"][0]
    by_source = ", ".join(
        f"{name} {v['ade_m']:.2f} m ({100 * v['share']:.0f}% of agent-frames)"
        for name, v in log["by_source"].items()
        if v.get("ade_m") is not None
    )
    lines = [
        f"scene {result['scene']}: {result['frames_sent']} frames replayed, "
        f"{result['predictions_received']} predictions received",
        "end-to-end latency (obs sent -> prediction received), ms: "
        + ", ".join(
            f"{k} {lat[k]:.2f}" for k in ("p50", "p90", "p99", "max") if lat[k] is not None
        ),
        result["serve"],
        "",
        result["table"],
        f"ADE of what was published, by source: {by_source}",
        "",
        f"recording: {result['files']['recording']} (rerun {result['files']['recording']})",
        f"decision log: {result['files']['decisions']}; total {result['seconds']} s",
    ]
    return "\n".join(lines)
