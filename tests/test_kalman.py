"""The constant-velocity Kalman filter: baseline, state estimator, online form."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from motion_samples import make_samples

from predictors.kalman import (
    CvKalman,
    CvPredictor,
    CvRoutePredictor,
    KalmanConfig,
    filterpy_filter,
)
from predictors.prediction import ade_m, fde_m
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES, HISTORY_FRAMES

STRAIGHT_CASES = {
    # (heading deg, speed m/s, start x, start y)
    "east_10mps": (0.0, 10.0, 0.0, 0.0),
    "north_west_3mps": (135.0, 3.0, 1200.0, -3400.0),
    "south_25mps": (-90.0, 25.0, 5.0, 5.0),
    "standing": (30.0, 0.0, 10.0, 20.0),
}


def _line(heading_deg: float, speed_mps: float, x0: float, y0: float, frames: int) -> np.ndarray:
    t = np.arange(frames) * FRAME_PERIOD_S
    direction = np.array([np.cos(np.deg2rad(heading_deg)), np.sin(np.deg2rad(heading_deg))])
    return np.array([x0, y0]) + speed_mps * t[:, None] * direction


@pytest.mark.parametrize("case", STRAIGHT_CASES.values(), ids=list(STRAIGHT_CASES))
def test_constant_speed_straight_line_is_predicted_almost_exactly(case: tuple) -> None:
    xy = _line(*case, frames=HISTORY_FRAMES + FUTURE_FRAMES)
    pred = CvPredictor().predict_histories(xy[None, :HISTORY_FRAMES])
    assert pred.mean_xy_m.shape == pred.std_xy_m.shape == (1, FUTURE_FRAMES, 2)
    assert ade_m(pred, xy[None, HISTORY_FRAMES:])[0] < 0.05
    assert fde_m(pred, xy[None, HISTORY_FRAMES:])[0] < 0.1
    assert np.all(np.diff(pred.std_xy_m[0, :, 0]) > 0)  # uncertainty grows with the horizon


def test_baseline_is_worse_on_curves_than_on_lines() -> None:
    samples = make_samples(40, seed=3)
    pred = CvPredictor().predict_samples(samples)
    err = ade_m(pred, np.stack([s.future_xy_m for s in samples]))
    assert err.shape == (len(samples),) and np.all(err >= 0)
    assert err.mean() > 0.3  # arcs and speed changes are not constant velocity


def test_route_baseline_carries_the_filter_along_the_path() -> None:
    samples = make_samples(40, seed=3)
    truth = np.stack([s.future_xy_m for s in samples])
    straight = CvPredictor().predict_samples(samples)
    along = CvRoutePredictor().predict_samples(samples)
    assert along.predictor == "cv_route"
    np.testing.assert_array_equal(along.std_xy_m, straight.std_xy_m)  # the filter's
    assert ade_m(along, truth).mean() < 0.6 * ade_m(straight, truth).mean()  # the arcs
    state = CvKalman().filter_state(np.stack([s.history_xy_m for s in samples]))
    for sample, mean, speed, now in zip(samples, along.mean_xy_m, state.speed_mps, state.xy_m):
        s_m, d_m = sample.reference_path.project(np.vstack([now, mean]))
        # each step the filter's speed further along, at the offset the agent has now
        np.testing.assert_allclose(np.diff(s_m), speed * FRAME_PERIOD_S, atol=0.01)
        np.testing.assert_allclose(d_m, d_m[0], atol=1e-4)


def test_process_noise_is_filterpys_white_noise_acceleration() -> None:
    config = KalmanConfig(accel_std_mps2=2.0)
    want = Q_discrete_white_noise(
        dim=2, dt=FRAME_PERIOD_S, var=4.0, block_size=2, order_by_dim=False
    )
    np.testing.assert_allclose(config.process_noise, want, atol=1e-15)


def _random_histories(rng: np.random.Generator, n: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    xy = np.cumsum(rng.normal([0.8, -0.3], 0.4, (n, h, 2)), axis=1) + rng.uniform(
        -50, 50, (n, 1, 2)
    )
    valid = np.ones((n, h), dtype=bool)
    valid[1, :4] = False  # enters late
    valid[2, [3, 6, 7]] = False  # missed detections
    valid[3, :-1] = False  # seen once
    return xy, valid


def _filterpy_run(config: KalmanConfig, xy: np.ndarray, valid: np.ndarray) -> tuple:
    first = int(np.flatnonzero(valid)[0])
    kf = filterpy_filter(config, xy[first])
    means, covs = [kf.x.copy()], [kf.P.copy()]
    for t in range(first + 1, len(xy)):
        kf.predict()
        kf.update(xy[t] if valid[t] else None)
        means.append(kf.x.copy())
        covs.append(kf.P.copy())
    means, covs = np.array(means), np.array(covs)
    smooth_means, smooth_covs, _, _ = kf.rts_smoother(means, covs)
    return first, means, covs, smooth_means, smooth_covs


def test_batched_filter_and_smoother_match_filterpy() -> None:
    rng = np.random.default_rng(0)
    config = KalmanConfig(position_std_m=0.3, accel_std_mps2=2.5)
    kalman = CvKalman(config)
    xy, valid = _random_histories(rng, 6, 12)
    means, covs, started = kalman.filter_history(xy, valid)
    smooth_means, smooth_covs, _ = kalman.smooth_history(xy, valid)
    for i in range(len(xy)):
        first, m, p, sm, sp = _filterpy_run(config, xy[i], valid[i])
        assert not started[i, :first].any() and started[i, first:].all()
        assert np.isnan(means[i, :first]).all()
        np.testing.assert_allclose(means[i, first:], m, atol=1e-9)
        np.testing.assert_allclose(covs[i, first:], p, atol=1e-9)
        np.testing.assert_allclose(smooth_means[i, first:], sm, atol=1e-9)
        np.testing.assert_allclose(smooth_covs[i, first:], sp, atol=1e-9)


def test_online_form_matches_the_history_filter() -> None:
    rng = np.random.default_rng(1)
    kalman = CvKalman()
    xy, _ = _random_histories(rng, 5, 10)
    valid = np.ones((5, 10), dtype=bool)
    valid[2, 4] = False
    state = kalman.init(xy[:, 0])
    for t in range(1, 10):
        state = kalman.update(state, xy[:, t], valid[:, t])
    offline = kalman.filter_state(xy, valid)
    np.testing.assert_allclose(state.mean, offline.mean, atol=1e-12)
    np.testing.assert_allclose(state.cov, offline.cov, atol=1e-12)
    pred = kalman.predict(state, steps=7)
    want = CvPredictor(future_frames=7).predict_histories(xy, valid)
    np.testing.assert_allclose(pred.mean_xy_m, want.mean_xy_m, atol=1e-12)
    assert pred.steps == 7 and state.speed_mps.shape == (5,)
    # predict does not change the state it is given (states are values).
    again = kalman.predict(state, steps=7)
    np.testing.assert_array_equal(again.mean_xy_m, pred.mean_xy_m)


def test_estimator_cleans_speed_and_heading_from_noisy_histories() -> None:
    """Experiment III's noise: N(0.5 m, 0.1 m) added to each history coordinate."""
    rng = np.random.default_rng(2)
    n = 300
    speed = rng.uniform(3.0, 15.0, n)
    heading = rng.uniform(-np.pi, np.pi, n)
    t = np.arange(HISTORY_FRAMES) * FRAME_PERIOD_S
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    clean = speed[:, None, None] * t[None, :, None] * direction[:, None, :]
    noisy = clean + rng.normal(0.5, 0.1, clean.shape)
    est = CvKalman().estimate(noisy)
    raw_velocity = (noisy[:, -1] - noisy[:, -2]) / FRAME_PERIOD_S  # finite difference
    raw_speed_err = np.abs(np.hypot(*raw_velocity.T) - speed)
    speed_err = np.abs(est.speed_mps - speed)
    assert np.sqrt(np.mean(speed_err**2)) < 0.4 * np.sqrt(np.mean(raw_speed_err**2))
    heading_err = np.abs(np.angle(np.exp(1j * (est.heading_rad - heading))))
    assert np.percentile(heading_err, 95) < np.deg2rad(5.0)
    assert est.smoothed_xy_m.shape == (n, HISTORY_FRAMES, 2)


