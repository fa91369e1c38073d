"""The service's models: a social LSTM, the planner's IRL weights and the fitted
online detector, in one folder:

    DIR/lstm.pt              predictors.lstm.model_io (weights only + metadata)
    DIR/planner_weights.json predictors.planning.irl
    DIR/detector.json        detectors.online.OnlineDetector.to_json, one per statistic
    DIR/calibration.json     optional: detectors.calibration.OfflineCalibration, the
                             per-(source, step) std scales fitted on validation data
                             (absent: none, the online calibration starts from 1)
    DIR/manifest.json        what they were trained on, written last

This module only loads them (the daemon imports it). Making them on first use
by `serve`, `demo` and `bench` is service.offline.first_use (ensure_models: a
copy of the models shipped with the package, or training them with
service.offline.training's train_models), which writes the folder atomically.

The LSTM is served by an inference engine (`LstmEngine`): by default ONNX
Runtime (predictors.lstm.onnx_engine.OnnxLstm, exported from the weights at
load time, about a second; `predict` of a 50- or 100-agent frame in about 0.72
of eager torch's time on one thread, `hybrid-predict bench lstm`), or the
torch model itself. Either is a SocialLstm. Training and the offline
evaluations use the torch model (predictors.lstm.model_io.load_model).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any, Final

from detectors.calibration import OfflineCalibration
from detectors.online import OnlineDetector
from predictors.lstm.social_lstm import SocialLstm
from predictors.planning.planner import PlanningPredictor

DEFAULT_MODELS_DIR: Final = Path("runs/service-models")
CALIBRATION_FILE: Final = "calibration.json"
MANIFEST_VERSION: Final = 1


class LstmEngine(str, Enum):
    """What runs the service's LSTM (module docstring)."""

    ONNX = "onnx"
    TORCH = "torch"


DEFAULT_LSTM_ENGINE: Final = LstmEngine.ONNX


def lstm_engine(model: SocialLstm, engine: LstmEngine | str = DEFAULT_LSTM_ENGINE) -> SocialLstm:
    """`model` behind `engine`: an OnnxLstm exported from it (one intra-op
    thread), or for torch the model itself (a plain SocialLstm of an OnnxLstm's
    weights)."""
    engine = LstmEngine(engine)
    if engine is LstmEngine.TORCH:
        if type(model) is SocialLstm:
            return model
        plain = SocialLstm(model.config, model.normalisation, model.members)
        plain.load_state_dict(model.state_dict())
        return plain.eval()
    from predictors.lstm.onnx_engine import OnnxLstm

    return model if isinstance(model, OnnxLstm) else OnnxLstm(model)


@dataclass(frozen=True, eq=False)
class ServiceModels:
    lstm: SocialLstm
    planner: PlanningPredictor
    detectors: dict[str, OnlineDetector]  # by statistic
    manifest: dict[str, Any]
    calibration: OfflineCalibration | None = None  # DIR/calibration.json, if any

    def with_lstm_engine(self, engine: LstmEngine | str = DEFAULT_LSTM_ENGINE) -> ServiceModels:
        """The same models with the LSTM behind `engine` (lstm_engine)."""
        lstm = lstm_engine(self.lstm, engine)
        return self if lstm is self.lstm else replace(self, lstm=lstm)


def load_models(models_dir: Path, lstm: LstmEngine | str = DEFAULT_LSTM_ENGINE) -> ServiceModels:
    """The models in `models_dir`, the LSTM behind the `lstm` engine; ValueError
    naming the file that is missing or bad."""
    from predictors.lstm.model_io import load_model
    from predictors.planning.irl import load_weights

    engine = LstmEngine(lstm)  # a bad name fails before any file is read
    manifest_path = models_dir / "manifest.json"
    if not manifest_path.is_file():
        raise ValueError(f"{models_dir}: no manifest.json (not a complete models folder)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{manifest_path}: not JSON: {exc}") from exc
    if manifest.get("version") != MANIFEST_VERSION:
        raise ValueError(f"{manifest_path}: version {manifest.get('version')!r}, want 1")
    model, _ = load_model(models_dir / "lstm.pt")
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
    calibration_path = models_dir / CALIBRATION_FILE
    calibration = OfflineCalibration.load(calibration_path) if calibration_path.is_file() else None
    return ServiceModels(
        lstm_engine(model, engine),
        PlanningPredictor(None, weights),
        detectors,
        manifest,
        calibration,
    )
