"""The paper's experiments I-III: data splits, models (trained or reused), rows.

`run_experiment` builds the experiment's train / validation / test samples
(replay.splits), trains the social LSTM and fits the planner's cost by IRL on
the training split only (or reuses models cached for exactly that training
data), predicts every validation and test sample with each method and writes
`results.json` (atomically) with one row per method:

    {"experiment": 1, "quick": bool, "sizes": {...}, "rows": [
        {"method": "e2e", "val_ade": .., "test_ade": .., "val_fde": .., "test_fde": ..,
         "val_acc": null, "test_acc": null}, ...]}

Generated data lives in WORK/data/<preset>-<fingerprint of the preset and the
generator's code>, made on first use. Per map, the run with the highest seed is
the test run and the others are the training runs (validation = 1 track in 5
of them held out). Real files: `--train` and `--test` name them.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np

from predictors.kalman import CvPredictor
from predictors.prediction import ade_m, fde_m
from replay.maps import atomic_write_text
from replay.samples import SampleConfig, sample_fingerprint
from replay.sources import TrackSource, load_source
from replay.splits import (
    ExperimentData,
    add_history_noise,
    all_samples,
    route_exit,
    split_train_val,
)
from replay.types import Sample

EXPERIMENTS: Final = {
    1: "new exits: roundabout, train on one exit, test on all",
    2: "new maps: train on the roundabout, test on the intersection and the merge",
    3: "noise: train on all maps, test with N(0.5 m, 0.1 m) noise on the history",
}
QUICK_LIMITS: Final = {"train": 8000, "val": 1500, "test": 1500}
FULL_LIMITS: Final = {"train": 60000, "val": 5000, "test": 5000}
IRL_LIMITS: Final = {True: 1500, False: 5000}  # demonstrations for the IRL fit, by --quick


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment run. `train_files`/`test_files` switch to real recordings."""

    experiment: int
    quick: bool = False
    out_dir: Path = Path("runs/experiment")
    work_dir: Path = Path("runs")
    seed: int = 0
    train_exit: str | None = None
    train_files: tuple[Path, ...] = ()
    test_files: tuple[Path, ...] = ()
    sample_config: SampleConfig = field(default_factory=SampleConfig)
    max_samples: dict[str, int] | None = None  # overrides QUICK_LIMITS / FULL_LIMITS
    max_epochs: int | None = None  # overrides the training schedule's

    def __post_init__(self) -> None:
        if self.experiment not in EXPERIMENTS:
            raise ValueError(
                f"experiment must be one of {sorted(EXPERIMENTS)}, got {self.experiment}"
            )
        if bool(self.train_files) != bool(self.test_files):
            raise ValueError("give both --train and --test files, or neither")

    @property
    def preset(self) -> str:
        return "quick" if self.quick else "experiments"

    @property
    def limits(self) -> dict[str, int]:
        base = QUICK_LIMITS if self.quick else FULL_LIMITS
        return {**base, **(self.max_samples or {})}


def subsample(samples: list[Sample], limit: int, seed: int) -> list[Sample]:
    """A deterministic subset of at most `limit` samples, in the original order."""
    if len(samples) <= limit:
        return samples
    keep = np.sort(np.random.default_rng(seed).choice(len(samples), limit, replace=False))
    return [samples[i] for i in keep]


def generated_sources(work_dir: Path, preset: str) -> dict[str, list[TrackSource]]:
    """map name -> its runs in seed order, generating the preset on first use."""
    from replay.synth.dataset import PRESETS, RunFiles, generate, preset_fingerprint

    data_dir = work_dir / "data" / f"{preset}-{preset_fingerprint(preset)}"
    by_map: dict[str, list[TrackSource]] = {}
    for config in PRESETS[preset]:
        files = RunFiles.of(data_dir, config.map_name, config.seed)
        if not (files.tracks.exists() and files.road_map.exists() and files.routes.exists()):
            print(f"generating {config.map_name} seed {config.seed} ...", file=sys.stderr)
            generate(config, data_dir)
        by_map.setdefault(config.map_name, []).append(load_source(files.tracks))
    return by_map


