"""Max-ent IRL of the planner's weights: exact likelihood, gradient, recovery, files."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from plan_cases import CURVED, LIMIT_MPS, STRAIGHT, Mover, make_sample
from scipy.stats import multivariate_normal

from predictors.planning.config import FEATURE_NAMES, SAFETY, CostWeights, PlannerConfig
from predictors.planning.features import feature_terms
from predictors.planning.irl import (
    Demonstrations,
    GaussianTerms,
    IrlConfig,
    demonstrations,
    fit_demonstrations,
    fit_irl,
    load_weights,
    log_likelihood,
    sample_about_plan,
    save_weights,
)
from predictors.planning.planner import PlanningPredictor
from replay.geometry import ReferencePath
from replay.samples import sample_fingerprint

CONFIG = PlannerConfig()
TRUE_WEIGHTS = CostWeights(
    theta=np.array([0.15, 0.3, 0.1, 0.008, 3.0, 0.08]),
    feature_scale=np.ones(6),
    lateral_std_m=np.full(30, 0.3),
)
STOP_PATH = ReferencePath.from_polyline(
    "stop", np.array([[0.0, 0.0], [400.0, 0.0]]), LIMIT_MPS, stop_s_m=(150.0,)
)
# theta recovery: every fitted weight within this fraction of the true one, the scale
# included (beta is folded into theta and the data are drawn with beta = 1); the
# measured worst case over seeds 0-2 is 11 % (the safety weight)
RECOVERY_TOLERANCE = 0.15


def _scenes(count: int, seed: int) -> list:
    """Free-road agents (straight and curved), close followers of a slower leader, and
    agents approaching a stop line, with varied speeds and accelerations."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        v0, a0 = rng.uniform(3.0, 12.0), rng.uniform(-0.8, 0.8)
        if i % 4 == 0:
            path = CURVED if i % 2 else STRAIGHT
            out.append(make_sample(Mover(path, rng.uniform(20, 40), v0, a0), frame_id=i))
        elif i % 4 in (1, 2):
            lead_v = max(v0 - rng.uniform(0.0, 4.0), 0.0)
            leader = Mover(STRAIGHT, 50.0 + 4.5 + rng.uniform(1.0, 8.0), lead_v)
            out.append(make_sample(Mover(STRAIGHT, 50.0, v0, a0), (leader,), frame_id=i))
        else:
            start = 150.0 - rng.uniform(15.0, 45.0)
            out.append(make_sample(Mover(STOP_PATH, start, v0, a0), frame_id=i))
    return out


def _with_max_ent_futures(samples: list, weights: CostWeights, seed: int) -> list:
    """The samples with futures drawn from the max-ent Gaussian about the planner's
    optimum for `weights`, keeping those whose optimum binds no constraint (there
    the max-ent distribution is that Gaussian, the IRL leaving constraints out)."""
    predictor = PlanningPredictor(CONFIG, weights)
    requests = predictor.requests(samples)
    terms = feature_terms(requests, CONFIG)
    x_opt = predictor.solve(terms)[0]
    x = sample_about_plan(terms, x_opt, weights.effective_theta, np.random.default_rng(seed))
    keep = np.all(x_opt < terms.stop_bound_m - 1e-3, axis=1)
    return [
        dataclasses.replace(s, future_xy_m=s.reference_path.point(r.s0_m + x[i], np.zeros(30)))
        for i, (s, r) in enumerate(zip(samples, requests))
        if keep[i]
    ]


@pytest.fixture(scope="module")
def training() -> list:
    return _with_max_ent_futures(_scenes(420, seed=0), TRUE_WEIGHTS, seed=1)


@pytest.fixture(scope="module")
def fitted(training: list):
    return fit_irl(training, IrlConfig(planner=CONFIG), neighbour_weights=TRUE_WEIGHTS)


# ---- the likelihood ---------------------------------------------------------------


def _small_demos(count: int = 4) -> Demonstrations:
    samples = _with_max_ent_futures(_scenes(3 * count, seed=5), TRUE_WEIGHTS, seed=6)[:count]
    return demonstrations(samples, CONFIG, TRUE_WEIGHTS)


