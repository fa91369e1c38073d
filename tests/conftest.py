"""Shared fixtures: small but really trained service models (one per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from replay.synth import dataset
from replay.synth.scenario import ScenarioConfig

TINY_RUNS = tuple(ScenarioConfig(m, 1.0, seed) for m in ("roundabout", "merge") for seed in (0, 1))


@pytest.fixture(scope="session")
def service_models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models folder (service.models) trained on two minutes of generated
    roundabout and merge traffic: a real LSTM (a few epochs), a real IRL fit and
    fitted online detectors, in about 20 s."""
    from dataclasses import replace

    from service.offline.training import QUICK, train_models

    root = tmp_path_factory.mktemp("service-models")
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(dataset.PRESETS, "quick", TINY_RUNS)
        recipe = replace(QUICK, max_train_samples=1500, irl_samples=300).with_max_epochs(4)
        train_models(root / "models", root / "work", recipe, log=None)
    return root / "models"
