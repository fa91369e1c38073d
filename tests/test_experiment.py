"""The experiment harness on small generated data: splits, rows, model reuse,
the inferred-route table, real-format files with their map."""

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from replay.maps import load_map
from replay.routes.candidates import RouteIndex
from replay.routes.evaluate import branch_points
from replay.routes.infer import infer_sample_routes, is_unrouted
from replay.sources import TrackSource, load_source
from replay.synth import dataset
from replay.synth.scenario import ScenarioConfig
from replay.types import Sample
from service.offline import experiment
from service.offline.experiment import (
    ExperimentConfig,
    build_experiment,
    format_table,
    run_experiment,
)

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


PREDICTOR_ROWS = ["e2e", "plan", "cv", "cv_route"]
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
    # few val and test samples: the run is made twice, and the planner's solves
    # on them are most of its time
    config = replace(_config(work_dir, 1), max_samples={"train": 400, "val": 40, "test": 60})
    results = run_experiment(config, log=None)
    on_disk = json.loads((config.out_dir / "results.json").read_text())
    assert on_disk == results
    rows = {r["method"]: r for r in results["rows"]}
    assert list(rows) == [*PREDICTOR_ROWS, *DETECTOR_ROWS]
    for name in PREDICTOR_ROWS:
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
        _check_blend_rows(rows, split)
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
    _check_inferred_table(results)
    again = run_experiment(config, log=None)
    assert {p.name: p.stat().st_mtime_ns for p in models if p.is_file()} == stamps
    # The same models give the same rows, to the last digit: every planner solve is
    # set up anew and nothing in a run depends on the clock or the machine's load.
    assert again["rows"] == results["rows"]
    assert again["inferred_routes"]["rows"] == results["inferred_routes"]["rows"]


def _check_blend_rows(rows: dict, split: str) -> None:
    """The hybrid with the service's blended fallback (experiment_blend): each
    sample a convex blend of e2e, plan and cv_route, so within their sum (the
    delay-aware one: of e2e, then of the later three, bounded loosely); the
    last shares of each recording (a track file) one of SHARES."""
    from service.plan_blend import SHARES

    bound = sum(rows[name][f"{split}_ade"] for name in ("e2e", "plan", "cv_route"))
    for name in DETECTOR_ROWS:
        row = rows[name]
        for key in ("blend", "blend_delayed", "blend_all", "blend_all_delayed"):
            assert 0 < row[f"{split}_ade_{key}"] <= bound + rows["e2e"][f"{split}_ade"]
            assert row[f"{split}_fde_{key}"] >= 0
        for key in ("blend_shares", "blend_all_shares"):
            shares = row[f"{split}_{key}"]
            assert all(Path(recording).is_file() for recording in shares)
            assert all(list(w) in SHARES.tolist() for w in shares.values())


def _check_inferred_table(results: dict) -> None:
    """The inferred-route table: the oracle table's rows, the comparison of the two."""
    assert results["route_truth"] == "the generator's route"
    inferred = results["inferred_routes"]
    methods = [r["method"] for r in results["rows"]]
    assert [r["method"] for r in inferred["rows"]] == methods
    assert [r["method"] for r in inferred["comparison"]] == methods
    assert inferred["switch_threshold_m"] == results["switch_threshold_m"]  # the same detectors
    oracle = {r["method"]: r for r in results["rows"]}
    rows = {r["method"]: r for r in inferred["rows"]}
    for entry in inferred["comparison"]:
        name = entry["method"]
        assert entry["test_ade_oracle"] == oracle[name]["test_ade"]
        assert entry["test_ade_inferred"] == rows[name]["test_ade"]
        assert entry["test_ade_ratio"] == pytest.approx(
            rows[name]["test_ade"] / oracle[name]["test_ade"]
        )
    for name in PREDICTOR_ROWS:
        assert np.isfinite(rows[name]["test_ade"]) and rows[name]["test_ade"] > 0
    assert rows["cv"] == oracle["cv"]  # the Kalman filter follows no route
    for split in ("val", "test"):
        found = inferred["routes"][split]
        assert found["samples"] == results["sizes"][split] == found["route_scored"]
        assert 0 <= found["unrouted"] <= found["samples"]
        assert 0 < found["route_top1"] <= found["route_same_way"] <= 1
        for name in methods:  # a hybrid picks e2e or plan per sample: within the oracle and worst
            if name not in PREDICTOR_ROWS:
                e2e, plan = rows["e2e"][f"{split}_ade"], rows["plan"][f"{split}_ade"]
                assert rows["oracle"][f"{split}_ade"] - 1e-9 <= rows[name][f"{split}_ade"]
                assert rows[name][f"{split}_ade"] <= max(e2e, plan) + 1e-9
    text = format_table(results)
    assert "routes: ground truth, the generator's route" in text
    assert "routes: inferred from the 1 s history" in text
    assert "truth inferred  ratio" in text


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


