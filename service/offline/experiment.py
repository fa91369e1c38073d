"""The paper's experiments I-III: data splits, models (trained or reused), rows.

`run_experiment` builds the experiment's train / validation / test samples
(replay.splits.EXPERIMENTS, one entry per experiment), trains the social LSTM
and fits the planner's cost by IRL on the training split only, by the training
recipe (service.offline.training: QUICK with --quick, else FULL), or reuses the
models cached for exactly that training data (training.cached_model); then it
predicts every validation and test sample with each predictor and writes
`results.json` (atomically) with one row per predictor (named by its `name`)
and per detector (the `cv_route` row: the Kalman filter along the route, the
service's Kalman source; each detector row's `*_blend` metrics: the hybrid
with the service's blended fallback, and `*_blend_all`: the samples kept on
e2e blended too, service.offline.experiment_blend):

    {"experiment": 1, "quick": bool, "sizes": {...}, "rows": [
        {"method": "e2e", "val_ade": .., "test_ade": .., "val_fde": .., "test_fde": ..,
         "val_acc": null, "test_acc": null}, ...]}

Generated data lives in WORK/data/<preset>-<fingerprint of the preset and the
generator's code>, made on first use (replay.synth.dataset.generated_sources).
Per map, the run with the highest seed is the test run and the others are the
training runs (validation = 1 track in 5 of them held out). Real files:
`--train` and `--test` name them; with their map (`road_map`, --map) every
vehicle track's ground-truth route is its map-matched one
(replay.sources.load_source), and the targets no route matches are left out
(replay.splits.Experiment.file_samples, counted in `excluded_oracle_samples`).

Routes. The rows above give every sample its ground-truth route (the paper's
protocol, `route_truth`). Wherever the samples have a map (generated data, or
real files with --map), the same models are evaluated a second time with
each validation and test sample's routes inferred from its 1 s history
(service.offline.experiment_routes), under `inferred_routes`:

    {"route": .., "switch_threshold_m": .., "routes": {"val": {..}, "test": {..}},
     "rows": [same rows as above], "comparison": [{"method", "test_ade_oracle",
     "test_ade_inferred", "test_ade_ratio", ...}]}

(null, with `inferred_routes_skipped` saying why, for real files without a map).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TextIO

import numpy as np

from predictors.kalman import CvPredictor, CvRoutePredictor
from predictors.prediction import Predictor, ade_m, fde_m
from replay.files import atomic_write_text
from replay.samples import SampleConfig, sample_fingerprint
from replay.sources import TrackSource, load_source
from replay.splits import EXPERIMENTS, ExperimentData, add_history_noise
from service.console import Console
from service.offline.experiment_blend import add_blend_metrics
from service.offline.training import (
    FULL,
    QUICK,
    TrainingRecipe,
    cached_model,
    fit_planner_cost,
    generated,
    train_social_lstm,
    trained_fingerprint,
)

if TYPE_CHECKING:
    from predictors.lstm.social_lstm import SocialLstm
    from predictors.planning.planner import PlanningPredictor
    from replay.maps import RoadMap
    from service.offline.experiment_detectors import FittedDetectors

# run_experiment's stages, in order (its progress bar)
STAGES: Final = (
    "data",
    "social LSTM",
    "planner's cost",
    "ensemble",
    "predictions",
    "detectors",
    "inferred routes",
    "figures",
)


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment run. `train_files`/`test_files` switch to real recordings;
    `road_map` is their map (map-matched routes, and the inferred-route table)."""

    experiment: int
    quick: bool = False
    out_dir: Path = Path("runs/experiment")
    work_dir: Path = Path("runs")
    seed: int = 0
    train_exit: str | None = None
    train_files: tuple[Path, ...] = ()
    test_files: tuple[Path, ...] = ()
    sample_config: SampleConfig = field(default_factory=SampleConfig)
    max_samples: dict[str, int] | None = None  # overrides the recipe's caps (train, val, test)
    max_epochs: int | None = None  # overrides the recipe's LSTM schedule's
    road_map: RoadMap | None = None
    speed_limit_mps: float | None = None  # real files: of their own-track paths

    def __post_init__(self) -> None:
        if self.experiment not in EXPERIMENTS:
            raise ValueError(
                f"experiment must be one of {sorted(EXPERIMENTS)}, got {self.experiment}"
            )
        if bool(self.train_files) != bool(self.test_files):
            raise ValueError("give both --train and --test files, or neither")
        if self.road_map is not None and not self.train_files:
            raise ValueError(
                "--map is the map of real files (--train, --test); generated data has its maps"
            )
        QUICK.with_caps(self.max_samples)  # unknown cap names fail here, not mid-run

    @property
    def recipe(self) -> TrainingRecipe:
        """QUICK with --quick, else FULL, with this run's seed and overrides."""
        base = QUICK if self.quick else FULL
        return (
            replace(base, seed=self.seed)
            .with_caps(self.max_samples)
            .with_max_epochs(self.max_epochs)
        )

    @property
    def preset(self) -> str:
        return self.recipe.preset


