"""The fallback's blend (service.plan_blend): the shares of plan, e2e and the
Kalman prediction follow what the scene's observations say of each set of
shares' blends, starting from the plan alone; the pipeline publishes its
fallback rows at those shares."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from detectors.calibration import OnlineCalibrator
from replay.stream.scene import synthetic_scene
from replay.types import FUTURE_FRAMES, Source
from service.models import load_models
from service.pipeline import Pipeline, PipelineConfig
from service.plan_blend import CV, E2E, PLAN, PRIOR_MARGIN_M, PRIOR_STEPS, SHARES, BlendState, blend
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
    state: BlendState,
    frames: range,
    e2e_off_m: float,
    plan_off_m: float,
    cv_off_m: float = 10.0,
    steps: list | None = None,
) -> list[tuple[float, ...]]:
    """Each frame: observe, then add the frame's predictions; the shares (plan,
    e2e, cv) after each observation (and, into `steps`, the steps resolved by
    then)."""
    shares = []
    for frame in frames:
        state.observe(frame, AGENTS, _truth(frame))
        shares.append(tuple(state.shares().tolist()))
        if steps is not None:
            steps.append(state.resolved_steps)
        offsets = (plan_off_m, e2e_off_m, cv_off_m)  # SHARES' column order
        state.add(frame, AGENTS, np.stack([_future(frame, off) for off in offsets], axis=1))
    return shares


def test_the_plan_alone_until_the_evidence_outweighs_the_prior_then_the_better_source() -> None:
    state = BlendState()
    steps: list[int] = []
    shares = _run(state, range(200), e2e_off_m=0.0, plan_off_m=2.0, steps=steps)
    assert shares[0] == (1.0, 0.0, 0.0)
    # each resolved step puts a share w of the plan 2 w m behind e2e alone, and
    # the prior puts it PRIOR_STEPS * PRIOR_MARGIN_M * w ahead: the plan alone
    # holds until 25 steps are in (a little more: the losses are discounted)
    needed = PRIOR_STEPS * PRIOR_MARGIN_M / 2.0
    moved = next(i for i, w in enumerate(shares) if w[PLAN] < 1.0)
    assert steps[moved - 1] < needed <= steps[moved] * 1.01
    assert shares[-1] == (0.0, 1.0, 0.0)


def test_a_truth_between_two_gives_half_shares_a_right_plan_stays_alone_a_right_cv_wins() -> None:
    between = BlendState()
    _run(between, range(150), e2e_off_m=-1.0, plan_off_m=1.0, cv_off_m=3.0)
    # (0.2, 0.7, 0.1) misses by nothing too: the prior keeps the most plan
    assert between.shares().tolist() == [0.5, 0.5, 0.0]
    right_plan = BlendState()
    shares = _run(right_plan, range(150), e2e_off_m=3.0, plan_off_m=0.0, cv_off_m=-1.0)
    assert set(shares) == {(1.0, 0.0, 0.0)}
    right_cv = BlendState()  # plan and e2e off to the same side: only cv is right
    shares = _run(right_cv, range(150), e2e_off_m=3.0, plan_off_m=2.0, cv_off_m=0.0)
    assert shares[-1] == (0.0, 0.0, 1.0)


def test_only_observed_agents_resolve_and_old_predictions_are_dropped() -> None:
    state = BlendState()
    state.add(0, AGENTS, np.stack([_future(0, off) for off in (2.0, 0.0, 1.0)], axis=1))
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
        calibrator = OnlineCalibrator(models.calibration)  # as the service runs
        return Pipeline(models.lstm, models.planner, models.detectors["cusum"], config, calibrator)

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

    # evidence for shares (as if the scene had shown it), then the next frame
    def evidence_for(shares: list[float]) -> None:
        for p in (hybrid, plan_only):
            p.scenes[scene.name].blend.loss_m = np.abs(SHARES - shares).sum(axis=1) * 1e3

    def fallback_rows(result) -> list[int]:
        sources, e2e = result.sources, result.e2e_mean_xy_m
        return [i for i, s in enumerate(sources) if s is Source.PLAN and np.isfinite(e2e[i]).all()]

    evidence_for([0.5, 0.5, 0.0])
    result = hybrid.process(scene.obs(0, 25))
    assert (result.plan_weight, result.cv_weight) == (0.5, 0.0)
    on = fallback_rows(result)
    assert on
    half = 0.5 * result.plan_mean_xy_m[on] + 0.5 * result.e2e_mean_xy_m[on]
    np.testing.assert_allclose(result.mean_xy_m[on], half, atol=1e-9)
    assert np.abs(result.mean_xy_m[on] - result.plan_mean_xy_m[on]).max() > 0.01
    # the Kalman prediction's share: the rows the blend learns from hold it
    evidence_for([0.5, 0.0, 0.5])
    result = hybrid.process(scene.obs(0, 26))
    assert (result.plan_weight, result.cv_weight) == (0.5, 0.5)
    on = fallback_rows(result)
    learnt = hybrid.scenes[scene.name].blend
    made = learnt.made_frame == result.frame
    assert learnt.ids[made].tolist() == [result.ids[i] for i in on]
    means = learnt.means_xy_m[made]
    np.testing.assert_allclose(means[:, PLAN], result.plan_mean_xy_m[on])
    np.testing.assert_allclose(means[:, E2E], result.e2e_mean_xy_m[on])
    half = 0.5 * result.plan_mean_xy_m[on] + 0.5 * means[:, CV]
    np.testing.assert_allclose(result.mean_xy_m[on], half, atol=1e-9)
    # the filter's constant velocity: its steps evenly spaced, its first near the agent
    spacing = np.diff(means[:, CV], axis=1)
    assert np.abs(np.hypot(*spacing.T) - np.hypot(*spacing[:, :1].T)).max() < 0.05
    now = scene.obs(0, 26)
    here = np.array([now.xy_m[list(now.ids).index(result.ids[i])] for i in on])
    assert np.hypot(*(means[:, CV, 0] - here).T).max() < 3.0
    # plan only stays the plan alone whatever its scene's losses say
    plan_only.process(scene.obs(0, 25))
    alone = plan_only.process(scene.obs(0, 26))
    rows = [i for i, s in enumerate(alone.sources) if s is Source.PLAN]
    assert alone.plan_weight == 1.0 and rows
    np.testing.assert_array_equal(alone.mean_xy_m[rows], alone.plan_mean_xy_m[rows])


def test_the_published_std_is_the_mixtures_and_widens_where_the_sources_part() -> None:
    rng = np.random.default_rng(0)
    # one row, one step: plan, e2e and cv (1, 3, 1, 2)
    means = np.array([[[[1.0, -2.0]], [[0.0, 1.0]], [[-1.0, 0.5]]]])
    stds = np.array([[[[0.5, 0.3]], [[0.2, 0.4]], [[0.3, 0.3]]]])
    shares = np.array([0.25, 0.5, 0.25])
    mean, std = blend(shares, means, stds)
    # draws from the mixture: each source's Gaussian at its share
    n = 400_000
    which = rng.choice(3, size=n, p=shares)
    draws = means[0, which, 0] + stds[0, which, 0] * rng.standard_normal((n, 2))
    np.testing.assert_allclose(mean[0, 0], draws.mean(axis=0), atol=0.01)
    np.testing.assert_allclose(std[0, 0], draws.std(axis=0), rtol=0.01)
    agreeing = blend(shares, np.repeat(means[:, 1:2], 3, axis=1), stds)[1]
    assert (std > agreeing).all()  # the same stds, the sources apart: wider
