"""The service's models on first use: the shipped copy or training (service.offline.first_use)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

from service.console import Console
from service.models import load_models
from service.offline.first_use import (
    REFRESH_COMMAND,
    SHIPPED_FILE,
    SHIPPED_MODELS_DIR,
    copy_shipped,
    ensure_models,
    mismatch,
)
from service.offline.training import QUICK, TrainingData


def test_the_shipped_models_are_what_the_default_training_makes() -> None:
    why = mismatch(SHIPPED_MODELS_DIR)
    assert why is None, f"{why}: refresh them with `{REFRESH_COMMAND}`"
    shipped = json.loads((SHIPPED_MODELS_DIR / SHIPPED_FILE).read_text())
    assert shipped["command"] == REFRESH_COMMAND
    models = load_models(SHIPPED_MODELS_DIR)
    assert set(models.detectors) == {"bayes_inc", "cusum"}
    fitted = models.manifest["detector_thresholds"]["streams"]
    for name, detector in models.detectors.items():
        assert detector.threshold == fitted[name]["threshold"]
    assert models.calibration is not None


def test_an_absent_models_folder_gets_the_shipped_copy(tmp_path: Path) -> None:
    models_dir, work_dir = tmp_path / "models", tmp_path / "work"
    models = ensure_models(models_dir, work_dir, log=None)
    shipped = sorted(p.name for p in SHIPPED_MODELS_DIR.iterdir())
    assert sorted(p.name for p in models_dir.iterdir()) == shipped
    for name in shipped:
        assert (models_dir / name).read_bytes() == (SHIPPED_MODELS_DIR / name).read_bytes()
    assert not work_dir.exists()  # nothing generated, nothing trained
    assert models.manifest == json.loads((SHIPPED_MODELS_DIR / "manifest.json").read_text())


def test_other_training_does_not_get_the_shipped_copy(tmp_path: Path) -> None:
    console = Console.of(None)
    roundabout = TrainingData(("roundabout",))
    other_seed = replace(QUICK, seed=QUICK.seed + 1)
    for recipe, data, reason in (
        (QUICK, roundabout, "trained on every map, not on roundabout"),
        (other_seed, TrainingData(), "another recipe"),
    ):
        assert reason in (mismatch(SHIPPED_MODELS_DIR, recipe, data) or "")
        assert not copy_shipped(tmp_path / "models", recipe, data, console)
        assert not (tmp_path / "models").exists()
    stale = tmp_path / "stale"
    shutil.copytree(SHIPPED_MODELS_DIR, stale)
    (stale / SHIPPED_FILE).write_text(json.dumps({"data": "0123456789ab"}))
    assert "'0123456789ab'" in (mismatch(stale) or "")
    assert not copy_shipped(tmp_path / "models", QUICK, TrainingData(), console, stale)
    assert not (tmp_path / "models").exists()
    assert not copy_shipped(tmp_path / "models", QUICK, TrainingData(), console, tmp_path / "no")
    assert not (tmp_path / "models").exists()
