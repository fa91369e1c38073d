"""`hybrid-predict demo`: the main job on the embedded default, in one command.

1. make sure the service's models exist (trained on generated data on first use);
2. generate a roundabout scenario (a seed the models were not trained on) as an
   INTERACTION track file with its map;
3. replay it as two streams -- as recorded (the training distribution) and with
   sensor noise on every published position (a shifted stream, N(0.5 m, 0.1 m)
   per coordinate) -- each three times, once per policy (hybrid, e2e only,
   plan only), into `hybrid-predict serve` in its own process on a loopback
   Zenoh endpoint, with ground truth, stopping it with SIGTERM after each; with
   `rerun` every run writes a Rerun recording (the same load on each policy);
4. score each stream's three decision logs over the agent-frames all three
   evaluated, against the issue's targets, and print it with the hybrid runs'
   end-to-end latency.

Steps 2 to 4 are `hybrid-predict shift --streams in_distribution noise`
(service.offline.shift.run_shift, which writes OUT/shift.json). The streams
are not replayed side by side: a plan-only service serving two scenes falls
behind with its plans (shift's module docstring).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, TextIO

from service.console import Console
from service.offline.shift import NOISE_M, ShiftConfig, format_table, run_shift
from service.policy import Policy

STREAMS: Final = ("in_distribution", "noise")


@dataclass(frozen=True)
class DemoConfig:
    out_dir: Path = Path("runs/demo")
    models_dir: Path = Path("runs/service-models")
    work_dir: Path = Path("runs")
    minutes: float = 0.5
    seed: int = 7
    speed: float = 2.0
    noise: tuple[float, float] = NOISE_M
    bootstrap: int = 1000
    rerun: bool = False


def run_demo(config: DemoConfig, log: TextIO | None = sys.stderr) -> dict[str, Any]:
    shift = ShiftConfig(
        out_dir=config.out_dir,
        models_dir=config.models_dir,
        work_dir=config.work_dir,
        streams=STREAMS,
        minutes=config.minutes,
        speed=config.speed,
        seeds=(config.seed,),
        noise=config.noise,
        bootstrap=config.bootstrap,
        rerun=config.rerun,
    )
    return run_shift(shift, Console(log, "demo"))


def format_demo(result: dict[str, Any]) -> str:
    """Per stream what was replayed and the hybrid run's latency, then the table."""
    lines = []
    for row in result["rows"]:
        runs = result["runs"][row["runs"]]
        hybrid = runs[Policy.HYBRID.value]
        (stream,) = (s for s in hybrid["streams"] if s["scene"] in row["scenes"])
        lat = stream["latency_ms"]
        observed = stream["observed"]["position_m"]["mean"]
        log = next(r for r in row["report"]["rows"] if r["policy"] == Policy.HYBRID.value)
        by_source = ", ".join(
            f"{name} {v['ade_m']:.2f} m ({100 * v['share']:.0f}%)"
            for name, v in log["by_source"].items()
            if v.get("ade_m") is not None
        )
        lines += [
            f"{row['stream']} ({row['what']}): {stream['frames_sent']} frames replayed, "
            f"{stream['predictions_received']} hybrid predictions received; observed "
            f"positions {observed:.2f} m from the recorded ones on average",
            "  hybrid end-to-end latency (obs sent -> prediction received), ms: "
            + ", ".join(
                f"{k} {lat[k]:.1f}" for k in ("p50", "p90", "p99", "max") if lat[k] is not None
            ),
            f"  hybrid ADE by published source: {by_source}",
            *(f"  {policy}: {run['serve']}" for policy, run in runs.items()),
        ]
        if hybrid["recording"] is not None:
            lines.append(f"  recordings: rerun {hybrid['recording']} (and the other runs')")
    lines += ["", format_table(result), "", f"total {result['seconds']} s"]
    return "\n".join(lines)
