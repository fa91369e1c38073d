"""The GAN and classifier detectors, trained for real on small generated data
(tests/motion_samples.py), with a constant-velocity e2e prediction."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from motion_samples import WINDOW, arc_polyline, make_sample, make_samples, random_path

from detectors.base import (
    FALSE_ALARM_TARGET,
    NEVER,
    DetectorInputs,
    switch_labels,
    switch_threshold_m,
)
from detectors.classifier import ClassifierConfig, ClassifierDetector, classifier_features
from detectors.features import (
    LocalFrame,
    distance_to_polyline_m,
    local_histories,
    local_scene,
    local_scene_parts,
    stratified_holdout,
)
from detectors.gan import GanConfig, GanDetector
from predictors.kalman import CvPredictor
from predictors.lstm.batch import BatchConfig, Frame, batch_from_samples
from predictors.lstm.model_io import ModelFileError
from predictors.prediction import Prediction, ade_m
from replay.geometry import ReferencePath
from replay.samples import sample_fingerprint
from replay.types import FRAME_PERIOD_S, HISTORY_FRAMES, Sample

# Enough optimisation steps for ~1500 histories (the default 20 epochs are
# sized for the 8000-sample quick experiment).
TEST_GAN = GanConfig(epochs=60)
TEST_CLASSIFIER = ClassifierConfig(max_epochs=40, patience_epochs=6)


def inputs_of(samples: list[Sample]) -> DetectorInputs:
    """Inputs with the constant-velocity prediction as the e2e prediction and the
    recorded future as the observations."""
    e2e = CvPredictor().predict_samples(samples)
    return DetectorInputs(samples, e2e, np.stack([s.future_xy_m for s in samples]))


def auc(negative: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties count half."""
    diff = positive[:, None] - negative[None, :]
    return float((diff > 0).mean() + 0.5 * (diff == 0).mean())


def fast_samples(n: int, seed: int) -> list[Sample]:
    """20-30 m/s at constant speed on the generator's paths (training: 2-14 m/s)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        path = random_path(rng, f"fast{i}")
        s = rng.uniform(0.0, 40.0) + rng.uniform(20.0, 30.0) * FRAME_PERIOD_S * np.arange(WINDOW)
        out.append(make_sample(path.point(s, rng.normal(0.0, 0.2)), path, [], 100, i, f"fast{i}"))
    return out


def tight_turn_samples(n: int, seed: int) -> list[Sample]:
    """6-10 m/s around 4-7 m radius circles (training paths: 15-50 m radius)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        turn = rng.choice([-1.0, 1.0]) * 1.5 * np.pi
        xy = arc_polyline(rng.uniform(4.0, 7.0), turn, rng.uniform(-np.pi, np.pi), 2.0)
        path = ReferencePath.from_polyline(f"tight{i}", xy, 15.0)
        s = 3.0 + rng.uniform(6.0, 10.0) * FRAME_PERIOD_S * np.arange(WINDOW)
        out.append(make_sample(path.point(s), path, [], 100, i, f"tight{i}"))
    return out


OUT_OF_DISTRIBUTION = {"fast": fast_samples, "tight_turn": tight_turn_samples}


@pytest.fixture(scope="module")
def gan_data() -> tuple[DetectorInputs, DetectorInputs]:
    return inputs_of(make_samples(600, seed=10)), inputs_of(make_samples(200, seed=11))


@pytest.fixture(scope="module")
def gan(gan_data: tuple[DetectorInputs, DetectorInputs]) -> GanDetector:
    train, _ = gan_data
    det = GanDetector(TEST_GAN, seed=0)
    det.fit(train, np.zeros(len(train), dtype=bool))
    return det


@pytest.fixture(scope="module")
def classifier_data() -> tuple[DetectorInputs, np.ndarray, DetectorInputs, np.ndarray]:
    """Bad = the constant-velocity prediction's ADE above the training mean + 2
    std: samples that turn (or brake) while the prediction goes straight on."""
    train = inputs_of(make_samples(1000, seed=20))
    test = inputs_of(make_samples(400, seed=21))
    truth = np.stack([s.future_xy_m for s in train.samples])
    threshold = switch_threshold_m(ade_m(train.e2e, truth))
    return train, switch_labels(train, threshold), test, switch_labels(test, threshold)


@pytest.fixture(scope="module")
def classifier(
    classifier_data: tuple[DetectorInputs, np.ndarray, DetectorInputs, np.ndarray],
) -> ClassifierDetector:
    train, switch, _, _ = classifier_data
    det = ClassifierDetector(TEST_CLASSIFIER, seed=0)
    det.fit(train, switch)
    return det