def build_experiment(
    config: ExperimentConfig, log: Console | TextIO | None = None, noisy_test: bool | None = None
) -> ExperimentData:
    """The experiment's three sample sets (module docstring), within the recipe's caps.
    `noisy_test` False leaves out experiment III's history noise (its test runs
    as recorded: the in-distribution reference of service.offline.coverage;
    the returned data's `noisy_test` still names the experiment's); None: as
    the experiment says."""
    console = Console.of(log)
    spec = EXPERIMENTS[config.experiment]
    recipe = config.recipe
    sc = config.sample_config
    excluded: dict[str, int] = {}
    if config.train_files:

        def load(paths: tuple[Path, ...]) -> list[TrackSource]:
            return [load_source(p, config.speed_limit_mps, config.road_map) for p in paths]

        train_sources, test_sources = load(config.train_files), load(config.test_files)
        sources = train_sources + test_sources
        split = spec.file_samples(train_sources, test_sources, sc, config.train_exit)
        train, val, test, description = split.train, split.val, split.test, split.description
        excluded = split.excluded_oracle_samples
        if config.road_map is not None:
            truth = "map-matched, the map route that explains the whole track"
            if any(s.road_map is not config.road_map for s in sources):
                truth = "map-matched, or the generator's route for generated files"
        else:
            truth = "the track's own smoothed track, an oracle: no map"
    else:
        runs = generated(config.work_dir, recipe.preset, console)
        sources = [s for ss in runs.values() for s in ss]
        try:
            train, val, test, description = spec.samples(runs, sc, config.train_exit)
        except ValueError as exc:
            raise ValueError(f"preset {recipe.preset}: {exc}") from None
        truth = "the generator's route"
    train, val, test = recipe.capped(train, val, test)
    if spec.noisy_test if noisy_test is None else noisy_test:
        test = add_history_noise(test, seed=config.seed + 3)
    if not train or not val or not test:
        raise ValueError(
            f"experiment {spec.number}: empty split "
            f"(train {len(train)}, val {len(val)}, test {len(test)})"
        )
    maps = {s.recording.source: s.road_map for s in sources if s.road_map is not None}
    return ExperimentData(spec.number, description, train, val, test, maps, truth, excluded)


def trained_lstm(config: ExperimentConfig, data: ExperimentData, console: Console) -> SocialLstm:
    """The experiment's social LSTM: reused when a cached file was trained on
    exactly this training split by this schedule, else trained and saved."""
    from predictors.lstm.model_io import load_model, save_trained

    def load(path: Path) -> tuple[SocialLstm, str]:
        model, meta = load_model(path)
        return model, meta.data_fingerprint

    fingerprint = trained_fingerprint(data.train, config.recipe.schedule)

    def build() -> tuple[SocialLstm, Callable[[Path], None]]:
        model, metrics = train_social_lstm(data.train, data.val, config.recipe, console)

        def save(path: Path) -> None:
            save_trained(path, model, replace(metrics, data_fingerprint=fingerprint))

        return model, save

    path = model_dir(config) / "lstm.pt"
    return cached_model(path, fingerprint, load, build, console, "the social LSTM")


def fitted_planner(
    config: ExperimentConfig, data: ExperimentData, console: Console
) -> PlanningPredictor:
    """The planning-based predictor with theta fitted by max-ent IRL on the
    recipe's demonstrations from the training split, reused when cached for
    exactly those samples."""
    from predictors.planning.config import CostWeights
    from predictors.planning.irl import load_weights
    from predictors.planning.planner import PlanningPredictor

    demos = config.recipe.irl_demonstrations(data.train)

    def load(path: Path) -> tuple[CostWeights, str]:
        weights, meta = load_weights(path)
        return weights, str(meta.get("data_fingerprint", ""))

    def build() -> tuple[CostWeights, Callable[[Path], None]]:
        result = fit_planner_cost(demos, console)
        return result.weights, result.save

    path = model_dir(config) / "planner_weights.json"
    weights = cached_model(
        path, sample_fingerprint(demos), load, build, console, "the planner's cost"
    )
    return PlanningPredictor(None, weights)


