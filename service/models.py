"""The service's models: a social LSTM, the planner's IRL weights and the fitted
online detector, in one folder:

    DIR/lstm.pt              predictors.lstm.model_io (weights only + metadata)
    DIR/planner_weights.json predictors.planning.irl
    DIR/detector.json        detectors.online.OnlineDetector.to_json, one per statistic
    DIR/manifest.json        what they were trained on, written last

This module only loads them (the daemon imports it). Training them, on first
use by `serve`, `demo` and `bench`, is service.offline.training (train_models,
ensure_models), which writes the folder atomically.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from detectors.online import OnlineDetector
from predictors.lstm.social_lstm import SocialLstm
from predictors.planning.planner import PlanningPredictor

DEFAULT_MODELS_DIR: Final = Path("runs/service-models")
MANIFEST_VERSION: Final = 1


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
