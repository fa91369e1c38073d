"""Summaries of timing samples: the status window and the benchmarks' tables."""

from __future__ import annotations

import threading
from collections import deque
from typing import Any, Final

import numpy as np

LATENCY_WINDOW: Final = 2000


def percentiles(values: Any) -> dict[str, float | int | None]:
    """p50 / p90 / p99 / max / mean and the count of a sample (None when empty)."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None, "mean": None, "n": 0}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "p50": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(a.max()),
        "mean": float(a.mean()),
        "n": int(a.size),
    }


class LatencyWindow:
    """The last LATENCY_WINDOW values of each stage, in ms, and their percentiles.
    The worker adds while the status thread summarises: both hold a lock (a
    summary that iterated the stages while a new one was added raised, and took
    the status thread down with it)."""

    def __init__(self) -> None:
        self._values: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def add(self, stages_ms: dict[str, float]) -> None:
        with self._lock:
            for name, value in stages_ms.items():
                self._values.setdefault(name, deque(maxlen=LATENCY_WINDOW)).append(value)

    def summary(self) -> dict[str, dict[str, float | int | None]]:
        with self._lock:
            values = {name: list(window) for name, window in self._values.items()}
        return {name: percentiles(window) for name, window in values.items()}