def build_experiment(config: ExperimentConfig) -> ExperimentData:
    """The experiment's three sample sets (module docstring), subsampled to the limits."""
    sc = config.sample_config
    exp = config.experiment
    if config.train_files:
        train, val = split_train_val([load_source(p) for p in config.train_files], sc)
        test = all_samples([load_source(p) for p in config.test_files], sc)
        description = f"{EXPERIMENTS[exp]} (real files)"
    else:
        runs = generated_sources(config.work_dir, config.preset)
        for name, sources in runs.items():
            if len(sources) < 2:
                raise ValueError(
                    f"preset {config.preset}: map {name} needs >= 2 runs (train, test)"
                )
        train_runs = {name: sources[:-1] for name, sources in runs.items()}
        test_runs = {name: sources[-1:] for name, sources in runs.items()}
        if exp == 1:
            roundabout = train_runs["roundabout"]
            exits = sorted({r.exit for r in roundabout[0].road_map.routes.values()})  # type: ignore[union-attr]
            chosen = config.train_exit or exits[0]
            if chosen not in exits:
                raise ValueError(f"unknown exit {chosen!r}; the roundabout's exits: {exits}")

            def keep(sample: Sample) -> bool:
                return route_exit(roundabout[0], sample.route_id) == chosen

            train, val = split_train_val(roundabout, sc, keep)
            test = all_samples(test_runs["roundabout"], sc)
            description = f"{EXPERIMENTS[exp]} (training exit {chosen})"
        elif exp == 2:
            train, val = split_train_val(train_runs["roundabout"], sc)
            test = all_samples(
                [s for name, ss in runs.items() if name != "roundabout" for s in ss], sc
            )
            description = EXPERIMENTS[exp]
        else:
            train, val = split_train_val([s for ss in train_runs.values() for s in ss], sc)
            test = all_samples([s for ss in test_runs.values() for s in ss], sc)
            description = EXPERIMENTS[exp]
    limits = config.limits
    train = subsample(train, limits["train"], config.seed)
    val = subsample(val, limits["val"], config.seed + 1)
    test = subsample(test, limits["test"], config.seed + 2)
    if exp == 3:
        test = add_history_noise(test, seed=config.seed + 3)
    if not train or not val or not test:
        raise ValueError(
            f"experiment {exp}: empty split (train {len(train)}, val {len(val)}, test {len(test)})"
        )
    return ExperimentData(exp, description, train, val, test)


def _log(stream: TextIO | None, text: str) -> None:
    if stream is not None:
        print(text, file=stream, flush=True)


def trained_lstm(config: ExperimentConfig, data: ExperimentData, log: TextIO | None) -> Any:
    """The experiment's social LSTM: reused when a cached file was trained on
    exactly this training split (same data fingerprint), else trained and saved."""
    from predictors.lstm.model_io import ModelFileError, load_model, save_trained
    from predictors.lstm.training import DEFAULT_TRAIN, QUICK_TRAIN, train_lstm

    path = model_dir(config) / "lstm.pt"
    fingerprint = sample_fingerprint(data.train)
    if path.exists():
        try:
            model, meta = load_model(path)
            if meta.data_fingerprint == fingerprint:
                _log(log, f"reusing {path}")
                return model
        except ModelFileError as exc:
            _log(log, f"retraining: {exc}")
    _log(log, f"training the social LSTM on {len(data.train)} samples ...")
    schedule = QUICK_TRAIN if config.quick else DEFAULT_TRAIN
    if config.max_epochs is not None:
        schedule = replace(schedule, max_epochs=config.max_epochs)
    model, metrics = train_lstm(
        data.train, data.val, seed=config.seed, train_config=schedule, progress=log is not None
    )
    save_trained(path, model, metrics)
    return model


def fitted_planner(config: ExperimentConfig, data: ExperimentData, log: TextIO | None) -> Any:
    """The planning-based predictor with theta fitted by max-ent IRL on (a subset
    of) the training split, reused when cached for exactly that subset."""
    from predictors.planning.irl import IrlConfig, fit_irl, load_weights
    from predictors.planning.planner import PlanningPredictor

    demos = subsample(
        data.train, min(IRL_LIMITS[config.quick], config.limits["train"]), config.seed + 4
    )
    path = model_dir(config) / "planner_weights.json"
    fingerprint = sample_fingerprint(demos)
    if path.exists():
        try:
            weights, meta = load_weights(path)
            if meta.get("data_fingerprint") == fingerprint:
                _log(log, f"reusing {path}")
                return PlanningPredictor(None, weights)
        except ValueError as exc:
            _log(log, f"refitting: {exc}")
    _log(log, f"fitting the planner's cost by max-ent IRL on {len(demos)} samples ...")
    result = fit_irl(demos, IrlConfig())
    result.save(path)
    _log(
        log,
        f"IRL: {result.fit_time_s:.1f} s fit, {result.feature_time_s:.1f} s features, "
        f"theta {np.round(result.theta, 4).tolist()}",
    )
    return PlanningPredictor(None, result.weights)


def model_dir(config: ExperimentConfig) -> Path:
    kind = "real" if config.train_files else config.preset
    return config.work_dir / "models" / f"exp{config.experiment}-{kind}"


@dataclass(frozen=True)
class Method:
    """A row of the table: a name and how it predicts a list of samples."""

    name: str
    predict: Callable[[Sequence[Sample]], Any]  # -> an object with mean_xy_m (B, F, 2)


