"""`hybrid-predict latency`: end-to-end latency of the service against a bare
Zenoh echo, in one run on loopback (service.bench.latency)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from replay.routes.ways import ROUTE_MODES
from service.cli import HelpFormatter
from service.errors import UserError
from service.policy import Policy

DESCRIPTION = """\
Run a replay, the service (in a process of its own) and a probe on loopback
and print the end-to-end latency, obs send -> prediction received, p50 / p90 /
p99 / max, against a bare Zenoh echo of the same payloads measured in the same
run (a second process that puts every sample it receives straight back); the
ratios; the service's stages (queue, tracks, detector, LSTM, policy, planner,
receive -> publish) and the transport either way; agents per source; frames
sent, received, predicted, skipped and rejected; and the age of the newest
prediction (newest frame sent - predicted frame, at receipt).

The scene has exactly --agents agents in every frame on the roundabout's routes
(chains of generated tracks; vehicles of different chains may overlap).
--planner-agents K keeps K of them on the planner through the switching
policy (their detector statistic is forced above the threshold); agents whose
detector really fires join them. A --lead-in of paced frames warms up the
service and is not measured. --speed 0 sends the frames as fast as possible
(nothing dropped; the service predicts the newest, counts the others as
skipped) and runs the echo afterwards at 10 Hz.

Writes OUT/latency_<N>agents_speed<X>.json (everything, with the samples) and
a .png histogram beside it. Targets (a benchmark, not a test): p50 <= 4x and
p99 <= 5x the echo, p99 <= 10 ms, age < 2 frames, no observation lost.

examples:
  hybrid-predict latency --agents 50 --seconds 20 --planner-agents 5
  hybrid-predict latency --agents 50 --speed 0 --seconds 20 --out runs/latency
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "latency",
        help="end-to-end latency of the service against a bare Zenoh echo",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    p.add_argument("--agents", type=int, default=50, help="agents in every frame")
    p.add_argument(
        "--speed", type=float, default=1.0, help="replay speed (x 10 Hz); 0: as fast as possible"
    )
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds of the scene")
    p.add_argument("--planner-agents", type=int, default=5, help="agents held on the planner")
    p.add_argument("--out", type=Path, default=Path("runs/latency"), help="output folder")
    p.add_argument("--models", type=Path, default=Path("runs/service-models"), help="models folder")
    p.add_argument("--work", type=Path, default=Path("runs"), help="generated data for training")
    p.add_argument(
        "--policy", choices=[p.value for p in Policy], default="hybrid", help="switching"
    )
    p.add_argument(
        "--lead-in", type=float, default=3.0, metavar="SECONDS", help="warm-up, unmeasured"
    )
    p.add_argument("--seed", type=int, default=0, help="scene seed (>= 0)")
    p.add_argument(
        "--route-modes",
        type=int,
        default=ROUTE_MODES,
        metavar="K",
        help="the service's ways per agent (serve --route-modes; 1: no modes)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON instead")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from service.bench.latency import run_latency
    from service.bench.latency_config import LatencyConfig
    from service.bench.latency_report import format_table

    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out}: not a folder")
    try:
        config = LatencyConfig(
            agents=args.agents,
            speed=args.speed,
            seconds=args.seconds,
            planner_agents=args.planner_agents,
            out=args.out,
            models_dir=args.models,
            work_dir=args.work,
            policy=args.policy,
            lead_in_s=args.lead_in,
            seed=args.seed,
            route_modes=args.route_modes,
        )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        result = run_latency(config)
    except (RuntimeError, ValueError, OSError) as exc:
        raise UserError(str(exc)) from None
    if args.json:
        from service.bench.latency_report import json_default

        print(json.dumps(result, indent=1, default=json_default))
    else:
        print(format_table(result))
    sys.stdout.flush()
    return 0
