"""The planner's `predict_samples` spread over worker processes (offline runs).

Planning is the bulk of an experiment's time (the planner's rows, then the
delay-aware rows, which plan again from each detector's fire step, twice over
with the inferred routes), one sample after another on one core. A
`PlannerPool` plans the samples of one call in contiguous chunks on `workers`
processes, each holding its own PlanningPredictor of the same config and
weights, and gives back the rows in the caller's order, in about 1 / workers
of the time. Every solve sets its solver up anew (predictors/planning/qp.py),
so a call gives the same plans whichever worker had which chunk, and the
inline ones.

Workers are started with spawn (predictors.processes), on the first call
large enough to be worth it (`min_samples`); smaller calls plan inline. Each
compiles its QPs on its first solve. A worker that dies (killed, out of
memory) breaks the pool: the call is planned inline, the pool says so on
stderr and plans inline from then on. `close()` (or leaving the `with` block)
stops the workers; one worker is the inline planner.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Final

import numpy as np

from predictors.planning.config import CostWeights, PlannerConfig
from predictors.planning.planner import PlanningPredictor
from predictors.prediction import Prediction, Predictor
from predictors.processes import SPAWN
from replay.arrays import FloatArray
from replay.types import Sample, Source

MIN_SAMPLES: Final = 64
CHUNKS_PER_WORKER: Final = 4  # smaller chunks even out the workers' finishing times

_worker_planner: PlanningPredictor | None = None


def _start_worker(config: PlannerConfig, weights: CostWeights) -> None:
    global _worker_planner
    _worker_planner = PlanningPredictor(config, weights)


def _plan_chunk(samples: Sequence[Sample]) -> tuple[FloatArray, FloatArray]:
    assert _worker_planner is not None, "the worker was not started by PlannerPool"
    prediction = _worker_planner.predict_samples(samples)
    return prediction.mean_xy_m, prediction.std_xy_m


class PlannerPool(Predictor):
    """`planner`'s predictions, planned on `workers` processes (module docstring)."""

    name = Source.PLAN

    def __init__(
        self, planner: PlanningPredictor, workers: int, min_samples: int = MIN_SAMPLES
    ) -> None:
        if workers < 1:
            raise ValueError(f"PlannerPool needs at least one worker, got {workers}")
        self.planner = planner
        self.workers = workers
        self.min_samples = min_samples
        self._executor: ProcessPoolExecutor | None = None

    def predict_samples(self, samples: Sequence[Sample]) -> Prediction:
        if self.workers == 1 or len(samples) < self.min_samples:
            return self.planner.predict_samples(samples)
        n_chunks = min(len(samples), self.workers * CHUNKS_PER_WORKER)
        bounds = np.linspace(0, len(samples), n_chunks + 1).round().astype(int)
        chunks = [list(samples[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
        try:
            parts = list(self._pool().map(_plan_chunk, chunks))
        except BrokenProcessPool as exc:
            print(f"planner pool: a worker died ({exc}); planning inline", file=sys.stderr)
            self.close()
            self.workers = 1
            return self.planner.predict_samples(samples)
        mean = np.concatenate([m for m, _ in parts])
        std = np.concatenate([s for _, s in parts])
        return Prediction(mean, std, predictor=Source.PLAN)

    def _pool(self) -> ProcessPoolExecutor:
        if self._executor is None:
            self._executor = ProcessPoolExecutor(
                self.workers,
                mp_context=SPAWN,
                initializer=_start_worker,
                initargs=(self.planner.config, self.planner.weights),
            )
        return self._executor

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(cancel_futures=True)
            self._executor = None

    def __enter__(self) -> PlannerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
