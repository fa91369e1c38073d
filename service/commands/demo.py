"""`hybrid-predict demo`: the main job on the embedded default (service.offline.demo)."""

from __future__ import annotations

import argparse
from pathlib import Path

from service.cli import HelpFormatter
from service.errors import UserError
from service.policy import Policy

DESCRIPTION = """\
Run the whole system once on generated data, on this machine: make sure the
service's models exist (trained on generated scenarios on first use, two to
three minutes), generate a roundabout scenario, start `hybrid-predict serve` in
its own process on a loopback Zenoh endpoint, replay the scenario into it with
ground truth, stop it with SIGTERM, and evaluate its decision log against the
scenario. Prints the end-to-end latency (obs sent -> prediction received), the
switches to the planner, the switch delay and the ADE by source; writes
OUT/demo.rrd (open it with `rerun OUT/demo.rrd`), OUT/decisions.msgpack,
OUT/demo.json and the scenario under OUT/scene/.

examples:
  hybrid-predict demo
  hybrid-predict demo --out runs/demo --minutes 3 --speed 1
  hybrid-predict demo --policy e2e --out runs/demo-e2e
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo",
        help="generate, serve, replay, evaluate: the main job in one command",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder")
    p.add_argument("--models", type=Path, default=Path("runs/service-models"), help="models")
    p.add_argument("--work", type=Path, default=Path("runs"), help="generated training data")
    p.add_argument("--minutes", type=float, default=1.5, help="minutes of generated traffic")
    p.add_argument("--seed", type=int, default=7, help="scenario seed")
    p.add_argument("--speed", type=float, default=2.0, help="replay speed (x 10 Hz), > 0")
    p.add_argument("--policy", choices=[p.value for p in Policy], default="hybrid")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from service.offline.demo import DemoConfig, format_demo, run_demo

    if not args.speed > 0 or not args.minutes > 0:
        raise UserError("--speed and --minutes must be > 0")
    config = DemoConfig(
        out_dir=args.out,
        models_dir=args.models,
        work_dir=args.work,
        minutes=args.minutes,
        seed=args.seed,
        speed=args.speed,
        policy=args.policy,
    )
    try:
        result = run_demo(config)
    except (RuntimeError, ValueError) as exc:
        raise UserError(str(exc)) from None
    print(format_demo(result))
    return 0
