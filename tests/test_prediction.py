"""The shared prediction type, its density and the displacement metrics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from predictors.prediction import (
    EnsemblePrediction,
    Prediction,
    ade_m,
    concat_predictions,
    disagreement_m2,
    fde_m,
)


def test_ade_and_fde_by_hand() -> None:
    truth = np.zeros((2, 3, 2))
    mean = np.array([[[3.0, 4.0], [0.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])
    pred = Prediction(mean, np.ones_like(mean))
    np.testing.assert_allclose(ade_m(pred, truth), [2.0, 2.0])
    np.testing.assert_allclose(fde_m(pred, truth), [1.0, 3.0])
    np.testing.assert_allclose(ade_m(mean, truth), [2.0, 2.0])  # plain arrays work too
    with pytest.raises(ValueError, match="truth"):
        ade_m(pred, truth[:, :2])


def test_log_density_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(3, 4, 2))
    std = rng.uniform(0.2, 2.0, (3, 4, 2))
    rho = rng.uniform(-0.9, 0.9, (3, 4))
    truth = mean + rng.normal(size=mean.shape)
    pred = Prediction(mean, std, rho)
    got = pred.log_density(truth)
    cov = pred.covariance_m2()
    for b in range(3):
        for t in range(4):
            want = multivariate_normal(mean[b, t], cov[b, t]).logpdf(truth[b, t])
            assert got[b, t] == pytest.approx(want, rel=1e-10)
    # A prefix of the future can be scored (the online detector's first m steps).
    np.testing.assert_allclose(pred.log_density(truth[:, :2]), got[:, :2])
    independent = Prediction(mean, std)
    want = multivariate_normal(mean[0, 0], np.diag(std[0, 0] ** 2)).logpdf(truth[0, 0])
    assert independent.log_density(truth)[0, 0] == pytest.approx(want, rel=1e-10)


def test_invalid_predictions_are_refused() -> None:
    mean = np.zeros((2, 5, 2))
    with pytest.raises(ValueError, match="std_xy_m must be > 0"):
        Prediction(mean, np.zeros_like(mean))
    with pytest.raises(ValueError, match="rho"):
        Prediction(mean, np.ones_like(mean), np.ones((2, 5)))
    with pytest.raises(ValueError, match="mean_xy_m"):
        Prediction(np.zeros((5, 2)), np.ones((5, 2)))


def test_select_and_concat_round_trip() -> None:
    rng = np.random.default_rng(1)
    pred = Prediction(rng.normal(size=(5, 3, 2)), rng.uniform(0.1, 1, (5, 3, 2)), predictor="x")
    again = concat_predictions([pred.select(slice(0, 2)), pred.select([2, 3, 4])])
    assert again == pred


def test_disagreement_is_the_larger_variance_of_final_positions() -> None:
    # Members' final points of one agent: x = 0, 2, 4 (var 8/3), y = 1, 1, 2 (var 2/9).
    final = np.array([[[0.0, 1.0]], [[2.0, 1.0]], [[4.0, 2.0]]])
    np.testing.assert_allclose(disagreement_m2(final), [8.0 / 3.0])
    mean = np.repeat(final[:, :, None, :], 4, axis=2)
    members = EnsemblePrediction(mean, np.ones_like(mean), predictor="lstm")
    np.testing.assert_allclose(members.disagreement_m2, [8.0 / 3.0])
    mix = members.mixture()
    np.testing.assert_allclose(mix.mean_xy_m[0, -1], [2.0, 4.0 / 3.0])
    np.testing.assert_allclose(mix.std_xy_m[0, -1] ** 2, [1.0 + 8.0 / 3.0, 1.0 + 2.0 / 9.0])
    assert members.member(1).predictor == "lstm[1]"
