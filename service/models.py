"""The service's models: a social LSTM, the planner's IRL weights and the fitted
online detector, in one folder:

    DIR/lstm.pt              predictors.lstm.model_io (weights only + metadata)
    DIR/planner_weights.json predictors.planning.irl
    DIR/detector.json        detectors.online.OnlineDetector.to_json, one per statistic
    DIR/manifest.json        what they were trained on, written last

`ensure_models` loads them, or trains them on first use on the generated
`quick` preset (all three maps; about two to three minutes on two cores) and
writes the folder under a temporary name, renamed when complete, so a folder
that exists holds a whole, consistent set.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np

from detectors.base import DetectorInputs, switch_labels, switch_threshold_m
from detectors.online import STATISTICS, OnlineConfig, OnlineDetector
from predictors.lstm.social_lstm import SocialLstm
from predictors.planning.planner import PlanningPredictor
from predictors.prediction import ade_m
from replay.samples import SampleConfig
from replay.splits import split_train_val

DEFAULT_MODELS_DIR: Final = Path("runs/service-models")
MANIFEST_VERSION: Final = 1


@dataclass(frozen=True)
class TrainingRecipe:
    """How first-use models are made: the generated preset, sample caps, epochs."""

    preset: str = "quick"
    max_train_samples: int = 8000
    max_val_samples: int = 1500
    irl_samples: int = 1500
    max_epochs: int | None = None
    seed: int = 0
    # per prediction: an agent's alarm is the largest statistic over its ~30
    # outstanding predictions, which raises more false alarms per agent than the
    # per-sample rate the experiment tables use (5 %)
    false_alarm_target: float = 0.01


@dataclass(frozen=True, eq=False)
class ServiceModels:
    lstm: SocialLstm
    planner: PlanningPredictor
    detectors: dict[str, OnlineDetector]  # by statistic
    manifest: dict[str, Any]


def load_models(models_dir: Path) -> ServiceModels:
    """The models in `models_dir`; ValueError naming the file that is missing or bad."""
    from predictors.lstm.model_io import load_model
    from predictors.planning.irl import load_weights

    manifest_path = models_dir / "manifest.json"
    if not manifest_path.is_file():
        raise ValueError(f"{models_dir}: no manifest.json (not a complete models folder)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{manifest_path}: not JSON: {exc}") from exc
    if manifest.get("version") != MANIFEST_VERSION:
        raise ValueError(f"{manifest_path}: version {manifest.get('version')!r}, want 1")
    lstm, _ = load_model(models_dir / "lstm.pt")
    weights, _ = load_weights(models_dir / "planner_weights.json")
    detector_path = models_dir / "detector.json"
    try:
        docs = json.loads(detector_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{detector_path}: {exc}") from exc
    detectors = {
        name: OnlineDetector.from_json(doc, f"{detector_path}[{name}]")
        for name, doc in docs.items()
    }
    return ServiceModels(lstm, PlanningPredictor(None, weights), detectors, manifest)


def train_models(
    models_dir: Path,
    work_dir: Path,
    recipe: TrainingRecipe = TrainingRecipe(),
    log: TextIO | None = sys.stderr,
) -> ServiceModels:
    """Train the LSTM, fit the planner's cost and the online detectors on the
    generated preset (all maps), and write `models_dir` atomically."""
    from predictors.lstm.model_io import save_trained
    from predictors.lstm.training import QUICK_TRAIN, train_lstm
    from predictors.planning.irl import IrlConfig, fit_irl
    from service.offline.experiment import generated_sources, subsample

    started = time.perf_counter()

    def say(text: str) -> None:
        if log is not None:
            print(f"models: {text} ({time.perf_counter() - started:.0f} s)", file=log, flush=True)

    sources = [s for runs in generated_sources(work_dir, recipe.preset).values() for s in runs]
    train, val = split_train_val(sources, SampleConfig())
    train = subsample(train, recipe.max_train_samples, recipe.seed)
    val = subsample(val, recipe.max_val_samples, recipe.seed + 1)
    say(f"training the social LSTM on {len(train)} samples")
    schedule = QUICK_TRAIN
    if recipe.max_epochs is not None:
        from dataclasses import replace

        schedule = replace(schedule, max_epochs=recipe.max_epochs)
    lstm, metrics = train_lstm(train, val, seed=recipe.seed, train_config=schedule, progress=False)
    say(f"fitting the planner's cost on {min(recipe.irl_samples, len(train))} samples")
    irl = fit_irl(subsample(train, recipe.irl_samples, recipe.seed + 4), IrlConfig())
    say("fitting the online detectors")
    e2e = lstm.predict_samples(train)
    truth = np.stack([s.future_xy_m for s in train])
    inputs = DetectorInputs(train, e2e, truth)
    threshold_m = switch_threshold_m(ade_m(e2e, truth))
    switch = switch_labels(inputs, threshold_m)
    detectors = {}
    for statistic in STATISTICS:
        detector = OnlineDetector(
            OnlineConfig(statistic=statistic, false_alarm_target=recipe.false_alarm_target)
        )
        detector.fit(inputs, switch)
        detectors[statistic] = detector
    manifest = {
        "version": MANIFEST_VERSION,
        "recipe": recipe.__dict__,
        "train_samples": len(train),
        "val_samples": len(val),
        "val_ade_m": metrics.best.val_ade_m,
        "switch_threshold_m": threshold_m,
        "seconds": round(time.perf_counter() - started, 1),
    }
    models_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{models_dir.name}.", dir=models_dir.parent))
    try:
        save_trained(tmp / "lstm.pt", lstm, metrics)
        irl.save(tmp / "planner_weights.json")
        (tmp / "detector.json").write_text(
            json.dumps({k: d.to_json() for k, d in detectors.items()}, indent=1)
        )
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        if models_dir.exists():
            shutil.rmtree(models_dir)
        os.replace(tmp, models_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    say(f"wrote {models_dir}")
    return ServiceModels(lstm, PlanningPredictor(None, irl.weights), detectors, manifest)


def ensure_models(
    models_dir: Path,
    work_dir: Path,
    recipe: TrainingRecipe = TrainingRecipe(),
    log: TextIO | None = sys.stderr,
) -> ServiceModels:
    """Load the folder's models, training them first when the folder is absent.
    A folder that exists but is broken is an error, never silently replaced."""
    if not models_dir.exists():
        if log is not None:
            print(f"models: {models_dir} does not exist; training the default models", file=log)
        return train_models(models_dir, work_dir, recipe, log)
    return load_models(models_dir)