def model_dir(config: ExperimentConfig) -> Path:
    kind = config.preset
    if config.train_files:
        kind = "real-map" if config.road_map is not None else "real"
    return config.work_dir / "models" / f"exp{config.experiment}-{kind}"


def row_name(predictor: Predictor) -> str:
    """A predictor's row in the table: its `name` (replay.types.Source for the three)."""
    name = predictor.name
    return str(name.value) if isinstance(name, Enum) else str(name)


def predictor_means(
    predictors: Sequence[Predictor], data: ExperimentData, console: Console
) -> dict[str, dict[str, np.ndarray]]:
    """predictor's row name -> split ("val", "test") -> predicted means (B, F, 2)."""
    means: dict[str, dict[str, np.ndarray]] = {}
    for predictor in predictors:
        name = row_name(predictor)
        for split, samples in (("val", data.val), ("test", data.test)):
            started = time.perf_counter()
            prediction = predictor.predict_samples(samples)
            means.setdefault(name, {})[split] = np.asarray(prediction.mean_xy_m)
            console.say(f"{name} {split}: {time.perf_counter() - started:.1f} s")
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
    ("val_ade_blend", "Val blend", "{:.3f}"),
    ("test_ade_blend", "Test blend", "{:.3f}"),
    ("test_ade_blend_delayed", "Test blend*", "{:.3f}"),
    ("val_ade_blend_all", "Val all", "{:.3f}"),
    ("test_ade_blend_all", "Test all", "{:.3f}"),
    ("test_ade_blend_all_delayed", "Test all*", "{:.3f}"),
    ("val_delay_frames", "Val dly", "{:.1f}"),
    ("test_delay_frames", "Delay", "{:.1f}"),
    ("test_detection_rate", "Caught", "{:.1%}"),
    ("test_false_alarm_rate", "False al", "{:.1%}"),
    ("val_false_alarm_rate", "Val FA", "{:.1%}"),
)


def _rows_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [f"{'Method':<20}" + "".join(f"{head:>12}" for _, head, _ in TABLE_COLUMNS)]
    for row in rows:
        cells = "".join(
            f"{'-':>12}" if row.get(key) is None else f"{fmt.format(row[key]):>12}"
            for key, _, fmt in TABLE_COLUMNS
        )
        lines.append(f"{row['method']:<20}{cells}")
    return lines


def format_table(results: dict[str, Any]) -> str:
    """The paper's Table I layout (Val acc, Test acc, Val ADE, Test ADE), then
    ours: the delay-aware hybrid ADE (*: what a robot had, the planner from the
    step the detector fired), the hybrid with the service's blended fallback
    and the all-blend (service.offline.experiment_blend), the switch delay in
    frames over the switch cases (a miss counts as the whole horizon, 30), the
    share caught on test, and the false-alarm rates. Twice where there are
    inferred routes: with the ground-truth route, then with the route inferred
    from the history, and the comparison of the two."""
    from service.offline.experiment_routes import format_comparison

    lines = [
        f"Experiment {results['experiment']}: {results['description']}",
        f"samples: {results['sizes']}; switch case: e2e ADE > "
        f"{results.get('switch_threshold_m', float('nan')):.3f} m",
    ]
    excluded = results.get("excluded_oracle_samples") or {}
    if any(excluded.values()):
        lines.append(
            "left out, no map route matched their target (their own track would be an "
            f"oracle): {excluded} samples"
        )
    lines.append(f"routes: ground truth, {results.get('route_truth', 'given')}")
    lines += _rows_table(results["rows"])
    inferred = results.get("inferred_routes")
    if inferred is not None:
        lines += ["", f"routes: {inferred['route']}"]
        lines += _rows_table(inferred["rows"])
        lines += ["", format_comparison(results)]
    elif results.get("inferred_routes_skipped"):
        lines += ["", f"no inferred-route table: {results['inferred_routes_skipped']}"]
    lines.append(
        "* delay-aware: e2e until the detector fires, then the planner's prediction made then"
    )
    lines.append(
        "blend: the hybrid with the service's fallback, plan, e2e and cv_route blended at the "
        "shares each recording learnt online (blend*: delay-aware)"
    )
    lines.append(
        "all: the blend, and the samples the detector keeps on e2e blended too, at a second set "
        "of shares learnt online from them, e2e alone until the evidence says otherwise "
        "(offline only: it needs every agent's plan; all*: delay-aware)"
    )
    return "\n".join(lines)


