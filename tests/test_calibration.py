"""detectors.calibration: the offline conformal fit, the online ACI calibrator,
its file, and its vectorised update against a per-agent loop."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from detectors.calibration import (
    LEVELS,
    SOURCES,
    TAIL_MAX,
    CalibrationFileError,
    OfflineCalibration,
    OnlineCalibrationConfig,
    OnlineCalibrator,
    TailShape,
    conformal_scale,
    coverage_by_bucket,
    gaussian_radius,
    normalised_radius,
    region_radii,
    region_radius,
    replay_stream,
)
from predictors.prediction import Prediction
from replay.types import FUTURE_FRAMES, Source

F = FUTURE_FRAMES


def _std(n: int) -> np.ndarray:
    """(n, F, 2) stds growing with the horizon, different per axis."""
    ramp = np.linspace(0.2, 3.0, F)
    return np.stack([ramp, 0.5 * ramp + 0.1], -1)[None].repeat(n, 0)


def _predictions(
    rng: np.random.Generator, n: int, factor: np.ndarray | float, rho: float = 0.0
) -> tuple[Prediction, np.ndarray]:
    """n predictions whose true errors are `factor` ((F,) or a number) times
    wider than their stds say, and the truth."""
    std = _std(n)
    truth = rng.normal(0.0, 10.0, size=(n, F, 2))
    a = rng.normal(size=(n, F))
    b = rng.normal(size=(n, F))
    z = np.stack([a, rho * a + np.sqrt(1 - rho**2) * b], -1)
    err = z * std * np.asarray(factor, dtype=float).reshape(-1, 1)[None, :F]
    rho_arr = np.full((n, F), rho) if rho else None
    return Prediction(truth + err, std, rho_arr), truth


def test_the_regions_are_the_2d_gaussians_68_and_95_percent_ellipses() -> None:
    assert region_radius(LEVELS[0]) == pytest.approx(1.5152, abs=1e-4)
    assert region_radius(LEVELS[1]) == pytest.approx(2.4860, abs=1e-4)
    rng = np.random.default_rng(0)
    pred, truth = _predictions(rng, 20000, 1.0, rho=0.6)
    d = normalised_radius(pred, truth)
    for p in LEVELS:
        assert coverage_by_bucket(d, 1.0, p) == pytest.approx([p] * 3, abs=0.01)


def test_the_offline_fit_makes_a_miscalibrated_gaussian_cover_at_nominal() -> None:
    rng = np.random.default_rng(1)
    factor = np.linspace(2.0, 0.7, F)  # too narrow early, too wide late
    val, val_truth = _predictions(rng, 3000, factor)
    test, test_truth = _predictions(rng, 3000, factor)
    fit = OfflineCalibration.fit({Source.PLAN: normalised_radius(val, val_truth)})
    np.testing.assert_allclose(fit.scale(Source.PLAN), factor, rtol=0.08)
    np.testing.assert_array_equal(fit.scale(Source.E2E), np.ones(F))  # not fitted: as it is
    d = normalised_radius(test, test_truth)
    for p in LEVELS:
        raw = coverage_by_bucket(d, 1.0, p)
        calibrated = coverage_by_bucket(d, fit.scale(Source.PLAN), p)
        assert abs(raw[0] - p) > 0.2  # the raw stds are far off early
        np.testing.assert_allclose(calibrated, p, atol=0.03)


def test_one_scale_splits_the_miss_of_heavy_tails_between_the_levels() -> None:
    rng = np.random.default_rng(2)
    d = np.hypot(*rng.standard_t(3, size=(2, 50000)))  # heavier tails than a Gaussian
    best, own = conformal_scale(d)
    assert own[0] < best < own[1]
    errors = [abs(float(np.mean(d <= best * region_radius(p))) - p) for p in LEVELS]
    assert errors[0] == pytest.approx(errors[1], abs=0.005)
    # a single level: the split-conformal quantile
    single, (q,) = conformal_scale(d, [0.9])
    assert single == pytest.approx(q, rel=1e-3)


def _student_t_errors(
    rng: np.random.Generator, shape: tuple[int, ...], dof: float, std: np.ndarray | float = 1.0
) -> np.ndarray:
    """(*shape, 2) bivariate Student-t errors with `dof` degrees of freedom and
    per-axis std `std` (a Gaussian over a shared chi-square mixing variable)."""
    z = rng.normal(size=(*shape, 2))
    w = np.sqrt(rng.chisquare(dof, size=shape) / dof)[..., None]
    return z / w * np.sqrt((dof - 2) / dof) * std


def test_the_student_t_regions_cover_at_their_levels_and_tail_0_is_the_gaussian() -> None:
    rng = np.random.default_rng(11)
    for dof in (2.5, 4.0, 10.0):
        d = np.hypot(*np.moveaxis(_student_t_errors(rng, (200_000,), dof), -1, 0))
        for p in LEVELS:
            assert np.mean(d <= region_radius(p, 1 / dof)) == pytest.approx(p, abs=0.004)
        # the Gaussian 1-sigma region (tail 0) of the same std holds more: a
        # t is more peaked than the Gaussian of its std
        assert np.mean(d <= region_radius(LEVELS[0])) > LEVELS[0] + 0.02
    # a t's radius read as a Gaussian's: inside the same regions at every level
    d = np.linspace(0.0, 8.0, 4001)
    for tail in (0.0, 0.1, 0.3, TAIL_MAX):
        g = gaussian_radius(d, tail)
        for p in (0.3, *LEVELS, 0.99):
            np.testing.assert_array_equal(
                d <= region_radius(p, tail) * (1 - 1e-12), g <= region_radius(p) * (1 - 1e-12)
            )
    np.testing.assert_array_equal(gaussian_radius(d, 0.0), d)
    assert region_radius(LEVELS[0], 0.0) == pytest.approx(1.5152, abs=1e-4)
    np.testing.assert_allclose(region_radii(LEVELS[1], [0.0, 1e-9]), 2.4860, atol=1e-4)


def test_the_tail_shape_hits_both_radii_where_a_student_t_can() -> None:
    shape = TailShape()
    tail = np.array([0.0, 0.05, 0.2, TAIL_MAX])
    scale = np.array([1.0, 0.7, 2.0, 1.3])
    r_low = scale * region_radii(LEVELS[0], tail)
    r_high = scale * region_radii(LEVELS[1], tail)
    got_scale, got_tail = shape.fit(r_low, r_high)
    np.testing.assert_allclose(got_tail, tail, atol=1e-4)
    np.testing.assert_allclose(got_scale, scale, rtol=1e-4)
    # lighter than a Gaussian, or heavier than TAIL_MAX: the nearest tail, the
    # scale between the two levels' own
    light_scale, light_tail = shape.fit(np.array([1.0 * 1.5152]), np.array([0.8 * 2.4860]))
    assert light_tail[0] == 0.0 and 0.8 < light_scale[0] < 1.0
    heavy_scale, heavy_tail = shape.fit(np.array([1.0]), np.array([10.0]))
    assert heavy_tail[0] == TAIL_MAX
    assert 1.0 / region_radius(LEVELS[0], TAIL_MAX) < heavy_scale[0]
    assert heavy_scale[0] < 10.0 / region_radius(LEVELS[1], TAIL_MAX)
    with pytest.raises(ValueError, match="two rising levels"):
        TailShape([0.9])


def test_the_offline_fit_meets_both_levels_of_heavy_tails_where_one_gaussian_cannot() -> None:
    rng = np.random.default_rng(12)
    std = _std(1)[0]  # (F, 2)

    def radii(n: int) -> np.ndarray:
        err = _student_t_errors(rng, (n, F), 4.0, 1.7 * std)  # too wide and heavy-tailed
        return np.hypot(*np.moveaxis(err / std, -1, 0))

    fit = OfflineCalibration.fit({Source.PLAN: radii(4000)})
    np.testing.assert_allclose(fit.tail(Source.PLAN), 0.25, atol=0.07)  # nu = 4
    np.testing.assert_allclose(fit.scale(Source.PLAN), 1.7, rtol=0.1)
    test = radii(4000)
    gaussian = np.array([conformal_scale(test[:, j])[0] for j in range(F)])
    for p in LEVELS:
        fitted = coverage_by_bucket(test, fit.scale(Source.PLAN), p, tail=fit.tail(Source.PLAN))
        np.testing.assert_allclose(fitted, p, atol=0.015)
        # the best single Gaussian scale, fitted on the test radii themselves
        assert np.all(np.abs(coverage_by_bucket(test, gaussian, p) - p) > 0.02)


def test_the_online_calibrator_learns_the_tails_of_a_stream() -> None:
    rng = np.random.default_rng(13)
    agents, frames = 20, 500
    pos = np.cumsum(rng.normal(size=(agents, frames + F + 1, 2)), axis=1)
    std = _std(agents)
    calibrator = OnlineCalibrator()
    state = calibrator.init()
    ids = np.arange(agents)
    radius, scales, tails = [], [], []
    for t in range(frames):
        calibrator.update(state, t, ids, pos[:, t])
        truth = pos[:, t + 1 : t + F + 1]
        pred = Prediction(truth - _student_t_errors(rng, (agents, F), 3.0, std), std)
        scales.append(calibrator.scale(state, Source.E2E))
        tails.append(calibrator.tail(state, Source.E2E))
        radius.append(normalised_radius(pred, truth))
        calibrator.add(state, Source.E2E, pred, t, ids)
    late = slice(200, None)
    d = np.stack(radius)[late].reshape(-1, F)
    published = np.repeat(np.array(scales)[late], agents, axis=0)
    tail = np.repeat(np.array(tails)[late], agents, axis=0)
    assert np.median(tail) > 0.2  # nu = 3: a tail of 1/3 (TAIL_MAX clips at 0.4)
    for p in LEVELS:
        covered = coverage_by_bucket(d, published, p, 1, tail)
        assert np.all(np.abs(covered - p) < 0.04)
    # the same stds read as Gaussians: the 1-sigma region holds far too much
    assert np.mean(coverage_by_bucket(d, published, LEVELS[0], 1)) > LEVELS[0] + 0.08


def _stream(
    rng: np.random.Generator, agents: int, frames: int, factor_at: object
) -> tuple[np.ndarray, list[Prediction]]:
    """positions (A, T + F + 1, 2) and, per frame t, each agent's prediction of
    frames t+1..t+F, its errors factor_at(t) times its std."""
    pos = np.cumsum(rng.normal(size=(agents, frames + F + 1, 2)), axis=1)
    std = _std(agents)
    preds = []
    for t in range(frames):
        truth = pos[:, t + 1 : t + F + 1]
        factor = float(factor_at(t))  # type: ignore[operator]
        preds.append(Prediction(truth + rng.normal(size=truth.shape) * std * factor, std))
    return pos, preds


def test_the_online_calibrator_recovers_coverage_after_an_abrupt_shift() -> None:
    rng = np.random.default_rng(3)
    agents, frames, shift = 20, 700, 300
    pos, preds = _stream(rng, agents, frames, lambda t: 1.0 if t < shift else 3.0)
    calibrator = OnlineCalibrator(config=OnlineCalibrationConfig(gamma=0.05))
    state = calibrator.init()
    ids = np.arange(agents)
    scales, radius = [], []
    for t in range(frames):
        calibrator.update(state, t, ids, pos[:, t])
        scale = calibrator.scale(state, Source.E2E)
        scales.append(scale)
        radius.append(normalised_radius(preds[t], pos[:, t + 1 : t + F + 1]))
        calibrator.add(state, Source.E2E, preds[t], t, ids)
    scale_t = np.array(scales)  # (T, F)
    d = np.stack(radius)  # (T, A, F)
    # before the shift the stds were right: the scale stays near 1
    assert np.all(np.abs(np.log(scale_t[100:shift])) < 0.25)
    # after it the errors are 3x wider: the scale moves up to about 3 ...
    np.testing.assert_allclose(scale_t[-1], 3.0, rtol=0.25)
    assert np.all(scale_t[shift + 100 :].mean(axis=0) > scale_t[shift - 50 : shift].mean(axis=0))
    # ... and the published regions cover at nominal again, once adapted
    late = d[shift + 100 :].reshape(-1, F)
    published = np.repeat(scale_t[shift + 100 :], agents, axis=0)
    for p in LEVELS:
        raw = coverage_by_bucket(late, 1.0, p)
        assert np.all(raw < p - 0.25)
        np.testing.assert_allclose(coverage_by_bucket(late, published, p), p, atol=0.05)


def test_the_online_scale_comes_down_when_the_errors_narrow() -> None:
    rng = np.random.default_rng(4)
    pos, preds = _stream(rng, 10, 400, lambda t: 0.5)
    offline = OfflineCalibration({s: np.full(F, 2.0) for s in SOURCES})  # 4x too wide
    calibrator = OnlineCalibrator(offline)
    state = calibrator.init()
    ids = np.arange(10)
    for t in range(400):
        calibrator.update(state, t, ids, pos[:, t])
        calibrator.add(state, Source.CV, preds[t], t, ids)
    np.testing.assert_allclose(calibrator.scale(state, Source.CV), 0.5, rtol=0.25)
    np.testing.assert_array_equal(calibrator.scale(state, Source.PLAN), np.full(F, 2.0))
    coverage = state.tally_coverage()[:, SOURCES.index(Source.CV)]
    assert coverage.shape == (2, F) and np.all(np.isfinite(coverage))


@dataclass(frozen=True)
class _Outstanding:
    made: int
    owner: int
    source: Source
    mean_xy_m: np.ndarray  # (F, 2)
    std_xy_m: np.ndarray
    rho: np.ndarray  # (F,)


def _reference_loop(
    calibrator: OnlineCalibrator,
    frames: list[tuple[int, np.ndarray, np.ndarray, list[tuple[Source, Prediction, np.ndarray]]]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The online update written plainly: a list of outstanding predictions,
    every agent and prediction visited in Python."""
    correction = np.zeros((len(SOURCES), calibrator.buckets))
    tail_correction = np.zeros_like(correction)
    resolved = np.zeros(correction.shape, dtype=np.int64)
    missed = np.zeros((len(LEVELS), *correction.shape), dtype=np.int64)
    outstanding: list[_Outstanding] = []
    config = calibrator.config
    alpha = [1 - p for p in LEVELS]
    for frame, ids, xy, adds in frames:
        count = np.zeros(correction.shape)
        error = np.zeros((len(LEVELS), *correction.shape))
        for agent, position in zip(ids.tolist(), xy):
            for item in outstanding:
                step = frame - item.made
                if item.owner != agent or not 1 <= step <= F:
                    continue
                j = step - 1
                src = SOURCES.index(item.source)
                b = j // calibrator.config.bucket_steps
                z = (position - item.mean_xy_m[j]) / item.std_xy_m[j]
                r = item.rho[j]
                q = (z[0] ** 2 - 2 * r * z[0] * z[1] + z[1] ** 2) / (1 - r**2)
                scale = calibrator.offline.scale(item.source)[j] * np.exp(correction[src, b])
                tail = calibrator.offline.tail(item.source)[j] + tail_correction[src, b]
                tail = min(max(tail, 0.0), TAIL_MAX)
                count[src, b] += 1
                resolved[src, b] += 1
                for k, p in enumerate(LEVELS):
                    miss = q > (scale * region_radius(p, tail)) ** 2
                    missed[k, src, b] += miss
                    error[k, src, b] += miss - alpha[k]
        seen = count > 0
        correction[seen] += config.gamma * (error[0] + error[1])[seen] / count[seen]
        correction = np.clip(correction, -config.max_log_correction, config.max_log_correction)
        tail_correction[seen] += config.gamma_tail * (error[1] - error[0])[seen] / count[seen]
        tail_correction = np.clip(tail_correction, -TAIL_MAX, TAIL_MAX)
        for source, pred, owners in adds:
            for i, owner in enumerate(owners.tolist()):
                outstanding.append(
                    _Outstanding(
                        frame,
                        owner,
                        source,
                        pred.mean_xy_m[i],
                        pred.std_xy_m[i],
                        pred.correlation[i],
                    )
                )
    return correction, tail_correction, resolved, missed


