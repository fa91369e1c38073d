"""`hybrid-predict demo`: the main job on the embedded default (service.offline.demo)."""

from __future__ import annotations

import argparse
from pathlib import Path

from service.cli import HelpFormatter
from service.errors import UserError

DESCRIPTION = """\
Run the whole system once on generated data, on this machine: make sure the
service's models exist (trained on generated scenarios on first use, two to
five minutes), generate a roundabout scenario, and replay it as two streams --
as recorded (the training distribution) and with N(0.5 m, 0.1 m) noise on every
published position (a shifted stream) -- each three times, with the hybrid
policy, e2e only and plan only, into `hybrid-predict serve` in its own process
on a loopback Zenoh endpoint, with ground truth, stopped with SIGTERM after
each. Prints, per stream, hybrid, e2e-only and plan-only ADE over the same
agent-frames against the targets of `hybrid-predict shift`, the switch delay
and false switches, and the hybrid runs' end-to-end latency (obs sent ->
prediction received). This is `hybrid-predict shift --streams in_distribution
noise`; it writes what shift writes: OUT/shift.json, OUT/STREAM/POLICY/
decisions.msgpack, with --rerun each run's Rerun recording beside its log
(`rerun OUT/in_distribution/hybrid/serve.rrd`; on two cores the recording costs
enough that more frames are skipped, in every run alike), and the scenario under
OUT/scenes/.

examples:
  hybrid-predict demo
  hybrid-predict demo --out runs/demo --minutes 2 --speed 1
  hybrid-predict demo --rerun && rerun runs/demo/noise/hybrid/serve.rrd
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
    p.add_argument("--minutes", type=float, default=0.5, help="minutes of generated arrivals")
    p.add_argument("--seed", type=int, default=7, help="scenario seed (not a training run's)")
    p.add_argument("--speed", type=float, default=2.0, help="replay speed (x 10 Hz), > 0")
    p.add_argument(
        "--rerun",
        action="store_true",
        help="write a Rerun recording of every run (the same extra load on each policy)",
    )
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
        rerun=args.rerun,
    )
    try:
        result = run_demo(config)
    except (RuntimeError, ValueError, OSError) as exc:
        raise UserError(str(exc)) from None
    print(format_demo(result))
    return 0