# ---- features -----------------------------------------------------------------


def test_heading_frame_puts_a_straight_history_behind_the_origin() -> None:
    heading = 0.7
    path = ReferencePath.from_polyline("p", arc_polyline(1.0, 0.0, heading), 15.0)
    sample = make_sample(path.point(5.0 + 1.0 * np.arange(WINDOW)), path, [])
    history = local_histories([sample], LocalFrame.HEADING, "test")[0]
    np.testing.assert_allclose(history[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(history[:, 1], 0.0, atol=1e-9)  # no lateral offset
    np.testing.assert_allclose(history[:, 0], -10.0 * np.arange(HISTORY_FRAMES)[::-1] / 10)
    centred = local_histories([sample], LocalFrame.CENTRED, "test")[0]
    np.testing.assert_allclose(centred, sample.history_xy_m - sample.current_xy_m)
    aligned = local_histories([sample], LocalFrame.PATH_ALIGNED, "test")[0]
    np.testing.assert_allclose(aligned, history, atol=1e-6)


def test_scene_measures_how_far_the_prediction_leaves_the_path() -> None:
    path = ReferencePath.from_polyline("p", arc_polyline(1.0, 0.0, 0.3), 15.0)
    sample = make_sample(path.point(5.0 + 1.0 * np.arange(WINDOW)), path, [])
    inputs = inputs_of([sample])
    on_path = local_scene(inputs, LocalFrame.HEADING, "test")
    assert on_path.prediction_offset_m.max() < 0.05  # straight road, straight prediction
    np.testing.assert_allclose(on_path.path_ahead_m[0, :, 1], 0.0, atol=1e-3)
    # The same prediction shifted 3 m sideways lies 3 m off the path.
    shifted = Prediction(
        inputs.e2e.mean_xy_m + 3.0 * np.array([-np.sin(0.3), np.cos(0.3)]), inputs.e2e.std_xy_m
    )
    off = local_scene(replace(inputs, e2e=shifted), LocalFrame.HEADING, "test")
    np.testing.assert_allclose(off.prediction_offset_m, 3.0, atol=0.05)


@pytest.mark.parametrize(
    ("frame", "batch_frame"),
    [(LocalFrame.CENTRED, Frame.CENTRED), (LocalFrame.PATH_ALIGNED, Frame.PATH_ALIGNED)],
    ids=["centred", "path_aligned"],
)
def test_path_ahead_is_the_one_the_predictors_see(frame: LocalFrame, batch_frame: Frame) -> None:
    samples = make_samples(40, seed=7)
    history, path, _, _ = local_scene_parts(samples, frame, "test", path_points=12)
    batch = batch_from_samples(samples, BatchConfig(frame=batch_frame, path_points=12))
    np.testing.assert_allclose(path, batch.path_ahead_m.double().numpy(), atol=1e-4)
    np.testing.assert_allclose(history, batch.target_history_m.double().numpy(), atol=1e-4)


def test_distance_to_polyline_extends_the_end_segments() -> None:
    line = np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    points = np.array([[[0.5, 2.0], [10.0, -1.0], [-4.0, 0.5], [1.5, 0.0]]])
    np.testing.assert_allclose(distance_to_polyline_m(points, line), [[2.0, 1.0, 0.5, 0.0]])


def test_stratified_holdout_keeps_both_classes() -> None:
    labels = np.r_[np.zeros(95, dtype=bool), np.ones(5, dtype=bool)]
    keep, held = stratified_holdout(labels, 0.2, np.random.default_rng(0))
    assert len(held) == 20 and labels[held].sum() == 1 and labels[keep].sum() == 4
    assert len(np.intersect1d(keep, held)) == 0 and len(keep) + len(held) == 100


# ---- GAN ----------------------------------------------------------------------


@pytest.mark.parametrize("family", list(OUT_OF_DISTRIBUTION), ids=list(OUT_OF_DISTRIBUTION))
def test_gan_scores_unusual_histories_higher(
    gan: GanDetector, gan_data: tuple[DetectorInputs, DetectorInputs], family: str
) -> None:
    _, held_out = gan_data
    unusual = inputs_of(OUT_OF_DISTRIBUTION[family](200, seed=5))
    normal, odd = gan.score(held_out), gan.score(unusual)
    assert auc(normal, odd) > 0.9
    assert gan.decide(unusual).fired.mean() > 0.5
    assert gan.decide(held_out).fired.mean() < 3 * FALSE_ALARM_TARGET


def test_gan_fires_at_prediction_time_on_the_target_share_of_training(
    gan: GanDetector, gan_data: tuple[DetectorInputs, DetectorInputs]
) -> None:
    train, _ = gan_data
    decisions = gan.decide(train)
    assert set(np.unique(decisions.fire_step)) <= {0, NEVER}
    assert abs(decisions.fired.mean() - FALSE_ALARM_TARGET) < 0.01
    np.testing.assert_array_equal(decisions.score, gan.score(train))
    assert len(gan.report.epochs) == TEST_GAN.epochs
    assert np.all(np.isfinite([e.d_loss for e in gan.report.epochs]))


def test_gan_generates_histories_like_the_training_ones(
    gan: GanDetector, gan_data: tuple[DetectorInputs, DetectorInputs]
) -> None:
    train, _ = gan_data
    real = gan.histories(train).numpy()
    fake = gan.sample_histories(2000, seed=1)
    assert fake.shape == (2000, HISTORY_FRAMES, 2) and np.all(fake[:, -1] == 0)

    def speed(h: np.ndarray) -> np.ndarray:
        return np.hypot(*(h[:, -1] - h[:, -2]).T) / FRAME_PERIOD_S

    assert abs(np.median(speed(fake)) - np.median(speed(real))) < 1.5


def test_gan_is_deterministic_for_a_seed(gan_data: tuple[DetectorInputs, DetectorInputs]) -> None:
    train, held_out = gan_data
    small = train.select(np.arange(300))
    config = replace(TEST_GAN, epochs=3)
    no_switch = np.zeros(len(small), dtype=bool)
    runs = []
    for seed in (3, 3, 4):
        det = GanDetector(config, seed=seed)
        det.fit(small, no_switch)
        runs.append(det.score(held_out))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


# ---- classifier ---------------------------------------------------------------


def test_classifier_ranks_bad_predictions_above_good_ones(
    classifier: ClassifierDetector,
    classifier_data: tuple[DetectorInputs, np.ndarray, DetectorInputs, np.ndarray],
) -> None:
    train, switch, test, test_switch = classifier_data
    assert 0.01 < switch.mean() < 0.15 and test_switch.sum() >= 5  # imbalanced, as in use
    score = classifier.score(test)
    assert auc(score[~test_switch], score[test_switch]) > 0.85
    decisions = classifier.decide(train)
    assert set(np.unique(decisions.fire_step)) <= {0, NEVER}
    assert abs(decisions.fired[~switch].mean() - FALSE_ALARM_TARGET) < 0.01
    assert decisions.fired[switch].mean() > 0.5
    report = classifier.report
    assert report.bad_samples == switch.sum() and report.class_weight[1] > report.class_weight[0]
    assert report.best_epoch < len(report.epochs) <= TEST_CLASSIFIER.max_epochs


def test_classifier_is_deterministic_for_a_seed(
    classifier_data: tuple[DetectorInputs, np.ndarray, DetectorInputs, np.ndarray],
) -> None:
    train, switch, test, _ = classifier_data
    part = np.arange(800)
    small, small_switch, few = train.select(part), switch[part], test.select(np.arange(100))
    config = replace(TEST_CLASSIFIER, max_epochs=2)
    runs = []
    for seed in (3, 3, 4):
        det = ClassifierDetector(config, seed=seed)
        det.fit(small, small_switch)
        runs.append(det.score(few))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_classifier_features_have_the_configured_size(
    classifier_data: tuple[DetectorInputs, np.ndarray, DetectorInputs, np.ndarray],
) -> None:
    _, _, test, _ = classifier_data
    for config in (ClassifierConfig(), ClassifierConfig(use_std=False, path_points=5)):
        x = classifier_features(test.select(np.arange(7)), config)
        assert x.shape == (7, config.feature_size) and np.isfinite(x).all()


# ---- files --------------------------------------------------------------------


def test_gan_save_load_round_trip(
    gan: GanDetector, gan_data: tuple[DetectorInputs, DetectorInputs], tmp_path: Path
) -> None:
    _, held_out = gan_data
    path = tmp_path / "models" / "gan.pt"
    gan.save(path)
    loaded = GanDetector.load(path)
    np.testing.assert_array_equal(loaded.score(held_out), gan.score(held_out))
    assert loaded.threshold == gan.threshold and loaded.config == gan.config
    assert len(loaded.report.epochs) == len(gan.report.epochs)
    assert [p.name for p in path.parent.iterdir()] == ["gan.pt"]  # no temporary left
    assert (
        loaded.data_fingerprint == gan.data_fingerprint == sample_fingerprint(gan_data[0].samples)
    )
    gan.save(path, data_fingerprint="abc")
    assert GanDetector.load(path).data_fingerprint == "abc"


def test_classifier_save_load_round_trip(
    classifier: ClassifierDetector,
    classifier_data: tuple[DetectorInputs, np.ndarray, DetectorInputs, np.ndarray],
    tmp_path: Path,
) -> None:
    _, _, all_test, _ = classifier_data
    test = all_test.select(np.arange(200))
    path = tmp_path / "classifier.pt"
    classifier.save(path)
    loaded = ClassifierDetector.load(path)
    np.testing.assert_array_equal(loaded.score(test), classifier.score(test))
    np.testing.assert_array_equal(loaded.decide(test).fire_step, classifier.decide(test).fire_step)
    assert loaded.threshold == classifier.threshold and loaded.config == classifier.config


def test_loading_refuses_foreign_and_mismatched_files(
    gan: GanDetector, classifier: ClassifierDetector, tmp_path: Path
) -> None:
    gan.save(tmp_path / "gan.pt")
    with pytest.raises(ModelFileError, match="not a hybrid-predict/classifier-detector file"):
        ClassifierDetector.load(tmp_path / "gan.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(ModelFileError, match="not a readable"):
        GanDetector.load(tmp_path / "junk.pt")
    payload = torch.load(tmp_path / "gan.pt", weights_only=True)
    payload["metadata_json"] = payload["metadata_json"].replace('"epochs"', '"epochz"', 1)
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(
        ModelFileError, match="unknown key config.epochz.*missing key config.epochs"
    ):
        GanDetector.load(tmp_path / "edited.pt")


# ---- wrong inputs -------------------------------------------------------------


def _short_history(samples: list[Sample], frames: int) -> list[Sample]:
    return [
        replace(
            s,
            history_xy_m=s.history_xy_m[-frames:],
            history_velocity_mps=s.history_velocity_mps[-frames:],
            neighbour_history_xy_m=s.neighbour_history_xy_m[:, -frames:],
            neighbour_history_valid=s.neighbour_history_valid[:, -frames:],
        )
        for s in samples
    ]


def test_wrong_inputs_raise_errors_that_name_the_problem(
    gan: GanDetector,
    classifier: ClassifierDetector,
    classifier_data: tuple[DetectorInputs, np.ndarray, DetectorInputs, np.ndarray],
) -> None:
    _, _, test, _ = classifier_data
    few = test.select(np.arange(5))
    short = inputs_of(_short_history(list(few.samples), 8))
    for det in (gan, classifier):
        with pytest.raises(ValueError, match="histories have 8 frames, the detector expects 10"):
            det.decide(short)
        with pytest.raises(ValueError, match=r"switch must be a \(5,\) bool array"):
            det.fit(few, np.zeros(4, dtype=bool))
        with pytest.raises(ValueError, match=r"switch must be a \(5,\) bool array"):
            det.fit(few, np.zeros(5))
    shorter = Prediction(few.e2e.mean_xy_m[:, :20], few.e2e.std_xy_m[:, :20])
    with pytest.raises(ValueError, match="e2e prediction has 20 steps, the detector expects 30"):
        classifier.decide(DetectorInputs(few.samples, shorter, few.observed_future_xy_m[:, :20]))
    with pytest.raises(ValueError, match="at least 2 bad and 2 good"):
        ClassifierDetector(TEST_CLASSIFIER).fit(few, np.zeros(5, dtype=bool))
    nan_heading = [replace(s, current_heading_rad=float("nan")) for s in few.samples]
    with pytest.raises(ValueError, match="sample 0 has a non-finite current_heading_rad"):
        gan.decide(replace(few, samples=nan_heading))
    with pytest.raises(RuntimeError, match="before deciding"):
        GanDetector().decide(few)
    with pytest.raises(RuntimeError, match="before deciding"):
        ClassifierDetector().decide(few)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: GanConfig(epochs=0), "GanConfig.epochs must be >= 1"),
        (lambda: GanConfig(frame="sideways"), "GanConfig.frame must be one of"),
        (lambda: GanConfig(real_label=0.3), "GanConfig.real_label"),
        (lambda: GanConfig(background_share=1.5), "GanConfig.background_share"),
        (lambda: ClassifierConfig(holdout_fraction=0.0), "ClassifierConfig.holdout_fraction"),
        (lambda: ClassifierConfig(path_points=1), "ClassifierConfig.path_points"),
    ],
    ids=["gan-epochs", "gan-frame", "gan-label", "gan-background", "cls-holdout", "cls-path"],
)
def test_configs_reject_bad_values(make: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()  # type: ignore[operator]