@pytest.mark.parametrize("correlated, bucket_steps", [(True, 10), (False, 1)])
def test_the_vectorised_update_equals_a_per_agent_loop(correlated: bool, bucket_steps: int) -> None:
    rng = np.random.default_rng(5)
    offline = OfflineCalibration(
        {s: np.exp(rng.normal(0, 0.3, F)) for s in (Source.E2E, Source.PLAN)},
        tails={Source.PLAN: rng.uniform(0.0, 0.3, F)},
    )
    calibrator = OnlineCalibrator(
        offline, OnlineCalibrationConfig(gamma=0.1, bucket_steps=bucket_steps, capacity=4)
    )
    agents = np.array([7, 3, 11, 42, 5])
    frames = []
    for t in range(50):
        here = agents[rng.random(agents.size) < 0.8]  # agents missing at some frames
        xy = rng.normal(0, 3, size=(here.size, 2))
        adds = []
        for source in (Source.E2E, Source.PLAN, Source.CV):
            who = here[rng.random(here.size) < 0.7]
            std = np.exp(rng.normal(0, 0.5, size=(who.size, F, 2)))
            rho = rng.uniform(-0.8, 0.8, size=(who.size, F))
            mean = rng.normal(0, 3, size=(who.size, F, 2))
            adds.append((source, Prediction(mean, std, rho if correlated else None), who))
        frames.append((t, here, xy, adds))
    state = calibrator.init()
    for t, ids, xy, adds in frames:
        calibrator.update(state, t, ids, xy)
        for source, pred, who in adds:
            calibrator.add(state, source, pred, t, who)
    assert state.capacity > 4  # the ring grew
    correction, tail_correction, resolved, missed = _reference_loop(calibrator, frames)
    np.testing.assert_array_equal(state.resolved, resolved)
    np.testing.assert_array_equal(state.missed, missed)
    np.testing.assert_allclose(state.log_correction, correction, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(state.tail_correction, tail_correction, rtol=1e-12, atol=1e-12)


def test_forgotten_agents_and_stale_predictions_resolve_nothing() -> None:
    calibrator = OnlineCalibrator()
    state = calibrator.init()
    pred = Prediction(np.zeros((2, F, 2)), np.ones((2, F, 2)))
    calibrator.add(state, Source.E2E, pred, 10, np.array([1, 2]))
    calibrator.forget(state, [2])
    calibrator.update(state, 11, np.array([1, 2]), np.zeros((2, 2)))
    assert state.resolved.sum() == 1
    calibrator.update(state, 10 + F + 1, np.array([1]), np.zeros((1, 2)))  # past the horizon
    assert state.resolved.sum() == 1
    nan_row = Prediction(np.full((1, F, 2), np.nan), np.ones((1, F, 2)))
    calibrator.add(state, Source.E2E, nan_row, 50, 3)
    assert state.outstanding(51) == 0  # the non-finite row is not watched, the others expired
    assert state.outstanding(11) == 1  # agent 1's prediction made at 10 (2's forgotten)
    with pytest.raises(ValueError, match="owner"):
        calibrator.update(state, 51, np.array([1, 2]), np.zeros((1, 2)))


def test_replay_stream_publishes_at_the_scale_of_each_frame() -> None:
    rng = np.random.default_rng(6)
    n = 300
    pred, truth = _predictions(rng, n, 2.0)
    made = np.sort(rng.integers(0, 900, n))
    calibrator = OnlineCalibrator()
    published, tails, state = replay_stream(calibrator, {Source.E2E: pred}, truth, made)
    scale = published[Source.E2E]
    assert scale.shape == (n, F) and tails[Source.E2E].shape == (n, F)
    np.testing.assert_array_equal(tails[Source.E2E][0], np.zeros(F))
    np.testing.assert_array_equal(scale[0], np.ones(F))  # nothing observed before the first
    assert np.all(scale[-50:] > 1.4)  # learnt that the stds are too narrow
    assert state.resolved[SOURCES.index(Source.E2E)].sum() == n * F


def test_a_calibration_round_trips_through_its_json_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    val, truth = _predictions(rng, 500, 1.5)
    fit = OfflineCalibration.fit(
        {s: normalised_radius(val, truth) for s in SOURCES}, meta={"experiment": 2}
    )
    path = tmp_path / "calibration.json"
    fit.save(path)
    back = OfflineCalibration.load(path)
    for s in SOURCES:
        np.testing.assert_array_equal(back.scale(s), fit.scale(s))
        np.testing.assert_array_equal(back.tail(s), fit.tail(s))
        np.testing.assert_array_equal(back.level_scales[s], fit.level_scales[s])
    assert back.levels == fit.levels and back.samples == fit.samples
    assert back.meta == {"experiment": 2}
    assert not list(tmp_path.glob(".*.part"))  # written atomically, nothing left behind


def test_a_version_1_calibration_file_is_read_as_gaussian(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    scales = np.linspace(0.8, 1.6, F)
    doc = {
        "format": "hybrid-predict calibration",
        "version": 1,
        "levels": list(LEVELS),
        "steps": F,
        "scales": {"plan": scales.tolist()},
    }
    path.write_text(json.dumps(doc))
    back = OfflineCalibration.load(path)
    np.testing.assert_array_equal(back.scale(Source.PLAN), scales)
    np.testing.assert_array_equal(back.tail(Source.PLAN), np.zeros(F))


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "cannot read"),
        (json.dumps({"format": "something else"}), "not a calibration"),
        (
            json.dumps(
                {
                    "format": "hybrid-predict calibration",
                    "version": 1,
                    "levels": list(LEVELS),
                    "steps": F,
                    "scales": {"e2e": [1.0] * (F - 1)},
                }
            ),
            "e2e scales",
        ),
        (
            json.dumps(
                {
                    "format": "hybrid-predict calibration",
                    "version": 1,
                    "levels": list(LEVELS),
                    "steps": F,
                    "scales": {"lidar": [1.0] * F},
                }
            ),
            "lidar",
        ),
        (
            json.dumps(
                {
                    "format": "hybrid-predict calibration",
                    "version": 2,
                    "levels": list(LEVELS),
                    "steps": F,
                    "scales": {"cv": [1.0] * F},
                    "tails": {"cv": [0.6] * F},
                }
            ),
            "cv tails",
        ),
        (
            json.dumps({"format": "hybrid-predict calibration", "version": 3}),
            "version 3",
        ),
    ],
)
def test_a_bad_calibration_file_is_refused_by_name(
    tmp_path: Path, content: str, message: str
) -> None:
    path = tmp_path / "bad-calibration.json"
    path.write_text(content)
    with pytest.raises(CalibrationFileError, match=message) as caught:
        OfflineCalibration.load(path)
    assert str(path) in str(caught.value)


