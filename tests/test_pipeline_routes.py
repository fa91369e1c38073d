"""The service's routes: inferred from the map when the observations name none
(replay.routes through service.pipeline), the observation's hint where it
gives one, and the Kalman fallback, counted by reason, for agents with none."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from replay.stream.scene import ReplayScene, synthetic_scene
from replay.stream.wire import decode_pred, encode_pred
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

    def make(**config: object) -> Pipeline:
        return Pipeline(
            models.lstm,
            models.planner,
            models.detectors["cusum"],
            PipelineConfig(SwitchingConfig(Policy.E2E), **config),  # type: ignore[arg-type]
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


def test_before_a_fork_the_other_ways_are_published_as_modes(pipeline_of) -> None:
    """Where the belief cannot tell the exits apart, each other way (routes
    grouped by where they go over the agent's reach) is a mode with its own
    e2e prediction along it: the nearest of the agent's predictions is then
    closer to what it did than the published one alone. Past the fork there
    are none, and `route_modes=1` publishes none."""
    scene = synthetic_scene("roundabout", 0.5, seed=4, warmup_s=40.0)
    results = _run(pipeline_of(), scene, len(scene))[20:]
    published_ade, nearest_ade, with_modes, checked = [], [], set(), 0
    for index, (obs, result) in enumerate(results, start=20):
        modes = result.modes
        assert modes is not None
        assert modes.way_p.shape == (len(obs.ids),)
        truth = scene.truth(0, index)
        future = dict(zip(truth.ids, zip(truth.future_xy_m, truth.future_valid)))
        for row in np.unique(modes.rows).tolist():
            mine = np.flatnonzero(modes.rows == row)
            assert modes.way_p[row] + modes.p[mine].sum() <= 1.0 + 1e-9
            assert all(modes.routes[j] != result.routes[row] for j in mine)
            xy, valid = future[obs.ids[row]]
            if not valid.all() or result.sources[row] is not Source.E2E:
                continue
            candidates = np.concatenate([result.e2e_mean_xy_m[row][None], modes.mean_xy_m[mine]])
            ade = np.linalg.norm(candidates - xy, axis=-1).mean(axis=1)
            published_ade.append(ade[0])
            nearest_ade.append(ade.min())
            with_modes.add(obs.ids[row])
            checked += 1
    assert checked > 50 and len(with_modes) >= 3
    assert np.mean(nearest_ade) < 0.9 * np.mean(published_ade)
    # past the fork (the last frame of an agent long on its exit) there is one way
    last_obs, last = results[-1]
    sure = np.flatnonzero(last.route_p > 0.99)
    assert len(sure) and not np.isin(sure, last.modes.rows).any()
    np.testing.assert_allclose(last.modes.way_p[sure], 1.0)
    # on the wire, and without modes
    pred = decode_pred(encode_pred(last.pred_frame()))
    assert pred.modes is not None and pred.modes.rows == tuple(last.modes.rows.tolist())
    np.testing.assert_allclose(pred.modes.mean_xy_m, last.modes.mean_xy_m, atol=1e-3)
    np.testing.assert_allclose(pred.way_p, last.modes.way_p, rtol=1e-6)
    one = _run(pipeline_of(route_modes=1), scene, 60)[-1][1]
    assert one.modes is not None and not len(one.modes.rows) and np.isnan(one.modes.way_p).all()


def test_route_modes_is_a_setting_of_serve_and_checked() -> None:
    import argparse

    from service.bench.latency_config import LatencyConfig
    from service.commands import serve
    from service.daemon import ServeConfig

    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers())
    args = parser.parse_args(["serve", "--route-modes", "1"])
    assert serve.serve_config(args).route_modes == 1
    assert ServeConfig().route_modes == PipelineConfig().route_modes == 3
    for bad in (0, 9):
        with pytest.raises(ValueError, match="route_modes"):
            PipelineConfig(route_modes=bad)
        with pytest.raises(ValueError, match="route_modes"):
            ServeConfig(route_modes=bad)
        with pytest.raises(ValueError, match="route_modes"):
            LatencyConfig(route_modes=bad)


def _favouring(road_map, favourite: dict[str, str]):  # noqa: ANN001, ANN202
    """A route prior of `road_map` giving each entry's `favourite` exit 0.9 of
    that entry's share (uniform over an entry's exits without one)."""
    from replay.routes.prior import RoutePrior, route_signature

    routes = road_map.routes
    entries = {r.entry for r in routes.values()}
    weights = {}
    for rid, r in routes.items():
        mine = [q for q in routes.values() if q.entry == r.entry]
        if r.entry not in favourite:
            share = 1.0 / len(mine)
        else:
            share = 0.9 if r.exit == favourite[r.entry] else 0.1 / (len(mine) - 1)
        weights[rid] = share / len(entries)
    return RoutePrior(road_map.name, weights, route_signature(road_map), 0, 1.0)


def test_a_route_prior_counted_for_the_scenes_map_starts_its_belief(pipeline_of, scene) -> None:
    """Before a fork the routes that share the way tie: uniform, the map's
    first listed is followed; from a prior of the map, its favourite. A prior
    of another map's routes is not used."""
    from replay.synth.maps_builtin import build_map

    road_map = scene.road_map
    first = {}
    for r in road_map.routes.values():
        first.setdefault(r.entry, r.exit)
    # favour, per entry, an exit the map lists last (a tie-break never picks it)
    last = {r.entry: r.exit for r in road_map.routes.values()}
    assert all(last[e] != first[e] for e in first)
    prior = _favouring(road_map, last)
    other = _favouring(build_map("roundabout"), {})
    assert other.mismatch(road_map) is not None and prior.mismatch(road_map) is None

    def first_routes(pipeline: Pipeline) -> dict[int, str]:
        """Each agent's route at its first frame with one."""
        seen: dict[int, str] = {}
        for obs, result in _run(pipeline, scene, len(scene)):
            for agent, route in zip(obs.ids, result.routes):
                if route is not None:
                    seen.setdefault(agent, route)
        return seen

    uniform = first_routes(pipeline_of())
    informed_pipeline = pipeline_of(route_priors=(other, prior))
    informed = first_routes(informed_pipeline)
    assert informed_pipeline.scenes[scene.name].route_prior is prior
    entry = {rid: r.entry for rid, r in road_map.routes.items()}
    tied = [a for a, rid in uniform.items() if road_map.routes[rid].exit == first[entry[rid]]]
    assert len(tied) >= 3
    assert all(road_map.routes[informed[a]].exit == last[entry[informed[a]]] for a in tied)
    ignored_pipeline = pipeline_of(route_priors=(other,))
    assert first_routes(ignored_pipeline) == uniform
    assert ignored_pipeline.scenes[scene.name].route_prior is None