def test_slow_agents_take_the_fallback_heading() -> None:
    xy = np.stack([_line(0.0, 0.0, 0.0, 0.0, 10), _line(90.0, 8.0, 0.0, 0.0, 10)])
    est = CvKalman().estimate(xy, fallback_heading_rad=np.array([1.0, 2.0]))
    assert est.heading_rad[0] == pytest.approx(1.0)
    assert est.heading_rad[1] == pytest.approx(np.pi / 2, abs=1e-3)


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="position_std_m"):
        KalmanConfig(position_std_m=0.0)
    with pytest.raises(ValueError, match="at least one valid"):
        CvKalman().filter_history(np.zeros((1, 5, 2)), np.zeros((1, 5), dtype=bool))


def test_predict_and_the_track_stores_step_agree_with_the_plain_formulas() -> None:
    """predict's one-product variance and advance_and_correct equal the textbook
    F^k P F^kT + Q_k and advance-then-correct of the selected rows."""
    rng = np.random.default_rng(4)
    kalman = CvKalman()
    a = rng.normal(size=(6, 4, 4))
    cov = a @ np.swapaxes(a, 1, 2) + np.eye(4)
    mean = rng.normal(size=(6, 4)) * 10
    state = kalman.init(mean[:, :2])
    state = type(state)(mean, cov)
    pred = kalman.predict(state, steps=5)
    f, q = kalman.config.transition, kalman.config.process_noise
    f_k, q_k = np.eye(4), np.zeros((4, 4))
    for k in range(5):
        f_k, q_k = f @ f_k, f @ q_k @ f.T + q
        var = np.einsum("ij,njl,il->ni", f_k[:2], cov, f_k[:2]) + np.diag(q_k)[:2]
        np.testing.assert_allclose(pred.mean_xy_m[:, k], mean @ f_k[:2].T, atol=1e-12)
        np.testing.assert_allclose(pred.std_xy_m[:, k], np.sqrt(var), rtol=1e-12)
    rows = np.array([0, 3, 4])
    z = rng.normal(size=(3, 2))
    got_mean, got_cov = kalman.advance_and_correct(mean, cov, 2, rows, z)
    prior = kalman.advance(state, 2)
    post = kalman.correct(prior.select(rows), z)
    np.testing.assert_allclose(got_mean[rows], post.mean, atol=1e-12)
    np.testing.assert_allclose(got_cov[rows], post.cov, atol=1e-12)
    others = [1, 2, 5]
    np.testing.assert_allclose(got_mean[others], prior.mean[others], atol=1e-12)
    np.testing.assert_array_equal(state.mean, mean)  # the inputs are left as they were
    # every row observed, in another order than the rows': each its own observation
    every = np.array([4, 1, 5, 0, 3, 2])
    z_every = rng.normal(size=(6, 2))
    all_mean, all_cov = kalman.advance_and_correct(mean, cov, 1, every, z_every)
    post = kalman.correct(kalman.advance(state).select(every), z_every)
    np.testing.assert_allclose(all_mean[every], post.mean, atol=1e-12)
    np.testing.assert_allclose(all_cov[every], post.cov, atol=1e-12)
    with pytest.raises(ValueError, match="steps"):
        kalman.advance_and_correct(mean, cov, 0, rows, z)
