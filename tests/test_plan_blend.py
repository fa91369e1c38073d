"""The fallback's blend (service.plan_blend): the plan's share follows what the
scene's observations say of each share's blends, starting from the plan alone;
the pipeline publishes its fallback rows at that share."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from replay.stream.scene import synthetic_scene
from replay.types import FUTURE_FRAMES, Source
from service.models import load_models
from service.pipeline import Pipeline, PipelineConfig
from service.plan_blend import BLEND_WEIGHTS, PRIOR_MARGIN_M, PRIOR_STEPS, BlendState, blend
from service.policy import Policy, SwitchingConfig

AGENTS = np.arange(4, dtype=np.int64)
SPEED_MPS = 5.0


def _truth(frame: int) -> np.ndarray:
    """Where the agents are at `frame`: along x at SPEED_MPS, 4 m apart in y."""
    return np.stack([np.full(len(AGENTS), 0.1 * SPEED_MPS * frame), 4.0 * AGENTS], axis=1)


def _future(frame: int, offset_m: float) -> np.ndarray:
    """The agents' next FUTURE_FRAMES positions after `frame`, `offset_m` off in y."""
    steps = np.stack([_truth(frame + k) for k in range(1, FUTURE_FRAMES + 1)], axis=1)
    return steps + np.array([0.0, offset_m])


def _run(
    state: BlendState, frames: range, e2e_off_m: float, plan_off_m: float, steps: list | None = None
) -> list[float]:
    """Each frame: observe, then add the frame's predictions; the weight after
    each observation (and, into `steps`, the steps resolved by then)."""
    weights = []
    for frame in frames:
        state.observe(frame, AGENTS, _truth(frame))
        weights.append(state.weight())
        if steps is not None:
            steps.append(state.resolved_steps)
        state.add(frame, AGENTS, _future(frame, e2e_off_m), _future(frame, plan_off_m))
    return weights


def test_the_plan_alone_until_the_evidence_outweighs_the_prior_then_the_better_source() -> None:
    state = BlendState()
    steps: list[int] = []
    weights = _run(state, range(200), e2e_off_m=0.0, plan_off_m=2.0, steps=steps)
    assert weights[0] == 1.0
    # each resolved step puts a share w of the plan 2 w m behind e2e alone, and
    # the prior puts it PRIOR_STEPS * PRIOR_MARGIN_M * w ahead: the plan alone
    # holds until 25 steps are in (a little more: the losses are discounted)
    needed = PRIOR_STEPS * PRIOR_MARGIN_M / 2.0
    moved = next(i for i, w in enumerate(weights) if w < 1.0)
    assert steps[moved - 1] < needed <= steps[moved] * 1.01
    assert weights[-1] == 0.0


def test_a_truth_between_the_two_gives_the_half_share_and_a_right_plan_stays_alone() -> None:
    between = BlendState()
    _run(between, range(150), e2e_off_m=-1.0, plan_off_m=1.0)
    assert between.weight() == 0.5 and 0.5 in BLEND_WEIGHTS
    right_plan = BlendState()
    weights = _run(right_plan, range(150), e2e_off_m=3.0, plan_off_m=0.0)
    assert set(weights) == {1.0}


def test_only_observed_agents_resolve_and_old_predictions_are_dropped() -> None:
    state = BlendState()
    state.add(0, AGENTS, _future(0, 0.0), _future(0, 2.0))
    state.observe(1, AGENTS[:1], _truth(1)[:1])  # one agent seen: one step resolved
    assert state.resolved_steps == 1
    state.observe(1 + FUTURE_FRAMES + 1, AGENTS, _truth(FUTURE_FRAMES + 2))  # past the horizon
    assert state.resolved_steps == 1 and not len(state.ids)


def test_the_pipeline_publishes_fallback_rows_at_the_scenes_plan_share(
    service_models_dir: Path,
) -> None:
    models = load_models(service_models_dir)

    def pipeline(policy: Policy) -> Pipeline:  # five agents held on the planner
        switching = SwitchingConfig(policy, force_plan_agents=5)
        config = PipelineConfig(switching)
        return Pipeline(models.lstm, models.planner, models.detectors["cusum"], config)

    hybrid, plan_only = pipeline(Policy.HYBRID), pipeline(Policy.PLAN)
    scene = synthetic_scene("merge", 0.5, seed=3, warmup_s=30.0)
    for p in (hybrid, plan_only):
        p.set_map(scene.name, scene.road_map)
    results = [hybrid.process(scene.obs(0, index)) for index in range(25)]
    for index in range(25):
        plan_only.process(scene.obs(0, index))
    state = hybrid.scenes[scene.name].blend
    assert state.resolved_steps > 0  # the plans published so far have been scored
    assert all(r.plan_weight == 1.0 for r in results)  # not enough evidence yet
    on = [i for i, s in enumerate(results[-1].sources) if s is Source.PLAN]
    assert on
    last = results[-1]
    np.testing.assert_array_equal(last.mean_xy_m[on], last.plan_mean_xy_m[on])
    # evidence for the half share (as if the scene had shown it), then the next frame
    for p in (hybrid, plan_only):
        p.scenes[scene.name].blend.loss_m = np.abs(BLEND_WEIGHTS - 0.5) * 1e3
    result = hybrid.process(scene.obs(0, 25))
    assert result.plan_weight == 0.5
    on = [
        i
        for i, s in enumerate(result.sources)
        if s is Source.PLAN and np.isfinite(result.e2e_mean_xy_m[i]).all()
    ]
    assert on
    half = 0.5 * result.plan_mean_xy_m[on] + 0.5 * result.e2e_mean_xy_m[on]
    np.testing.assert_allclose(result.mean_xy_m[on], half, atol=1e-9)
    assert np.abs(result.mean_xy_m[on] - result.plan_mean_xy_m[on]).max() > 0.01
    # plan only stays the plan alone whatever its scene's losses say
    alone = plan_only.process(scene.obs(0, 25))
    rows = [i for i, s in enumerate(alone.sources) if s is Source.PLAN]
    assert alone.plan_weight == 1.0 and rows
    np.testing.assert_array_equal(alone.mean_xy_m[rows], alone.plan_mean_xy_m[rows])


def test_the_published_std_is_the_mixtures_and_widens_where_the_sources_part() -> None:
    rng = np.random.default_rng(0)
    plan, e2e = np.array([[1.0, -2.0]]), np.array([[0.0, 1.0]])
    plan_std, e2e_std = np.array([[0.5, 0.3]]), np.array([[0.2, 0.4]])
    mean, std = blend(0.25, plan, e2e, plan_std, e2e_std)
    # draws from the mixture: a quarter from the plan's Gaussian, the rest from e2e's
    n = 400_000
    from_plan = rng.random(n) < 0.25
    draws = np.where(
        from_plan[:, None],
        plan + plan_std * rng.standard_normal((n, 2)),
        e2e + e2e_std * rng.standard_normal((n, 2)),
    )
    np.testing.assert_allclose(mean[0], draws.mean(axis=0), atol=0.01)
    np.testing.assert_allclose(std[0], draws.std(axis=0), rtol=0.01)
    agreeing = blend(0.25, e2e, e2e, plan_std, e2e_std)[1]
    assert (std > agreeing).all()  # the same stds, the sources apart: wider