def method_means(
    methods: Sequence[Method], data: ExperimentData, log: TextIO | None
) -> dict[str, dict[str, np.ndarray]]:
    """method -> split ("val", "test") -> predicted means (B, F, 2)."""
    means: dict[str, dict[str, np.ndarray]] = {}
    for method in methods:
        for split, samples in (("val", data.val), ("test", data.test)):
            started = time.perf_counter()
            means.setdefault(method.name, {})[split] = np.asarray(method.predict(samples).mean_xy_m)
            _log(log, f"{method.name} {split}: {time.perf_counter() - started:.1f} s")
    return means


def method_rows(
    means: dict[str, dict[str, np.ndarray]], data: ExperimentData
) -> list[dict[str, Any]]:
    rows = []
    for name, per_split in means.items():
        row: dict[str, Any] = {"method": name}
        for split, samples in (("val", data.val), ("test", data.test)):
            truth = np.stack([s.future_xy_m for s in samples])
            row[f"{split}_ade"] = float(np.mean(ade_m(per_split[split], truth)))
            row[f"{split}_fde"] = float(np.mean(fde_m(per_split[split], truth)))
            row[f"{split}_acc"] = None
        rows.append(row)
    return rows


TABLE_COLUMNS: Final = (
    ("val_acc", "Val acc", "{:.3f}"),
    ("test_acc", "Test acc", "{:.3f}"),
    ("val_ade", "Val ADE", "{:.3f}"),
    ("test_ade", "Test ADE", "{:.3f}"),
    ("val_ade_delayed", "Val ADE*", "{:.3f}"),
    ("test_ade_delayed", "Test ADE*", "{:.3f}"),
    ("val_delay_frames", "Val dly", "{:.1f}"),
    ("test_delay_frames", "Delay", "{:.1f}"),
    ("test_detection_rate", "Caught", "{:.1%}"),
    ("test_false_alarm_rate", "False al", "{:.1%}"),
    ("val_false_alarm_rate", "Val FA", "{:.1%}"),
)


def format_table(results: dict[str, Any]) -> str:
    """The paper's Table I layout (Val acc, Test acc, Val ADE, Test ADE), then
    ours: the delay-aware hybrid ADE (*: what a robot had, the planner from the
    step the detector fired), the switch delay in frames over the switch cases
    (a miss counts as the whole horizon, 30), the share caught on test, and the
    false-alarm rates."""
    lines = [
        f"Experiment {results['experiment']}: {results['description']}",
        f"samples: {results['sizes']}; switch case: e2e ADE > "
        f"{results.get('switch_threshold_m', float('nan')):.3f} m",
        f"{'Method':<18}" + "".join(f"{head:>10}" for _, head, _ in TABLE_COLUMNS),
    ]
    for row in results["rows"]:
        cells = "".join(
            f"{'-':>10}" if row.get(key) is None else f"{fmt.format(row[key]):>10}"
            for key, _, fmt in TABLE_COLUMNS
        )
        lines.append(f"{row['method']:<18}{cells}")
    lines.append(
        "* delay-aware: e2e until the detector fires, then the planner's prediction made then"
    )
    return "\n".join(lines)


def run_experiment(config: ExperimentConfig, log: TextIO | None = sys.stderr) -> dict[str, Any]:
    """Build the data, get the models, fill the predictor and detector rows,
    draw the figures, write results.json; return it."""
    from service.offline.experiment_detectors import detector_results, trained_ensemble
    from service.offline.figures import write_figures

    started = time.perf_counter()
    data = build_experiment(config)
    _log(log, f"experiment {config.experiment}: {data.description}; samples {data.sizes()}")
    lstm = trained_lstm(config, data, log)
    planner = fitted_planner(config, data, log)
    ensemble = trained_ensemble(
        model_dir(config) / "ensemble.pt", data, lstm, config.quick, config.seed, log
    )
    methods = [
        Method("e2e", lstm.predict_samples),
        Method("plan", planner.predict),
        Method("cv", CvPredictor().predict_samples),
    ]
    means = method_means(methods, data, log)
    detected = detector_results(
        data, lstm, ensemble, planner, model_dir(config), config.seed, log, means["plan"]
    )
    results = {
        "experiment": config.experiment,
        "description": data.description,
        "quick": config.quick,
        "sizes": data.sizes(),
        "switch_threshold_m": detected.label_threshold_m,
        "rows": method_rows(means, data) + detected.rows,
    }
    results["figures"] = write_figures(config.out_dir, detected)
    results["seconds"] = round(time.perf_counter() - started, 1)
    atomic_write_text(config.out_dir / "results.json", json.dumps(results, indent=1) + "\n")
    return results
