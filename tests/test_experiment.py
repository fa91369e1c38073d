"""The experiment harness on small generated data: splits, rows, model reuse."""

import json
from pathlib import Path

import numpy as np
import pytest

from replay.sources import load_source
from replay.synth import dataset
from replay.synth.scenario import ScenarioConfig
from service.offline.experiment import ExperimentConfig, build_experiment, run_experiment

MAPS = ("roundabout", "intersection", "merge")
LIMITS = {"train": 400, "val": 80, "test": 120}


@pytest.fixture(scope="module")
def work_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-run-per-map 'quick' preset of short runs, generated once."""
    return tmp_path_factory.mktemp("work")


@pytest.fixture(autouse=True)
def small_preset(monkeypatch: pytest.MonkeyPatch) -> None:
    runs = tuple(ScenarioConfig(m, 1.5, seed) for m in MAPS for seed in (0, 1))
    monkeypatch.setitem(dataset.PRESETS, "quick", runs)


def _config(work_dir: Path, experiment: int, **kw) -> ExperimentConfig:
    return ExperimentConfig(
        experiment,
        quick=True,
        work_dir=work_dir,
        out_dir=work_dir / f"exp{experiment}",
        max_samples=LIMITS,
        max_epochs=2,
        **kw,
    )


def _data(work_dir: Path) -> Path:
    return work_dir / "data" / f"quick-{dataset.preset_fingerprint('quick')}"


def _exits(data_samples, road_map) -> set[str]:
    return {road_map.routes[s.route_id].exit for s in data_samples}


def test_experiment_one_trains_on_one_exit_and_tests_on_all(work_dir: Path) -> None:
    data = build_experiment(_config(work_dir, 1))
    road_map = load_source(_data(work_dir) / "roundabout/vehicle_tracks_000.csv").road_map
    assert len(_exits(data.train, road_map)) == 1
    assert _exits(data.val, road_map) == _exits(data.train, road_map)
    assert len(_exits(data.test, road_map)) >= 3
    assert {s.source for s in data.test} == {
        str(_data(work_dir) / "roundabout/vehicle_tracks_001.csv")
    }
    train_targets = {(s.source, s.target) for s in data.train}
    assert not train_targets & {(s.source, s.target) for s in data.val}


def test_experiment_two_tests_on_the_other_maps_only(work_dir: Path) -> None:
    data = build_experiment(_config(work_dir, 2))
    assert all("/roundabout/" in s.source for s in data.train + data.val)
    test_maps = {Path(s.source).parent.name for s in data.test}
    assert test_maps == {"intersection", "merge"}


def test_experiment_three_adds_noise_to_test_histories_only(work_dir: Path) -> None:
    data = build_experiment(_config(work_dir, 3))
    assert {Path(s.source).parent.name for s in data.train} == set(MAPS)
    clean = {
        (s.source, s.target, s.frame_id): s
        for m in MAPS
        for s in load_source(_data(work_dir) / f"{m}/vehicle_tracks_001.csv").samples()
    }
    offset = np.concatenate(
        [s.history_xy_m - clean[(s.source, s.target, s.frame_id)].history_xy_m for s in data.test]
    )
    np.testing.assert_allclose(offset.mean(axis=0), [0.5, 0.5], atol=0.02)
    np.testing.assert_allclose(offset.std(axis=0), [0.1, 0.1], atol=0.02)
    for s in data.test:
        truth = clean[(s.source, s.target, s.frame_id)]
        np.testing.assert_array_equal(s.future_xy_m, truth.future_xy_m)
    train_keys = {(s.source, s.target, s.frame_id) for s in data.train}
    assert not train_keys & set(clean)  # the noisy test runs are never trained on


DETECTOR_ROWS = [
    "ensemble",
    "gan",
    "classifier",
    "bayes30",
    "bayes5",
    "bayes_inc",
    "cusum",
    "classifier+bayes_inc",
    "oracle",
]


def test_run_writes_every_row_and_figure_and_reuses_models(work_dir: Path) -> None:
    config = _config(work_dir, 1)
    results = run_experiment(config, log=None)
    on_disk = json.loads((config.out_dir / "results.json").read_text())
    assert on_disk == results
    rows = {r["method"]: r for r in results["rows"]}
    assert list(rows) == ["e2e", "plan", "cv", *DETECTOR_ROWS]
    for name in ("e2e", "plan", "cv"):
        row = rows[name]
        for key in ("val_ade", "test_ade", "val_fde", "test_fde"):
            assert np.isfinite(row[key]) and row[key] > 0
        assert row["val_fde"] > row["val_ade"]
        assert row["val_acc"] is None and row["test_acc"] is None
    for split in ("val", "test"):
        e2e, plan = rows["e2e"][f"{split}_ade"], rows["plan"][f"{split}_ade"]
        for name in DETECTOR_ROWS:
            row = rows[name]
            # a hybrid picks one of the two per sample: between the oracle and the worst
            assert rows["oracle"][f"{split}_ade"] - 1e-9 <= row[f"{split}_ade"]
            assert row[f"{split}_ade"] <= max(e2e, plan) + 1e-9
            assert 0 <= row[f"{split}_false_alarm_rate"] <= 1
        assert rows["oracle"][f"{split}_ade"] <= min(e2e, plan) + 1e-9
        # offline detectors decide at prediction time: the delay changes nothing
        for name in ("ensemble", "gan", "classifier"):
            assert rows[name][f"{split}_ade_delayed"] == pytest.approx(rows[name][f"{split}_ade"])
        # bayes30 needs the whole future: what the robot had is e2e
        assert rows["bayes30"][f"{split}_ade_delayed"] == pytest.approx(e2e)
        assert rows["bayes30"][f"{split}_delay_frames"] in (30.0, None)
        assert rows["bayes5"][f"{split}_delay_caught_frames"] in (5.0, None)
    for name in ("ensemble", "gan", "classifier", "bayes5", "cusum"):
        assert rows[name]["val_acc"] is not None and 0 <= rows[name]["val_acc"] <= 1
    figures = results["figures"]
    assert "predictors.png" in figures and "detector_cusum.png" in figures
    for name in figures:
        assert (config.out_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    models = sorted((work_dir / "models").rglob("*"))
    stamps = {p.name: p.stat().st_mtime_ns for p in models if p.is_file()}
    assert {"lstm.pt", "planner_weights.json", "ensemble.pt", "gan.pt", "classifier.pt"} <= set(
        stamps
    )
    again = run_experiment(config, log=None)
    assert {p.name: p.stat().st_mtime_ns for p in models if p.is_file()} == stamps
    # The same models give the same rows (OSQP warm starts move the planner's within its tolerance).
    for first, second in zip(results["rows"], again["rows"], strict=True):
        assert second == {
            k: v if isinstance(v, str) or v is None else pytest.approx(v, rel=2e-2, abs=1e-6)
            for k, v in first.items()
        }


def test_real_files_need_both_train_and_test(work_dir: Path) -> None:
    with pytest.raises(ValueError, match="both"):
        ExperimentConfig(1, train_files=(work_dir / "x.csv",))


def test_generated_data_is_cached_per_preset_content(monkeypatch: pytest.MonkeyPatch) -> None:
    before = dataset.preset_fingerprint("quick")
    assert dataset.preset_fingerprint("quick") == before
    longer = tuple(ScenarioConfig(m, 2.0, seed) for m in MAPS for seed in (0, 1))
    monkeypatch.setitem(dataset.PRESETS, "quick", longer)
    assert dataset.preset_fingerprint("quick") != before


def test_cached_model_reuses_a_matching_file_and_says_why_it_rebuilds(tmp_path: Path) -> None:
    import io

    from service.console import Console
    from service.offline.training import cached_model

    path = tmp_path / "model.json"
    built: list[str] = []

    def load(p: Path) -> tuple[str, str]:
        doc = json.loads(p.read_text())  # a bad file raises ValueError
        return doc["model"], doc["fingerprint"]

    def build(fingerprint: str):
        def make() -> tuple[str, object]:
            built.append(fingerprint)
            model = f"model of {fingerprint}"
            return model, lambda p: p.write_text(
                json.dumps({"model": model, "fingerprint": fingerprint})
            )

        return make

    def get(fingerprint: str) -> tuple[str, str]:
        log = io.StringIO()
        model = cached_model(path, fingerprint, load, build(fingerprint), Console(log), "the model")
        return model, log.getvalue()

    assert get("a") == ("model of a", "")  # no file: built and saved, nothing to explain
    model, said = get("a")
    assert model == "model of a" and built == ["a"] and "reusing" in said
    model, said = get("b")
    assert model == "model of b" and built == ["a", "b"] and "other training data" in said
    path.write_text("{not json")
    model, said = get("b")
    assert model == "model of b" and built == ["a", "b", "b"] and "unusable" in said
    assert get("b")[1].startswith("the model: reusing")
