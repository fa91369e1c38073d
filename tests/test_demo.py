"""The demo, end to end but small: serve in its own process, a short replay,
the recording, the decision log and the evaluation it prints."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from service.offline.demo import DemoConfig, format_demo, run_demo


def test_demo_serves_replays_and_evaluates(service_models_dir: Path, tmp_path: Path) -> None:
    config = DemoConfig(
        out_dir=tmp_path / "demo",
        models_dir=service_models_dir,
        work_dir=tmp_path / "work",
        map_name="merge",
        minutes=0.3,
        speed=4.0,
    )
    result = run_demo(config, log=None)
    out = config.out_dir
    assert json.loads((out / "demo.json").read_text())["frames_sent"] == result["frames_sent"]
    assert result["predictions_received"] > result["frames_sent"] // 2
    lat = result["latency_ms"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    log = result["evaluation"]["logs"][0]
    assert log["complete"] and log["agent_frames"]["evaluated"] > 0
    shares = sum(v["share"] for v in log["by_source"].values())
    assert abs(shares - 1.0) < 1e-9
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run(
        [str(rerun), "rrd", "verify", str(out / "demo.rrd")], capture_output=True
    )
    assert verify.returncode == 0, verify.stderr
    text = format_demo(result)
    assert "end-to-end latency" in text and "ADE of what was published" in text
