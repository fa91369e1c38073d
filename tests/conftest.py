"""Shared fixtures: small but really trained service models (one per session)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from replay.synth import dataset
from replay.synth.scenario import ScenarioConfig
from service.zenoh_session import free_port, loopback_config

TINY_RUNS = tuple(ScenarioConfig(m, 1.0, seed) for m in ("roundabout", "merge") for seed in (0, 1))


@pytest.fixture(scope="session")
def service_models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models folder (service.models) trained on two minutes of generated
    roundabout and merge traffic: a real LSTM (a few epochs), a real IRL fit,
    online detectors with thresholds fitted on 0.3-minute validation streams
    and the calibration of its stds, in about 50 s
    on two 2.0 GHz Xeon cores."""
    from dataclasses import replace

    from service.offline.training import QUICK, train_models

    root = tmp_path_factory.mktemp("service-models")
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(dataset.PRESETS, "quick", TINY_RUNS)
        recipe = replace(
            QUICK,
            max_train_samples=1500,
            irl_samples=300,
            calibration_samples=120,
            stream_fit_minutes=0.3,
        ).with_max_epochs(4)
        train_models(root / "models", root / "work", recipe, log=None)
    return root / "models"


@pytest.fixture()
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """A (server, client) pair of Zenoh sessions on a free loopback port,
    multicast scouting off."""
    port = free_port()
    server = zenoh.open(loopback_config(port, listen=True))
    client = zenoh.open(loopback_config(port, listen=False))
    yield server, client
    client.close()
    server.close()
