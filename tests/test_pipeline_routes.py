"""The service's routes: inferred from the map when the observations name none
(replay.routes through service.pipeline), the observation's hint where it
gives one, and the Kalman fallback, counted by reason, for agents with none."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from replay.stream.scene import ReplayScene, synthetic_scene
from replay.types import AgentType, Source
from service.models import load_models
from service.pipeline import FrameResult, Pipeline, PipelineConfig
from service.policy import Policy, SwitchingConfig


@pytest.fixture(scope="module")
def scene() -> ReplayScene:
    return synthetic_scene("intersection", 0.5, seed=4, warmup_s=40.0)


@pytest.fixture(scope="module")
def pipeline_of(service_models_dir: Path):  # noqa: ANN201
    models = load_models(service_models_dir)

    def make() -> Pipeline:
        return Pipeline(
            models.lstm,
            models.planner,
            models.detectors["cusum"],
            PipelineConfig(SwitchingConfig(Policy.E2E)),
        )

    return make


def _run(pipeline: Pipeline, scene: ReplayScene, frames: int, **changes: object) -> list:
    pipeline.set_map(scene.name, scene.road_map)
    out: list[tuple[object, FrameResult]] = []
    for index in range(frames):
        obs = scene.obs(0, index)
        obs = dataclasses.replace(obs, **{k: f(obs) for k, f in changes.items()})  # type: ignore[operator]
        out.append((obs, pipeline.process(obs)))
    return out


def test_without_routes_on_the_wire_the_service_infers_them(pipeline_of, scene) -> None:
    assert all(r is None for r in scene.obs(0, 0).routes)  # the replay names none
    truth = dict(zip(scene.ids.tolist(), scene.routes))
    right = total = 0
    for obs, result in _run(pipeline_of(), scene, 120)[20:]:
        assert len(result.routes) == len(obs.ids) and result.route_p.shape == (len(obs.ids),)
        for agent, route, p, source in zip(obs.ids, result.routes, result.route_p, result.sources):
            assert route is not None and 0 < p <= 1  # every vehicle on the map has a route
            if source is Source.E2E:
                total += 1
                right += route == truth[agent]
    # before a fork the routes sharing the way tie; after it the belief is sure
    assert total > 200 and right / total > 0.55
    pred = result.pred_frame()
    assert pred.routes == result.routes
    np.testing.assert_allclose(pred.route_p, result.route_p, rtol=1e-6)


def test_a_route_the_observation_names_is_followed_with_probability_one(pipeline_of, scene) -> None:
    truth = dict(zip(scene.ids.tolist(), scene.routes))
    runs = _run(pipeline_of(), scene, 30, routes=lambda o: tuple(truth[i] for i in o.ids))
    obs, result = runs[-1]
    assert result.routes == tuple(truth[i] for i in obs.ids)
    assert np.all(result.route_p == 1.0)


def test_agents_with_no_route_get_the_kalman_prediction_and_a_counted_reason(
    pipeline_of, scene
) -> None:
    def walkers(obs) -> tuple:  # noqa: ANN001
        return (AgentType.PEDESTRIAN,) + tuple(obs.agent_types[1:])

    def one_off_the_map(obs) -> np.ndarray:  # noqa: ANN001
        xy = obs.xy_m.copy()
        xy[-1] += 500.0  # far from every lane
        return xy

    runs = _run(pipeline_of(), scene, 40, agent_types=walkers, xy_m=one_off_the_map)
    counted = sum((r.counters for _, r in runs), start=type(runs[0][1].counters)())
    obs, result = runs[-1]
    assert result.routes[0] is None and result.sources[0] is Source.CV
    assert result.routes[-1] is None and result.sources[-1] is Source.CV
    assert np.isnan(result.route_p[0]) and np.isnan(result.route_p[-1])
    assert counted["no_route_not_a_vehicle"] >= len(runs)
    assert counted["no_route_off_map"] >= len(runs) - 1
    assert np.all(np.isfinite(result.mean_xy_m))  # a prediction for everyone, never a crash


def test_new_agents_are_predicted_along_their_route_at_constant_speed(pipeline_of) -> None:
    """Until an agent has a full history its prediction is the Kalman filter's
    constant velocity bent onto its route: |v| t along the route from where it
    is, at the lateral offset it has now, with the filter's std."""
    scene = synthetic_scene("merge", 0.3, seed=7, warmup_s=0.0)
    pipeline = pipeline_of()
    pipeline.set_map(scene.name, scene.road_map)
    checked = curved = 0
    for index in range(len(scene)):
        obs = scene.obs(0, index)
        result = pipeline.process(obs)
        state = pipeline.scenes[scene.name]
        kalman = state.tracks.kalman.select(result.slots)
        straight = pipeline.track_store.kalman.predict(kalman)
        for k in np.flatnonzero([s is Source.CV for s in result.sources]).tolist():
            path = state.paths[result.routes[k]]
            s0, d0 = path.project(kalman.xy_m[k])
            ahead = s0 + kalman.speed_mps[k] * 0.1 * np.arange(1, 31)
            s, d = path.project(result.mean_xy_m[k], s_hint_m=ahead, window_m=1.0)
            np.testing.assert_allclose(s, ahead, atol=1e-3)
            np.testing.assert_allclose(d, d0, atol=1e-3)
            np.testing.assert_allclose(result.std_xy_m[k], straight.std_xy_m[k])
            checked += 1
            curved += np.abs(result.mean_xy_m[k] - straight.mean_xy_m[k]).max() > 0.5
    assert checked > 30 and curved > 0  # where the lane curves the two part
