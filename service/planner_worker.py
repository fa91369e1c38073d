"""The planner off the frame path: its solves run in a process of their own.

The worker thread of the service predicts and publishes a frame, then hands
the plans that frame left due (PlanJob, made by Pipeline.plan_job: the
frame's arrays, no requests; building those, the planned agents' corridors
and neighbours, took 12 ms at p50 and 96 ms at p99 for 50 agents on the
worker) to the planner process and goes on with the next frame; plans come back
asynchronously, so a solve never holds a frame. A receiver thread reads (and
unpickles) each result as it arrives and tells the service (`on_result`),
whose worker installs it (Pipeline.install_plans) then, between frames: a
result that waits in the pipe until the next frame costs that frame its
reading and installing (`take` at the start of a frame took p50 0.40 ms, AMD
EPYC, latency benchmark, 50 agents).

`ProcessPlanner` (`submit`, `take`, `close`) runs one child process
(multiprocessing, spawn: a fork would copy Zenoh's and torch's threads in an
unknown state) with its own PlanningPredictor built from the config and
weights; jobs and results travel over two one-way pipes, pickled. A job is
handed to a sender thread and written by it: a job larger than the pipe's
buffer (100 agents: over 100 kB) blocks the writer until the child, at a
lower priority, reads it, and that wait must not be the worker's. Each child
has its receiver thread, which ends at the end of its pipe (the child gone). The child
compiles its QPs before it reports ready, so the first switch does not wait
for cvxpy. A
child that dies (killed, out of memory) is started again on the next `take`;
the jobs it held are returned as lost, and the service plans those agents
again (counted planner_restarts, plan_jobs_lost).

Offline runs, benchmarks and tests of the pipeline solve the same jobs inline
(Pipeline.process, Pipeline.plan_now): deterministic, no process.
"""

from __future__ import annotations

import gc
import multiprocessing
import os
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Final

import numpy as np

from predictors.planning.config import PlannerConfig
from predictors.planning.features import PlanRequest
from predictors.planning.planner import PlanningPredictor, PlanPrediction
from predictors.planning.scene import track_requests
from replay.arrays import BoolArray, FloatArray
from replay.geometry import ReferencePath

READY_TIMEOUT_S: Final = 30.0
CLOSE_TIMEOUT_S: Final = 2.0
PLANNER_NICENESS: Final = 10


@dataclass(frozen=True, eq=False)
class PlanJob:
    """The plans one frame of one scene left due: `agent_ids` (P,) with their
    paths, histories (P, H, 2) with validity (P, H) and lengths (P,); and the
    frame's N agents now and as predicted (N, T + 1, 2) with lengths (N,),
    planned agent p being row scene_rows[p]. Only arrays: the requests are
    built where the job is solved (`solve_job`: the planner process), not on
    the frame path. `scene_generation` tells a result for a scene restarted
    since (a new stream) from a current one."""

    job_id: int
    scene: str
    scene_generation: int
    frame: int
    agent_ids: tuple[int, ...]
    paths: tuple[ReferencePath, ...]
    history_xy_m: FloatArray
    history_valid: BoolArray
    length_m: FloatArray
    scene_xy_m: FloatArray
    scene_length_m: FloatArray
    scene_rows: tuple[int, ...]

    def requests(self, config: PlannerConfig) -> list[PlanRequest]:
        """The job's PlanRequests (predictors.planning.scene.track_requests)."""
        return track_requests(
            self.paths,
            self.history_xy_m,
            self.history_valid,
            self.length_m,
            self.scene_xy_m,
            self.scene_length_m,
            self.scene_rows,
            config,
        )


def solve_job(planner: PlanningPredictor, job: PlanJob) -> tuple[PlanPrediction, float]:
    """The job's plans (its agents' order) and the wall time of building its
    requests and solving them, in ms."""
    started = time.perf_counter()
    prediction = planner.plan(job.requests(planner.config))
    return prediction, (time.perf_counter() - started) * 1e3


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A job's plans (P rows, in the job's agent order) and the wall time of
    building its requests and solving them."""

    job: PlanJob
    prediction: PlanPrediction
    solve_ms: float


def warm_up_road() -> ReferencePath:
    """A made-up straight road, 200 m at 10 m/s, for the warm-ups."""
    road = np.stack([np.linspace(0.0, 200.0, 41), np.zeros(41)], axis=1)
    return ReferencePath.from_polyline("warm-up", road, 10.0)


def warm_up_planner(planner: PlanningPredictor) -> None:
    """Compile each QP the service uses (one agent, a full stack) on a straight road."""
    request = PlanRequest(path=warm_up_road(), s0_m=20.0, d0_m=0.0, v0_mps=8.0)
    planner.plan([request])
    planner.plan([request] * max(planner.config.slots, 2))


def _child(jobs: Connection, results: Connection, config: PlannerConfig, weights: Any) -> None:
    """The planner process: warm up, say ready, then solve jobs until None or EOF.
    It runs at a lower priority (nice +PLANNER_NICENESS): on a machine with few
    cores a solve must give way to the frame path, never hold it. It ignores
    SIGINT: a terminal's Ctrl-C reaches the whole process group, and the
    service, which it belongs to, stops it (None, then EOF) as it stops."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.nice(PLANNER_NICENESS)
    planner = PlanningPredictor(config, weights)
    warm_up_planner(planner)
    gc.collect()
    gc.freeze()  # as the service's worker does (service.daemon.freeze_startup_objects)
    results.send("ready")
    while True:
        try:
            job = jobs.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        prediction, solve_ms = solve_job(planner, job)
        results.send((job.job_id, prediction, solve_ms))


