"""Layering: the replay scenes (replay.stream.scene) and the offline evaluation
that places decision logs in them load without Zenoh."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "module", ["replay.stream.scene", "service.offline.evaluate", "service.offline.comparison"]
)
def test_module_does_not_import_zenoh(module: str) -> None:
    code = (
        "import importlib, sys\n"
        f"importlib.import_module({module!r})\n"
        "print(sorted(m for m in sys.modules if m == 'zenoh' or m.startswith('zenoh.')))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", f"{module} imports zenoh: {done.stdout.strip()}"