def inferred_route_results(
    config: ExperimentConfig,
    data: ExperimentData,
    fitted: FittedDetectors,
    lstm: SocialLstm,
    ensemble: SocialLstm,
    planner: Predictor,
    oracle_rows: list[dict[str, Any]],
    console: Console,
) -> dict[str, Any]:
    """The `inferred_routes` entry of results.json (module docstring): the same
    models and fitted detectors on the validation and test samples with their
    routes inferred from their histories (service.offline.experiment_routes)."""
    from service.offline.experiment_detectors import score_detectors
    from service.offline.experiment_routes import (
        CvWhereUnrouted,
        comparison_rows,
        inferred_split,
    )

    started = time.perf_counter()
    inferred, found = inferred_split(data)
    console.say(
        f"routes inferred in {time.perf_counter() - started:.1f} s: "
        + "; ".join(
            f"{split} {f['unrouted']} of {f['samples']} without a route, top-1 {f['route_top1']}"
            for split, f in found.items()
        )
    )
    e2e, plan = CvWhereUnrouted(lstm), CvWhereUnrouted(planner)
    cv_route = CvWhereUnrouted(CvRoutePredictor())
    means = predictor_means([e2e, plan, CvPredictor(), cv_route], inferred, console)
    detected = score_detectors(
        fitted,
        inferred.val,
        inferred.test,
        inferred.noisy_test,
        e2e,
        CvWhereUnrouted(ensemble),
        plan,
        config.seed,
        console,
        means[row_name(plan)],
    )
    add_blend_metrics(
        detected.rows, detected.decisions, detected.splits, e2e, cv_route, means["cv_route"]
    )
    rows = method_rows(means, inferred) + detected.rows
    return {
        "route": inferred.route_truth,
        "fallback": "targets with no route: cv for both predictors (and so for every hybrid)",
        "switch_threshold_m": detected.label_threshold_m,
        "routes": found,
        "rows": rows,
        "comparison": comparison_rows(oracle_rows, rows),
    }


def run_experiment(
    config: ExperimentConfig, log: Console | TextIO | None = sys.stderr
) -> dict[str, Any]:
    """Build the data, get the models, fill the predictor and detector rows,
    draw the figures, write results.json; return it. Progress (a bar over
    STAGES, status lines) goes to `log`."""
    from predictors.planning.pool import PlannerPool
    from predictors.processes import available_cores
    from service.offline.experiment_detectors import (
        fit_detectors,
        score_detectors,
        start_ensemble,
    )
    from service.offline.figures import write_figures

    console = Console.of(log)
    stage = iter(STAGES)
    with (
        console.bar(len(STAGES), f"experiment {config.experiment}", "stage") as stages,
        ExitStack() as stack,
    ):

        def done() -> None:
            stages.update(note=next(stage))

        data = build_experiment(config, console)
        console.say(f"experiment {config.experiment}: {data.description}; samples {data.sizes()}")
        done()
        ensemble_of = start_ensemble(
            model_dir(config) / "ensemble.pt", data, config.recipe, console, stack
        )
        lstm = trained_lstm(config, data, console)
        done()
        planner = stack.enter_context(
            PlannerPool(fitted_planner(config, data, console), available_cores())
        )
        done()
        ensemble = ensemble_of(lstm)
        done()
        cv_route = CvRoutePredictor()
        predictors: list[Predictor] = [lstm, planner, CvPredictor(), cv_route]
        means = predictor_means(predictors, data, console)
        done()
        fitted = fit_detectors(data, lstm, ensemble, model_dir(config), config.seed, console)
        detected = score_detectors(
            fitted,
            data.val,
            data.test,
            data.noisy_test,
            lstm,
            ensemble,
            planner,
            config.seed,
            console,
            means[row_name(planner)],
        )
        add_blend_metrics(
            detected.rows, detected.decisions, detected.splits, lstm, cv_route, means["cv_route"]
        )
        done()
        results: dict[str, Any] = {
            "experiment": config.experiment,
            "description": data.description,
            "quick": config.quick,
            "sizes": data.sizes(),
            "switch_threshold_m": detected.label_threshold_m,
            "route_truth": data.route_truth,
            "excluded_oracle_samples": dict(data.excluded_oracle_samples),
            "rows": method_rows(means, data) + detected.rows,
            "inferred_routes": None,
        }
        if data.maps:
            results["inferred_routes"] = inferred_route_results(
                config, data, fitted, lstm, ensemble, planner, results["rows"], console
            )
        else:
            results["inferred_routes_skipped"] = "the files have no map (give it with --map)"
        done()
        results["figures"] = write_figures(config.out_dir, detected)
        done()
    results["seconds"] = round(console.elapsed_s(), 1)
    atomic_write_text(config.out_dir / "results.json", json.dumps(results, indent=1) + "\n")
    return results
