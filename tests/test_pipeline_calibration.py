"""The service's online calibration (detectors.calibration through
service.pipeline): under a shift the published regions cover what is observed
at their nominal rates where the raw ones do not, and the calibration changes
only the published stds, never what the detector and the policy decide. The
policy is e2e-only so that every agent is published from the LSTM; the
detector still runs (its scores are compared)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from detectors.calibration import LEVELS, OnlineCalibrator, region_radii
from replay.stream.scene import ReplayScene, synthetic_scene
from replay.types import FUTURE_FRAMES, Source
from service.models import load_models
from service.pipeline import FrameResult, Pipeline, PipelineConfig
from service.policy import Policy, SwitchingConfig

NOISE_STD_M = 0.8  # sensor noise the models never saw: a shift
FRAMES = 160


@pytest.fixture(scope="module")
def scene() -> ReplayScene:
    return synthetic_scene("roundabout", 0.5, seed=11, warmup_s=40.0)


@pytest.fixture(scope="module")
def runs(service_models_dir: Path, scene: ReplayScene) -> dict[str, list]:
    """The same noisy stream through a pipeline with and one without the calibrator."""
    models = load_models(service_models_dir)
    rng = np.random.default_rng(0)
    observed = []
    for index in range(FRAMES):
        obs = scene.obs(0, index)
        noise = rng.normal(0.0, NOISE_STD_M, obs.xy_m.shape).astype(np.float32)
        observed.append(dataclasses.replace(obs, xy_m=obs.xy_m + noise))
    out: dict[str, list] = {}
    for name, calibrator in (("calibrated", OnlineCalibrator()), ("raw", None)):
        pipeline = Pipeline(
            models.lstm,
            models.planner,
            models.detectors["cusum"],
            PipelineConfig(SwitchingConfig(Policy.E2E)),
            calibrator,
        )
        pipeline.set_map(scene.name, scene.road_map)
        out[name] = [(obs, pipeline.process(obs)) for obs in observed]
    return out


def _coverage(run: list, source: Source, first_frame: int) -> tuple[float, float, int]:
    """The share of later observations inside the published 1- and 2-sigma
    regions (each step's std and tail) of `source`'s predictions made from
    `first_frame` on."""
    position = {
        (obs.frame, agent): obs.xy_m[i].astype(np.float64)
        for obs, _ in run
        for i, agent in enumerate(obs.ids)
    }
    radii, tails = [], []
    for obs, result in run[first_frame:]:
        tail = result.tail if len(result.tail) else np.zeros((len(result.ids), FUTURE_FRAMES))
        for i, agent in enumerate(result.ids):
            if result.sources[i] is not source:
                continue
            for j in range(FUTURE_FRAMES):
                seen = position.get((obs.frame + j + 1, agent))
                if seen is not None:
                    z = (seen - result.mean_xy_m[i, j]) / result.std_xy_m[i, j]
                    radii.append(float(np.hypot(*z)))
                    tails.append(float(tail[i, j]))
    d, t = np.array(radii), np.array(tails)
    return (
        float(np.mean(d <= region_radii(LEVELS[0], t))),
        float(np.mean(d <= region_radii(LEVELS[1], t))),
        len(d),
    )


def test_under_noise_the_calibrated_regions_cover_at_their_nominal_rates(runs) -> None:
    one, two, n = _coverage(runs["calibrated"], Source.E2E, 60)
    raw_one, raw_two, _ = _coverage(runs["raw"], Source.E2E, 60)
    assert n > 5_000, n
    # the raw stds were learned on clean tracks: far too narrow for the noise
    assert raw_one < LEVELS[0] - 0.2
    # 100 frames after a cold start (gamma 0.05 per frame: a 20-frame time constant)
    print(f"calibrated {one:.3f} / {two:.3f}, raw {raw_one:.3f} / {raw_two:.3f} of {n} steps")
    assert abs(one - LEVELS[0]) < 0.08 and abs(two - LEVELS[1]) < 0.08
    assert abs(one - LEVELS[0]) < 0.5 * abs(raw_one - LEVELS[0])
    assert abs(two - LEVELS[1]) < 0.5 * abs(raw_two - LEVELS[1])


def test_calibration_changes_the_published_stds_only(runs) -> None:
    for (_, cal), (_, raw) in zip(runs["calibrated"], runs["raw"]):
        cal: FrameResult
        assert cal.sources == raw.sources and cal.switches == raw.switches
        np.testing.assert_array_equal(cal.score, raw.score)
        np.testing.assert_array_equal(cal.mean_xy_m, raw.mean_xy_m)
        assert "calibration" in cal.stages_ms and "calibration" not in raw.stages_ms
    # late in the run the noise has widened every source's published std
    _, cal = runs["calibrated"][-1]
    _, raw = runs["raw"][-1]
    e2e = np.array([s is Source.E2E for s in cal.sources])
    assert e2e.any()
    assert np.all(cal.std_xy_m[e2e, 0] > raw.std_xy_m[e2e, 0])
    # what Rerun draws for e2e is the calibrated std too
    np.testing.assert_allclose(cal.e2e_std_xy_m[e2e], cal.std_xy_m[e2e])


def test_the_trained_models_carry_the_calibration_the_service_starts_from(
    service_models_dir: Path, tmp_path: Path
) -> None:
    import shutil

    models = load_models(service_models_dir)
    calibration = models.calibration
    assert calibration is not None
    for source in (Source.E2E, Source.PLAN, Source.CV):
        scale = calibration.scale(source)
        assert scale.shape == (FUTURE_FRAMES,) and np.all(np.isfinite(scale) & (scale > 0))
        assert calibration.samples[source] > 0
    # the online calibrator starts from it: before any observation its scales are the fit's
    calibrator = OnlineCalibrator(calibration)
    state = calibrator.init()
    for source in (Source.E2E, Source.PLAN, Source.CV):  # (through TailShape's grid)
        np.testing.assert_allclose(
            calibrator.scale(state, source), calibration.scale(source), rtol=1e-6
        )
        np.testing.assert_allclose(
            calibrator.tail(state, source), calibration.tail(source), atol=1e-6
        )
    broken = tmp_path / "models"
    shutil.copytree(service_models_dir, broken)
    (broken / "calibration.json").write_text("{not json")
    with pytest.raises(ValueError, match="calibration.json"):
        load_models(broken)


def test_the_calibrator_watches_the_e2e_predictions_published_from_another_source() -> None:
    """Every e2e prediction teaches the e2e scale, not only those the policy
    published (under noise the hybrid publishes e2e too briefly to learn from)."""
    from service.pipeline import _Rows, _to_calibrate

    n = 4
    rng = np.random.default_rng(1)
    mean = rng.normal(size=(n, FUTURE_FRAMES, 2))
    std = np.full((n, FUTURE_FRAMES, 2), 0.5)
    e2e = _Rows.empty(n)
    e2e.mean_xy_m[:3] = mean[:3] + 1.0  # agent 3 has no e2e prediction (cv)
    e2e.std_xy_m[:3] = 0.3
    published = (Source.E2E, Source.PLAN, Source.PLAN, Source.CV)
    std[2, 5] = 0.0  # a published row without a usable Gaussian is not watched
    ids = np.array([10, 11, 12, 13])
    has_e2e = np.isfinite(e2e.mean_xy_m[:, 0, 0])
    made = _to_calibrate(published, mean, std, ids, e2e, has_e2e)
    assert made.sources == (Source.E2E, Source.PLAN, Source.CV, Source.E2E, Source.E2E)
    np.testing.assert_array_equal(made.owners, [10, 11, 13, 11, 12])
    np.testing.assert_array_equal(made.raw.mean_xy_m[3:], e2e.mean_xy_m[1:3])
    np.testing.assert_array_equal(made.raw.std_xy_m[:3], std[[0, 1, 3]])