def test_route_priors_are_a_setting_of_serve_read_from_files(tmp_path: Path) -> None:
    import argparse
    import json

    from replay.routes.prior import RoutePrior
    from replay.synth.maps_builtin import build_map
    from service.commands import serve
    from service.daemon import ServeConfig
    from service.errors import UserError

    for name in ("intersection", "merge"):
        _favouring(build_map(name), {}).save(tmp_path / f"{name}.json")
    config_file = tmp_path / "serve.json"
    config_file.write_text(json.dumps({"route_priors": ["intersection.json", "merge.json"]}))
    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers())
    config = serve.serve_config(parser.parse_args(["serve", "--config", str(config_file)]))
    assert [p.map_name for p in config.route_priors] == ["intersection", "merge"]
    assert config.route_priors[0] == RoutePrior.load(tmp_path / "intersection.json")
    args = parser.parse_args(["serve", "--config", str(config_file),
                              "--route-prior", str(tmp_path / "merge.json")])  # fmt: skip
    assert [p.map_name for p in serve.serve_config(args).route_priors] == ["merge"]
    with pytest.raises(ValueError, match="two route priors for the same routes"):
        ServeConfig(route_priors=config.route_priors[:1] * 2)
    missing = tmp_path / "nowhere.json"
    with pytest.raises(UserError, match="nowhere.json"):
        serve.serve_config(parser.parse_args(["serve", "--route-prior", str(missing)]))
    config_file.write_text(json.dumps({"route_priors": "intersection.json"}))
    with pytest.raises(UserError, match="route_priors must be a list"):
        serve.serve_config(parser.parse_args(["serve", "--config", str(config_file)]))