def test_a_changed_schedule_changes_the_cache_key() -> None:
    from motion_samples import make_samples

    from predictors.lstm.training import QUICK_TRAIN
    from service.offline.training import trained_fingerprint

    samples = make_samples(4, seed=0)
    key = trained_fingerprint(samples, QUICK_TRAIN)
    assert trained_fingerprint(make_samples(4, seed=0), QUICK_TRAIN) == key
    assert trained_fingerprint(samples, replace(QUICK_TRAIN, batch_size=64)) != key
    assert trained_fingerprint(samples[1:], QUICK_TRAIN) != key
    members = trained_fingerprint(samples, QUICK_TRAIN, QUICK_TRAIN)
    shorter = trained_fingerprint(samples, QUICK_TRAIN, replace(QUICK_TRAIN, max_epochs=2))
    assert len({key, members, shorter}) == 3


def _source(work_dir: Path, map_name: str, seed: int) -> TrackSource:
    dataset.generated_sources(work_dir, "quick")
    return load_source(_data(work_dir) / f"{map_name}/vehicle_tracks_{seed:03d}.csv")


def _routes_along(source: TrackSource, sample: Sample) -> set[str]:
    """The map routes whose centreline runs along the whole history (within 1 m, forwards)."""
    assert source.road_map is not None
    out = set()
    for rid, route in source.road_map.routes.items():
        s, d = route.reference_path().project_trajectory(sample.history_xy_m)
        if np.all(np.abs(d) < 1.0) and -1.0 < s[0] < s[-1] < route.length_m + 1.0:
            out.add(rid)
    return out