def test_the_coverage_table_rows_and_the_stream_clock() -> None:
    from types import SimpleNamespace

    from service.offline.coverage import coverage_rows, format_table, stream_frames

    rng = np.random.default_rng(8)
    pred, truth = _predictions(rng, 2000, 2.0)
    d = normalised_radius(pred, truth)
    rows = coverage_rows(
        "synthetic", {Source.E2E: d}, {"raw": {}, "offline": {Source.E2E: np.full(F, 2.0)}}
    )
    assert [r["steps"] for r in rows] == ["1-10", "11-20", "21-30"]
    for row in rows:
        assert row["raw_68.27%"] < 0.4
        assert row["offline_68.27%"] == pytest.approx(LEVELS[0], abs=0.03)
        assert row["offline_95.45%"] == pytest.approx(LEVELS[1], abs=0.02)
        assert row["tail"] == pytest.approx(1.0, abs=0.06)  # Gaussian errors: no tail
    assert "synthetic" in format_table(rows)
    samples = [SimpleNamespace(source=s, frame_id=f) for s, f in [("b", 50), ("a", 7), ("b", 40)]]
    frames = stream_frames(samples)  # type: ignore[arg-type]
    assert frames[2] - frames[0] == -10  # one run keeps its own frame differences
    assert frames[1] > frames[0] + F  # the next run starts after the first one's horizon


