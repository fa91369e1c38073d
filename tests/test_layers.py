"""The online side (the daemon and its model loading) never loads the offline
side: experiments, benches, experiment splits or the data generator."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OFFLINE = ("service.offline", "service.bench", "replay.splits", "replay.synth")


@pytest.mark.parametrize("module", ["service.daemon", "service.models"])
def test_the_online_side_loads_no_offline_module(module: str) -> None:
    code = (
        "import importlib, json, sys\n"
        f"importlib.import_module({module!r})\n"
        f"prefixes = {OFFLINE!r}\n"
        "print(json.dumps(sorted(m for m in sys.modules\n"
        "    if any(m == p or m.startswith(p + '.') for p in prefixes))))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == []


def test_predictors_and_detectors_do_not_import_the_service() -> None:
    code = (
        "import json, sys\n"
        "import detectors.classifier, detectors.gan, detectors.features\n"
        "import predictors.lstm.training, predictors.lstm.ensemble\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] == 'service')))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == []
