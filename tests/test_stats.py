"""The status window of stage timings, shared by the worker and the status thread."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from service.stats import LATENCY_WINDOW, LatencyWindow, percentiles


def test_percentiles_of_a_sample_and_of_none() -> None:
    values = np.arange(1.0, 101.0)
    summary = percentiles(values)
    assert summary["p50"] == 50.5 and summary["p99"] == pytest.approx(99.01)
    assert summary["max"] == 100.0
    assert summary["n"] == 100 and summary["mean"] == 50.5
    assert percentiles([]) == {
        "p50": None, "p90": None, "p99": None, "max": None, "mean": None, "n": 0
    }  # fmt: skip


def test_the_window_keeps_the_latest_values_of_each_stage() -> None:
    window = LatencyWindow()
    for k in range(LATENCY_WINDOW + 10):
        window.add({"lstm": float(k)} | ({"queue": 1.0} if k % 2 else {}))
    summary = window.summary()
    assert summary["lstm"]["n"] == LATENCY_WINDOW and summary["lstm"]["max"] == LATENCY_WINDOW + 9
    assert summary["lstm"]["mean"] == np.mean(np.arange(10, LATENCY_WINDOW + 10))
    assert summary["queue"]["n"] == (LATENCY_WINDOW + 10) // 2


def test_summaries_while_new_stages_are_added_never_raise() -> None:
    # the status thread summarises while the worker adds stages it has not
    # timed before (a dict that changed size during the summary's iteration
    # once stopped the status thread)
    window = LatencyWindow()
    errors: list[BaseException] = []
    stop = threading.Event()

    def summarise() -> None:
        while not stop.is_set():
            try:
                window.summary()
            except BaseException as exc:  # noqa: BLE001 - what the test looks for
                errors.append(exc)
                return

    thread = threading.Thread(target=summarise)
    thread.start()
    for k in range(5_000):
        window.add({f"stage_{k}": 1.0, "lstm": float(k)})
    stop.set()
    thread.join()
    assert errors == []
    assert len(window.summary()) == 5_001