def test_log_likelihood_gradient_matches_finite_differences() -> None:
    demos = _small_demos()
    data = GaussianTerms.from_demonstrations(demos, np.ones(6))
    phi = torch.log(torch.tensor(TRUE_WEIGHTS.theta, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: log_likelihood(p, data), (phi,), eps=1e-4, atol=1e-4)


def test_log_likelihood_is_the_gaussian_about_the_planner_optimum() -> None:
    """For demonstrations whose hinge is inactive, the exact likelihood is the density
    of N(planner optimum, precision^-1), computed independently here."""
    demos = _small_demos(6)
    data = GaussianTerms.from_demonstrations(demos, np.ones(6))
    ll = log_likelihood(torch.log(torch.tensor(TRUE_WEIGHTS.theta)), data).numpy()
    planned = PlanningPredictor(CONFIG, TRUE_WEIGHTS).solve(demos.terms)[0]
    precision = demos.terms.precision(TRUE_WEIGHTS.effective_theta, demos.x_m)
    hinge_free = ~demos.terms.laplace_mask(demos.x_m)[:, SAFETY].any(axis=1)
    hinge_free &= ~demos.terms.laplace_mask(planned)[:, SAFETY].any(axis=1)
    assert hinge_free.sum() >= 3
    for i in np.flatnonzero(hinge_free):
        cov = np.linalg.inv(precision[i])
        expected = multivariate_normal(planned[i], cov).logpdf(demos.x_m[i])
        assert ll[i] == pytest.approx(expected, abs=0.05)


# ---- recovery ---------------------------------------------------------------------


def test_theta_is_recovered_from_max_ent_demonstrations(training: list, fitted) -> None:
    ratio = fitted.weights.effective_theta / TRUE_WEIGHTS.effective_theta
    assert len(training) >= 300
    assert np.all(np.abs(ratio - 1.0) < RECOVERY_TOLERANCE), dict(zip(FEATURE_NAMES, ratio))
    trace = fitted.log_likelihood_trace
    assert trace[-1] > trace[0] and fitted.training_log_likelihood == trace[-1]
    assert fitted.num_samples == len(training) and fitted.fit_time_s > 0


def test_safety_hinge_is_in_play_in_the_data(training: list) -> None:
    """The recovery above covers the hinge: for many demonstrations the planner's
    optimum is within the safety distance, where the hinge's weight shows."""
    demos = demonstrations(training, CONFIG, TRUE_WEIGHTS)
    x_opt = PlanningPredictor(CONFIG, TRUE_WEIGHTS).solve(demos.terms)[0]
    active = demos.terms.laplace_mask(x_opt)[:, SAFETY].any(axis=1)
    assert active.mean() > 0.2


def test_lateral_std_is_fitted_from_the_residuals() -> None:
    samples = _scenes(60, seed=3)
    rng = np.random.default_rng(4)
    noisy = []
    for s in samples:
        path = s.reference_path
        s_future, _ = path.project_trajectory(s.future_xy_m)
        lateral = rng.normal(0.0, 0.4, 30)
        noisy.append(dataclasses.replace(s, future_xy_m=path.point(s_future, lateral)))
    result = fit_irl(noisy, IrlConfig(planner=CONFIG, max_iter=5))
    assert np.mean(result.weights.lateral_std_m) == pytest.approx(0.4, rel=0.15)


# ---- files and metadata -----------------------------------------------------------


def test_weights_round_trip_through_json(tmp_path: Path, fitted, training: list) -> None:
    path = tmp_path / "planner_weights.json"
    fitted.save(path)
    doc = json.loads(path.read_text())
    assert doc["feature_names"] == list(FEATURE_NAMES)
    meta = doc["metadata"]
    assert meta["data_fingerprint"] == sample_fingerprint(training)
    assert meta["training_log_likelihood"] == fitted.training_log_likelihood
    assert meta["irl_config"]["planner"]["solver"] == "OSQP"
    weights, metadata = load_weights(path)
    assert weights == fitted.weights and metadata == meta


def test_weights_file_with_other_features_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "w.json"
    save_weights(path, TRUE_WEIGHTS)
    doc = json.loads(path.read_text())
    doc["feature_names"] = ["speed", "goal"]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="features"):
        load_weights(path)


def test_fingerprint_changes_with_the_data() -> None:
    samples = _scenes(3, seed=0)
    moved = [dataclasses.replace(samples[0], future_xy_m=samples[0].future_xy_m + 0.01)]
    assert sample_fingerprint(samples) == sample_fingerprint(list(samples))
    assert sample_fingerprint(samples) != sample_fingerprint(moved + samples[1:])


def test_fit_needs_samples_and_valid_config() -> None:
    with pytest.raises(ValueError, match="at least one"):
        fit_irl([])
    with pytest.raises(ValueError, match="max_iter"):
        IrlConfig(max_iter=0)


def test_fit_demonstrations_on_the_planners_own_terms() -> None:
    """The lower-level entry takes prebuilt demonstrations (used by the benchmark)."""
    demos = _small_demos(8)
    result = fit_demonstrations(demos, IrlConfig(planner=CONFIG, max_iter=50))
    assert result.weights.theta.shape == (6,) and np.all(result.weights.theta > 0)
    assert result.num_samples == 8
