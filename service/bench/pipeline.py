"""The service's per-frame pipeline in one process, no Zenoh: the same frames of
the latency scene (service.bench.latency_scene) run back to back and then again with
a pause between frames, as a service sees them at 10 Hz. The ratio shows how
much a frame costs more when caches and cores have gone cold in between.

Each pass starts from fresh tracks and detector state, runs `lead_in` frames
unmeasured (torch's first pass, cvxpy's compiles, full histories), then times
every stage of `Pipeline.predict` (its own clock) and the whole of observe +
predict; the planner solves after each frame as the daemon does, untimed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from service.bench.latency_scene import latency_scene
from service.daemon import SERVICE_PLANNER
from service.models import load_models
from service.pipeline import ROUTE_MODES, Pipeline, PipelineConfig
from service.policy import SwitchingConfig
from service.stats import percentiles


def _pass(
    models_dir: Path,
    scene: Any,
    lead_in: int,
    pause_s: float,
    planner_agents: int,
    route_modes: int,
) -> dict[str, Any]:
    from predictors.planning.planner import PlanningPredictor

    models = load_models(models_dir)
    pipeline = Pipeline(
        models.lstm,
        PlanningPredictor(SERVICE_PLANNER, models.planner.weights),
        models.detectors["cusum"],
        PipelineConfig(SwitchingConfig(force_plan_agents=planner_agents), route_modes=route_modes),
    )
    pipeline.warm_up()
    pipeline.set_map(scene.name, scene.road_map)
    stages: dict[str, list[float]] = {}
    for index in range(len(scene)):
        obs = scene.obs(0, index)
        started = time.perf_counter()
        result = pipeline.predict(obs, pipeline.observe(obs))
        frame_ms = (time.perf_counter() - started) * 1e3
        pipeline.plan_now(obs.scene)
        if index >= lead_in:
            for name, value in result.stages_ms.items():
                stages.setdefault(name, []).append(value)
            stages.setdefault("frame", []).append(frame_ms)
        if pause_s > 0:
            time.sleep(pause_s)
    return {name: percentiles(values) for name, values in stages.items()}


def bench_pipeline(
    models_dir: Path,
    agents: int = 50,
    frames: int = 100,
    pause_s: float = 0.1,
    planner_agents: int = 5,
    lead_in: int = 30,
    route_modes: int = ROUTE_MODES,
) -> dict[str, Any]:
    """Per-stage ms (p50 / p90 / p99 / max) back to back and with `pause_s`
    between frames, and the ratio of the frame's p50 and p99 (paused / back to
    back)."""
    if agents < 1 or frames < 1 or lead_in < 0 or not pause_s >= 0:
        raise ValueError("agents and frames must be >= 1, lead_in and pause_s >= 0")
    scene = latency_scene(agents, lead_in + frames)
    back_to_back = _pass(models_dir, scene, lead_in, 0.0, planner_agents, route_modes)
    paused = _pass(models_dir, scene, lead_in, pause_s, planner_agents, route_modes)

    def ratio(key: str) -> float:
        return float(paused["frame"][key]) / float(back_to_back["frame"][key])

    return {
        "agents": agents,
        "frames": frames,
        "pause_s": pause_s,
        "planner_agents": planner_agents,
        "back_to_back_ms": back_to_back,
        "paused_ms": paused,
        "paused_over_back_to_back": {"p50": ratio("p50"), "p99": ratio("p99")},
    }