def test_fit_samples_fits_each_sources_predictions_against_the_recorded_future() -> None:
    from motion_samples import make_samples

    from predictors.kalman import CvPredictor

    samples = make_samples(120, seed=3)
    cv = CvPredictor()
    fitted = OfflineCalibration.fit_samples({Source.CV: cv}, samples, meta={"data": "test"})
    truth = np.stack([s.future_xy_m for s in samples])
    radius = normalised_radius(cv.predict_samples(samples), truth)
    np.testing.assert_array_equal(
        fitted.scale(Source.CV), OfflineCalibration.fit({Source.CV: radius}).scale(Source.CV)
    )
    assert fitted.samples[Source.CV] == len(samples) and fitted.meta == {"data": "test"}

    # on what it was fitted on, the worse level is nearer its nominal rate than raw
    def worst(scale: np.ndarray | float, tail: np.ndarray | float = 0.0) -> float:
        return max(
            float(np.nanmax(np.abs(coverage_by_bucket(radius, scale, level, 1, tail) - level)))
            for level in LEVELS
        )

    assert worst(fitted.scale(Source.CV), fitted.tail(Source.CV)) < worst(1.0)
    with pytest.raises(ValueError, match="at least one sample"):
        OfflineCalibration.fit_samples({Source.CV: cv}, [])