def _past_the_fork(source: TrackSource, limit: int, margin_m: float = 5.0) -> list[Sample]:
    """Samples whose whole history lies `margin_m` past the point where their
    route parts from the last route sharing its start (at most `limit`, spread)."""
    assert source.road_map is not None
    branch = branch_points(RouteIndex(source.road_map))
    picked = []
    for s in source.samples():
        b = branch[s.route_id]
        if b is None or not np.isfinite(b):
            continue
        s_hist, _ = s.reference_path.project_trajectory(s.history_xy_m)
        if s_hist[0] >= b + margin_m:
            picked.append(s)
    return picked[:: max(len(picked) // limit, 1)][:limit]


def test_a_history_past_its_fork_infers_the_true_route(work_dir: Path) -> None:
    # The intersection: past its fork a history runs along its own route alone,
    # and the inferred path is the true one; everything else is kept.
    source = _source(work_dir, "intersection", 0)
    assert source.road_map is not None
    alone = [s for s in _past_the_fork(source, 80) if _routes_along(source, s) == {s.route_id}]
    assert len(alone) >= 5
    inferred, found = infer_sample_routes(alone, {source.recording.source: source.road_map})
    for before, after in zip(alone, inferred, strict=True):
        assert after.route_id == before.route_id and not is_unrouted(after)
        assert after.reference_path.path_id == before.reference_path.path_id
        np.testing.assert_array_equal(after.reference_path.xy_m, before.reference_path.xy_m)
        assert after.history_xy_m is before.history_xy_m
        assert after.future_xy_m is before.future_xy_m
        assert after.neighbour_keys == before.neighbour_keys
        assert len(after.neighbour_paths) == len(before.neighbour_paths)
    report = found.report()
    assert report["route_top1"] == 1.0 and report["unrouted"] == 0
    # The roundabout: past the fork the exit is known, though the routes of the
    # other entries to that exit share the history's stretch (a tie).
    source = _source(work_dir, "roundabout", 0)
    assert source.road_map is not None
    routes = source.road_map.routes
    picked = [
        s
        for s in _past_the_fork(source, 60)
        if {routes[r].exit for r in _routes_along(source, s)} == {routes[s.route_id].exit}
    ]
    assert len(picked) >= 5
    inferred, _ = infer_sample_routes(picked, {source.recording.source: source.road_map})
    for before, after in zip(picked, inferred, strict=True):
        assert after.route_id is not None
        assert routes[after.route_id].exit == routes[before.route_id].exit


def test_a_sample_off_the_lanes_has_no_route_and_is_predicted_at_constant_velocity(
    work_dir: Path,
) -> None:
    from predictors.kalman import CvPredictor
    from service.offline.experiment_routes import CvWhereUnrouted

    source = _source(work_dir, "merge", 0)
    assert source.road_map is not None
    samples = source.samples()[:6]
    away = replace(  # 40 m to the side of the map: no candidate
        samples[0],
        history_xy_m=samples[0].history_xy_m + [0.0, 40.0],
        future_xy_m=samples[0].future_xy_m + [0.0, 40.0],
    )
    inferred, found = infer_sample_routes([away, *samples[1:]], {away.source: source.road_map})
    assert is_unrouted(inferred[0]) and inferred[0].route_id is None
    assert not any(is_unrouted(s) for s in inferred[1:])
    assert found.unrouted == 1
    # its path is its own history continued straight: it runs through the current position
    _, d = inferred[0].reference_path.project(inferred[0].current_xy_m[None])
    assert abs(d[0]) < 0.5

    class Fixed:
        name = "fixed"

        def predict_samples(self, samples):
            cv = CvPredictor().predict_samples(samples)
            return replace(cv, mean_xy_m=cv.mean_xy_m + 100.0)

    mixed = CvWhereUnrouted(Fixed()).predict_samples(inferred)
    cv = CvPredictor().predict_samples(inferred)
    np.testing.assert_allclose(mixed.mean_xy_m[0], cv.mean_xy_m[0])
    np.testing.assert_allclose(mixed.mean_xy_m[1:], cv.mean_xy_m[1:] + 100.0)


def _recordings(work_dir: Path, tmp_path: Path) -> tuple[Path, Path, Path]:
    """Two generated roundabout runs as real recordings (no companion files
    beside them) and the map they were made on."""
    dataset.generated_sources(work_dir, "quick")
    folder = _data(work_dir) / "roundabout"
    train, test = tmp_path / "recorded_a.csv", tmp_path / "recorded_b.csv"
    shutil.copy(folder / "vehicle_tracks_000.csv", train)
    shutil.copy(folder / "vehicle_tracks_001.csv", test)
    return train, test, folder / "map.osm"


def test_real_files_with_their_map_split_by_the_maps_exits(work_dir: Path, tmp_path: Path) -> None:
    train, test, map_file = _recordings(work_dir, tmp_path)
    road_map = load_map(map_file)
    config = _config(work_dir, 1, train_files=(train,), test_files=(test,), road_map=road_map)
    data = build_experiment(config)
    assert data.route_truth.startswith("map-matched")
    assert set(data.maps) == {str(train), str(test)}
    exits = {road_map.routes[s.route_id].exit for s in data.train + data.val}
    assert len(exits) == 1 and f"(real files, training exit {exits.pop()})" in data.description
    assert "roundabout" not in data.description  # a real map's kind is not known
    assert len({road_map.routes[s.route_id].exit for s in data.test}) >= 3
    # a map-matched target's path is its route's centreline, never its own track
    assert all(s.route_id is not None for s in data.train + data.val + data.test)
    assert set(data.excluded_oracle_samples) == {"train_files", "test_files"}
    with pytest.raises(ValueError, match="--map"):  # experiment I needs the exits of a map
        build_experiment(_config(work_dir, 1, train_files=(train,), test_files=(test,)))
    with pytest.raises(ValueError, match="--map"):
        ExperimentConfig(1, road_map=road_map)


def test_experiment_map_runs_end_to_end_on_a_real_format_recording(
    work_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from predictors.lstm.training import QUICK_TRAIN
    from service.cli import main

    train, test, map_file = _recordings(work_dir, tmp_path)
    tiny = replace(
        experiment.QUICK,
        schedule=replace(QUICK_TRAIN, max_epochs=3),
        ensemble_schedule=replace(QUICK_TRAIN, max_epochs=1),
        max_train_samples=300,
        max_val_samples=40,
        max_test_samples=40,
        irl_samples=60,
    )
    monkeypatch.setattr(experiment, "QUICK", tiny)
    out = tmp_path / "out"
    argv = ["experiment", "--exp", "1", "--quick", "--map", str(map_file), "--train", str(train)]
    argv += ["--test", str(test), "--work", str(tmp_path / "work"), "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "routes: ground truth, map-matched" in text and "truth inferred  ratio" in text
    results = json.loads((out / "results.json").read_text())
    assert results["sizes"] == {"train": 300, "val": 40, "test": 40}
    inferred = results["inferred_routes"]
    assert [r["method"] for r in inferred["rows"]] == [r["method"] for r in results["rows"]]
    assert inferred["routes"]["test"]["samples"] == 40
    assert (tmp_path / "work" / "models" / "exp1-real-map" / "lstm.pt").is_file()
