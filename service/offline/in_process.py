"""A live run's streams through the service's pipeline in this process: no Zenoh, no clock.

`run_in_process(LiveRun(...))` builds the pipeline `serve` builds (the run's
models and policy, the default detector and calibration: service.daemon),
gives it each stream's map as it arrives over the wire (encoded and decoded),
and feeds it the frames `hybrid-predict replay` would publish (the track file
as service.offline.live loads it, with the run's noise: replay.stream.noise),
each scene's frames in order, the scenes one after another. Each frame's plan
job is solved before the next frame (Pipeline.process), and without the
service planner's 20 ms limit per solve (its iteration caps stay): a planner
that is never late nor cut short. The decision log is the one `serve
--decision-log` writes, so `evaluate` and the shift tables read it as a live
run's.

What it leaves out is time: no frame is skipped under load, no plan comes in
late or stops at its time limit, and nothing depends on the machine's speed
(with the limit, two runs in one test process under load differed in the
eighth digit). Two versions of the code give the same logs up to their
timestamps wherever they decide alike, so the difference between them is the
code's; a live run of the same stream moved the merge's hybrid ADE by 0.03 m
between runs that decided alike (`shift --in-process`, README).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import TextIO

from replay.routes.prior import RoutePrior
from replay.stream.noise import NoisyFrames
from replay.stream.publisher import ReplayStats
from replay.stream.wire import decode_map, encode_map
from service.console import Console
from service.daemon import SERVICE_PLANNER, ServeConfig, decision_log_header, service_pipeline
from service.decision_log import DecisionLog, frame_record
from service.models import load_models
from service.offline.live import INSTANCE, LiveResult, LiveRun, StreamResult, load_scene


def run_in_process(run: LiveRun, log: TextIO | Console | None = sys.stderr) -> LiveResult:
    """The run's streams through the pipeline (module docstring); its decision
    log at OUT/decisions.msgpack (a stale one removed first)."""
    if run.rerun:
        raise ValueError("a run in process writes no Rerun recording")
    console = Console.of(log)
    started = time.perf_counter()
    run.out_dir.mkdir(parents=True, exist_ok=True)
    decisions = run.out_dir / "decisions.msgpack"
    decisions.unlink(missing_ok=True)
    models = load_models(run.models_dir)
    priors = tuple(RoutePrior.load(p) for p in run.route_priors)
    config = ServeConfig(policy=run.policy, instance=INSTANCE, route_priors=priors)
    pipeline = service_pipeline(models, config, replace(SERVICE_PLANNER, time_limit_s=0.0))
    sink = DecisionLog(decisions, decision_log_header(models, config))
    streams = []
    try:
        for stream in run.streams:
            scene = load_scene(stream)
            frames = NoisyFrames(scene, stream.noise, stream.noise_seed)
            pipeline.set_map(scene.name, decode_map(encode_map(scene.map_frame(0))).road_map)
            stats = ReplayStats(scene.name, 0)
            t0 = time.perf_counter()
            for index in range(len(scene)):
                obs = frames.obs(0, index)
                t_recv = time.time_ns()
                result = pipeline.process(obs)
                t_pub = time.time_ns()
                pred = result.pred_frame(t_recv, t_pub, dict(result.stages_ms))
                sink.frame(frame_record(obs, result, pred, t_pub))
                stats.frames_sent += 1
            stats.duration_s = time.perf_counter() - t0
            streams.append(StreamResult(scene.name, stats, {}, stats.frames_sent, {}))
            console.say(f"{run.policy.value} in process: {stats.summary()}")
    except BaseException:
        sink.abandon()
        raise
    sink.close()
    return LiveResult(
        decisions=decisions,
        recording=None,
        serve_log=decisions,
        streams=tuple(streams),
        serve_summary="in process",
        seconds=round(time.perf_counter() - started, 1),
    )


def run_all_in_process(
    runs: Sequence[LiveRun], log: TextIO | Console | None = sys.stderr
) -> list[LiveResult]:
    """`run_in_process` of each run, in turn (run_lives' signature)."""
    return [run_in_process(run, log) for run in runs]
