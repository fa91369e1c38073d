"""Rerun logging benchmark: the cost of `RerunLog.log_frame` per frame, on
synthetic frames (agents driving straight lines, each with an e2e prediction,
one in five with a plan, truth, scores and four stages' latency)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from replay.types import FUTURE_FRAMES, AgentType
from service.rerun_log import FrameLog, RerunLog


def synthetic_frames(
    agents: int = 50,
    frames: int = 200,
    scene: str = "bench",
    seed: int = 0,
    history: int = 10,
    future: int = FUTURE_FRAMES,
) -> list[FrameLog]:
    """Frames of agents driving straight lines with an e2e prediction each, a plan
    for one agent in five, truth, scores and four stages' latency (for the
    benchmark and the tests)."""
    rng = np.random.default_rng(seed)
    ids = np.arange(agents) + 1
    start = rng.uniform(-50, 50, size=(agents, 2))
    vel = rng.uniform(-8, 8, size=(agents, 2))
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    types = tuple(
        [AgentType.CAR.value, AgentType.TRUCK.value, AgentType.PEDESTRIAN.value][i % 3]
        for i in range(agents)
    )
    length = np.where(np.arange(agents) % 7 == 0, 0.0, 4.5)
    width = np.where(np.arange(agents) % 7 == 0, 0.0, 1.8)
    steps = np.arange(1, future + 1)[None, :, None] * 0.1
    past = np.arange(-history + 1, 1)[None, :, None] * 0.1
    planned = np.arange(agents) % 5 == 0
    out = []
    for k in range(frames):
        t = 0.1 * (k + 1)
        xy = start + vel * t
        hist = xy[:, None] + vel[:, None] * past
        hist[: agents // 4, : history // 2] = np.nan
        mean = xy[:, None] + vel[:, None] * steps
        std = 0.2 + 0.1 * np.broadcast_to(steps * 10, mean.shape)
        plan = np.where(planned[:, None, None], mean + 0.3, np.nan)
        score = rng.normal(size=agents)
        out.append(
            FrameLog(
                scene=scene,
                frame=k + 1,
                time_s=t,
                agent_ids=ids,
                agent_types=types,
                xy_m=xy,
                yaw_rad=yaw,
                length_m=length,
                width_m=width,
                history_xy_m=hist,
                source=tuple("plan" if p else "e2e" for p in planned),
                e2e_mean_xy_m=mean,
                e2e_std_xy_m=std,
                plan_mean_xy_m=plan,
                plan_std_xy_m=np.where(planned[:, None, None], std, np.nan),
                score=score,
                switch_events=("agent 1 -> plan (score 7.3)",) if k == frames // 2 else (),
                stages_ms={"validate": 0.1, "tracks": 0.5, "lstm": 4.0, "planner": 9.0},
                truth_xy_m=mean + 0.5,
            )
        )
    return out


def bench_rerun(agents: int = 50, frames: int = 200, path: Path | None = None) -> float:
    """Milliseconds of `log_frame` per frame (scalar sends included, amortised)
    for `agents` agents to an .rrd file (a temporary one unless path is given)."""
    data = synthetic_frames(agents, frames)
    with tempfile.TemporaryDirectory() as tmp:
        target = path if path is not None else Path(tmp) / "bench.rrd"
        log = RerunLog(save_path=target)
        try:
            t0 = time.perf_counter()
            for f in data:
                log.log_frame(f)
            log.flush()
            elapsed = time.perf_counter() - t0
        finally:
            log.close()
    return 1e3 * elapsed / frames