class ProcessPlanner:
    """Solves jobs in a child process (module docstring)."""

    def __init__(
        self, config: PlannerConfig, weights: Any, on_result: Callable[[], None] | None = None
    ) -> None:
        """`on_result` is called by the receiver thread after each result it
        queues for `take` (it must not block)."""
        self.config, self.weights = config, weights
        self._on_result = on_result
        self._context = multiprocessing.get_context("spawn")
        self._jobs: dict[int, PlanJob] = {}  # submitted, not yet answered
        # (job id, plans, solve ms) as the receiver threads read them
        self._inbox: queue.SimpleQueue[tuple[int, PlanPrediction, float]] = queue.SimpleQueue()
        self.restarts = 0
        # (the job pipe's writer, a job or None for the child to stop); None ends the thread
        self._outbox: queue.SimpleQueue[tuple[Connection, PlanJob | None] | None]
        self._outbox = queue.SimpleQueue()
        self._sender = threading.Thread(target=self._send_jobs, name="hp-plan-jobs", daemon=True)
        self._sender.start()
        self._start()

    def _start(self) -> None:
        jobs_in, jobs_out = self._context.Pipe(duplex=False)
        results_in, results_out = self._context.Pipe(duplex=False)
        self._jobs_out = jobs_out
        self._ready = threading.Event()  # this child has compiled its QPs
        self._process = self._context.Process(
            target=_child,
            args=(jobs_in, results_out, self.config, self.weights),
            name="hp-planner",
            daemon=True,
        )
        self._process.start()
        jobs_in.close()
        results_out.close()  # the child's end is then the only writer: its exit ends the pipe
        threading.Thread(
            target=self._receive,
            args=(results_in, self._ready, self._process),
            name="hp-plans",
            daemon=True,
        ).start()

    def _receive(self, results: Connection, ready: threading.Event, process: Any) -> None:
        """A receiver thread: one child's results to the inbox until its pipe
        ends (the child stopped or died); the pipe is its to close. A message
        that cannot be read leaves the pipe out of step: the child is killed,
        and the next `take` starts another and returns its jobs as lost."""
        with results:
            while True:
                try:
                    message = results.recv()
                except (EOFError, OSError):
                    return
                except Exception:  # e.g. a truncated pickle
                    process.kill()
                    return
                if message == "ready":
                    ready.set()
                    continue
                self._inbox.put(message)
                if self._on_result is not None:
                    self._on_result()

    def _send_jobs(self) -> None:
        """The sender thread: writes the queued jobs to their pipe; a pipe closed
        meanwhile (the child died and was replaced) drops its jobs, which `take`
        has already returned as lost."""
        while (item := self._outbox.get()) is not None:
            writer, job = item
            try:
                writer.send(job)
            except (OSError, ValueError):
                pass

    def warm_up(self) -> None:
        """Wait until the child has compiled its QPs (it warms up on its own)."""
        self._ready.wait(READY_TIMEOUT_S)

    def submit(self, job: PlanJob) -> None:
        """Queue a job for the child; never blocks (module docstring)."""
        self._jobs[job.job_id] = job
        self._outbox.put((self._jobs_out, job))

    def take(self) -> tuple[list[PlanResult], list[PlanJob]]:
        """(results ready now, jobs lost with a child that died); never blocks."""
        done: list[PlanResult] = []
        while True:
            try:
                job_id, prediction, solve_ms = self._inbox.get_nowait()
            except queue.Empty:
                break
            job = self._jobs.pop(job_id, None)  # None: declared lost with its child
            if job is not None:
                done.append(PlanResult(job, prediction, solve_ms))
        if self._process.is_alive():
            return done, []
        lost, self._jobs = list(self._jobs.values()), {}
        self._jobs_out.close()
        self.restarts += 1
        self._start()
        return done, lost

    def in_flight(self) -> int:
        return len(self._jobs)

    def close(self) -> None:
        self._outbox.put((self._jobs_out, None))  # after the jobs queued before it
        self._outbox.put(None)
        self._sender.join(CLOSE_TIMEOUT_S)
        self._process.join(CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(CLOSE_TIMEOUT_S)
        self._jobs_out.close()
