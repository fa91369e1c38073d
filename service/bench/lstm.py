"""Predictor benchmarks (batched vs per-agent LSTM).

`bench_lstm` measures, in one run on one torch thread, a frame of N agents
(default 50) whose neighbours are the other agents within 30 m: building the
batch from track-store arrays, one batched `predict` over all agents, N
single-agent `predict` calls, the 5-member ensemble's one batched pass against
its members one by one, the path-aligned option (one motion row per (target,
neighbour) pair instead of per agent), and the Kalman `cv` baseline. The weights
are untrained (timing does not depend on them). Times are medians (and 90th
percentiles) over repeats, milliseconds.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from predictors.kalman import CvPredictor
from predictors.lstm.batch import Frame, batch_from_scene
from predictors.lstm.ensemble import ENSEMBLE_MEMBERS, unstack_members
from predictors.lstm.social_lstm import LstmConfig, SocialLstm, parameter_count
from replay.geometry import ReferencePath
from replay.types import FRAME_PERIOD_S, HISTORY_FRAMES


def bench_scene(
    agents: int = 50, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, list[ReferencePath]]:
    """A synthetic frame: `agents` agents on 5 roads through a 120 m square
    (straight and curved), 8-12 m apart along each road, 4-14 m/s.
    Returns histories (N, H, 2), validity (N, H) and each agent's path."""
    rng = np.random.default_rng(seed)
    roads = []
    for r in range(5):
        heading = r * 2 * np.pi / 5
        if r % 2:
            th = heading + np.linspace(0.0, 0.8, 100)
            xy = 80.0 * np.stack([np.cos(th), np.sin(th)], 1) - 80.0 * np.array(
                [np.cos(heading), np.sin(heading)]
            )
        else:
            xy = np.linspace(-60.0, 60.0, 50)[:, None] * np.array(
                [np.cos(heading), np.sin(heading)]
            )
        roads.append(ReferencePath.from_polyline(f"road{r}", xy, 14.0))
    paths: list[ReferencePath] = []
    hist = np.zeros((agents, HISTORY_FRAMES, 2))
    for i in range(agents):
        path = roads[i % len(roads)]
        s_now = 5.0 + (i // len(roads)) * rng.uniform(8.0, 12.0)
        speed = rng.uniform(4.0, 14.0)
        s = s_now - speed * FRAME_PERIOD_S * np.arange(HISTORY_FRAMES - 1, -1, -1.0)
        hist[i] = path.point(s)
        paths.append(path)
    return hist, np.ones((agents, HISTORY_FRAMES), dtype=bool), paths


def _times_ms(fn: Callable[[], Any], repeats: int, warmup: int = 3) -> np.ndarray:
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    for r in range(repeats):
        t0 = time.perf_counter()
        fn()
        out[r] = (time.perf_counter() - t0) * 1e3
    return out


def bench_lstm(
    agents: int = 50, repeats: int = 50, threads: int = 1, config: LstmConfig | None = None
) -> dict[str, Any]:
    """Time the batched social LSTM against per-agent calls (module docstring).
    Restores torch's thread count afterwards."""
    config = config or LstmConfig()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        hist, valid, paths = bench_scene(agents)
        batch, _ = batch_from_scene(hist, valid, paths, config.inputs)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            model = SocialLstm(config).eval()
            ensemble = SocialLstm(config, members=ENSEMBLE_MEMBERS).eval()
            aligned_config = replace(
                config, inputs=replace(config.inputs, frame=Frame.PATH_ALIGNED)
            )
            aligned = SocialLstm(aligned_config).eval()
        aligned_batch, _ = batch_from_scene(hist, valid, paths, aligned_config.inputs)
        members = unstack_members(ensemble)
        singles = [batch.select([i]) for i in range(len(batch))]
        s_hints = batch.path_s_m.copy()
        build = _times_ms(lambda: batch_from_scene(hist, valid, paths, config.inputs), repeats)
        build_hinted = _times_ms(
            lambda: batch_from_scene(hist, valid, paths, config.inputs, path_s_hint_m=s_hints),
            repeats,
        )

        def forward() -> None:
            with torch.inference_mode():
                model(batch)

        batched_forward = _times_ms(forward, repeats)
        batched = _times_ms(lambda: model.predict(batch), repeats)
        single = _times_ms(lambda: [model.predict(b) for b in singles], max(repeats // 5, 5))
        ens = _times_ms(lambda: ensemble.predict_members(batch), repeats)
        ens_seq = _times_ms(lambda: [m.predict(batch) for m in members], repeats)
        aligned_times = _times_ms(lambda: aligned.predict(aligned_batch), repeats)
        cv = CvPredictor()
        kalman = _times_ms(lambda: cv.predict_histories(hist, valid), repeats)
        neighbours = batch.neighbour_valid.any(dim=2).sum(dim=1).double()
        return {
            "agents": len(batch),
            "neighbour_slots": batch.neighbour_slots,
            "neighbours_mean": float(neighbours.mean()),
            "threads": threads,
            "parameters": parameter_count(model),
            "build_batch_ms_p50": float(np.median(build)),
            "build_batch_hinted_ms_p50": float(np.median(build_hinted)),
            "batched_forward_ms_p50": float(np.median(batched_forward)),
            "batched_predict_ms_p50": float(np.median(batched)),
            "batched_predict_ms_p90": float(np.percentile(batched, 90)),
            "single_calls_total_ms_p50": float(np.median(single)),
            "single_call_ms_p50": float(np.median(single)) / len(batch),
            "speedup_batched_vs_single": float(np.median(single) / np.median(batched)),
            "ensemble_members": ENSEMBLE_MEMBERS,
            "ensemble_batched_ms_p50": float(np.median(ens)),
            "ensemble_one_by_one_ms_p50": float(np.median(ens_seq)),
            "path_aligned_batched_predict_ms_p50": float(np.median(aligned_times)),
            "path_aligned_motion_rows": int(aligned_batch.motion_m.shape[0]),
            "centred_motion_rows": int(batch.motion_m.shape[0]),
            "kalman_cv_ms_p50": float(np.median(kalman)),
        }
    finally:
        torch.set_num_threads(previous_threads)


if __name__ == "__main__":
    import json

    print(json.dumps(bench_lstm(), indent=2))
