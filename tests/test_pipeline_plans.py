"""Plans in the pipeline when the planner falls behind: a plan older than
max_plan_age_frames is not published (its agent goes out from its e2e
prediction, counted as plans_too_old) until a newer plan is in."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np

from replay.stream.scene import synthetic_scene
from replay.types import FUTURE_FRAMES, Source
from service.models import load_models
from service.pipeline import Pipeline, PipelineConfig
from service.planner_worker import PlanResult, solve_job
from service.policy import Policy, SwitchingConfig

MAX_AGE = 6


def test_a_plan_too_old_gives_way_to_the_e2e_prediction_until_a_new_one(
    service_models_dir: Path,
) -> None:
    models = load_models(service_models_dir)
    config = PipelineConfig(
        SwitchingConfig(Policy.PLAN), replan_every_frames=2, max_plan_age_frames=MAX_AGE
    )
    pipeline = Pipeline(models.lstm, models.planner, models.detectors["cusum"], config)
    scene = synthetic_scene("merge", 0.5, seed=3, warmup_s=30.0)
    pipeline.set_map(scene.name, scene.road_map)

    def frame(index: int):  # noqa: ANN202
        obs = scene.obs(0, index)
        return obs, pipeline.predict(obs, pipeline.observe(obs))

    def solve(job):  # noqa: ANN001, ANN202
        return pipeline.install_plans(PlanResult(job, *solve_job(pipeline.planner, job)))

    # a planner that keeps up: every job solved before the next frame
    for index in range(15):
        obs, result = frame(index)
        job = pipeline.plan_job(obs.scene)
        if job is not None:
            solve(job)
    on_plan = [a for a, s in zip(result.ids, result.sources) if s is Source.PLAN]
    assert on_plan and "plans_too_old" not in result.counters
    # then one that takes its next job and does not come back for a while
    index, stuck = 15, None
    while stuck is None:
        obs, result = frame(index)
        stuck, index = pipeline.plan_job(obs.scene), index + 1
    assert pipeline.plan_job(obs.scene) is None  # one job in flight at most
    plans = pipeline.scenes[obs.scene].plans
    on_plan = [a for a in on_plan if a in plans]
    made = {a: plans[a].made_frame for a in on_plan}
    start = index
    for index in range(start, start + MAX_AGE + 4):
        obs, result = frame(index)
        assert pipeline.plan_job(obs.scene) is None
        source = dict(zip(result.ids, result.sources))
        for agent in on_plan:
            if agent not in source:
                continue
            age = obs.frame - made[agent]
            if age > MAX_AGE:
                assert source[agent] is Source.E2E, (agent, age)
            else:
                assert source[agent] is Source.PLAN, (agent, age)
    old = [a for a in on_plan if a in source and obs.frame - made[a] > MAX_AGE]
    assert old and result.counters["plans_too_old"] == len(
        [a for a in old if dict(zip(result.ids, result.sources))[a] is Source.E2E]
    )
    row = [result.ids.index(a) for a in old]
    np.testing.assert_array_equal(result.mean_xy_m[row], result.e2e_mean_xy_m[row])
    # the stuck job comes back (its plans are old by now too); the next ones are fresh
    solve(stuck)
    for index in range(start + MAX_AGE + 4, start + MAX_AGE + 12):
        obs, result = frame(index)
        job = pipeline.plan_job(obs.scene)
        if job is not None:
            solve(job)
    assert sum(s is Source.PLAN for s in result.sources) >= len(on_plan) // 2


def test_the_planner_process_hands_over_each_result_as_it_arrives(
    service_models_dir: Path,
) -> None:
    """The receiver thread reads a result when the child sends it and calls
    on_result, so the service's worker installs plans between frames; take
    then only drains what was read, and gives each result once."""
    import threading

    from service.daemon import SERVICE_PLANNER
    from service.planner_worker import ProcessPlanner

    models = load_models(service_models_dir)
    pipeline = Pipeline(
        models.lstm,
        models.planner,
        models.detectors["cusum"],
        PipelineConfig(SwitchingConfig(Policy.PLAN)),
    )
    scene = synthetic_scene("merge", 0.5, seed=3, warmup_s=30.0)
    pipeline.set_map(scene.name, scene.road_map)
    job, index = None, 0
    while job is None:
        obs = scene.obs(0, index)
        pipeline.predict(obs, pipeline.observe(obs))
        job, index = pipeline.plan_job(obs.scene), index + 1
    arrived = threading.Event()
    planner = ProcessPlanner(SERVICE_PLANNER, models.planner.weights, on_result=arrived.set)
    try:
        planner.warm_up()
        assert planner.take() == ([], [])
        # a terminal's Ctrl-C reaches the whole process group: the child lives on
        os.kill(planner._process.pid, signal.SIGINT)
        time.sleep(0.5)
        planner.submit(job)
        assert arrived.wait(30.0), "no result read within 30 s"
        done, lost = planner.take()
        assert lost == [] and [r.job for r in done] == [job]
        plans = done[0].prediction
        assert plans.mean_xy_m.shape == (len(job.agent_ids), FUTURE_FRAMES, 2)
        assert np.isfinite(plans.mean_xy_m).all() and done[0].solve_ms > 0
        assert planner.take() == ([], []) and planner.in_flight() == 0
        assert planner._process.is_alive()
    finally:
        planner.close()


def test_a_result_that_cannot_be_read_kills_the_planner_child() -> None:
    """The receiver thread's pipe out of step (a truncated or foreign message):
    it kills the child, so that the next take starts another and returns the
    child's jobs as lost, instead of waiting for them for ever."""
    import multiprocessing
    import queue
    import threading

    from service.planner_worker import ProcessPlanner

    class Child:
        killed = False

        def kill(self) -> None:
            self.killed = True

    class Receiver:  # the state ProcessPlanner._receive uses
        _inbox: queue.SimpleQueue = queue.SimpleQueue()
        _on_result = None

    results, child_end = multiprocessing.Pipe(duplex=False)
    child_end.send("ready")
    child_end.send((7, "plans", 1.0))
    child_end.send_bytes(b"not a pickle")
    child_end.send((8, "never read", 1.0))
    ready, child, receiver = threading.Event(), Child(), Receiver()
    ProcessPlanner._receive(receiver, results, ready, child)  # type: ignore[arg-type]
    assert ready.is_set() and child.killed
    assert receiver._inbox.get_nowait() == (7, "plans", 1.0)
    assert receiver._inbox.empty() and results.closed
    child_end.close()
