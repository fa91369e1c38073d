"""`hybrid-predict shift`: the live hybrid against e2e-only and plan-only runs
of the same streams, under shift (service.offline.shift)."""

from __future__ import annotations

import argparse
from pathlib import Path

from service.cli import HelpFormatter
from service.errors import UserError

STREAM_NAMES = (  # service.offline.shift.STREAMS, named here to import nothing heavy
    "in_distribution",
    "new_map_merge",
    "new_map_intersection",
    "noise",
    "held_out_exits",
)

DESCRIPTION = """\
Replay each stream three times through `hybrid-predict serve` (its own process,
loopback Zenoh, ground truth): with the hybrid policy, e2e only and plan only;
score the three decision logs with `evaluate` over the agent-frames all three
evaluated, and print one table against the targets: on a shifted stream hybrid
ADE <= 0.9 x min(e2e, plan), in distribution <= 1.03 x e2e, switch delay p50
<= 0.5 s at <= 10 % false switches. Writes OUT/shift.json (every row, run and
report) and OUT/STREAM/POLICY/decisions.msgpack (--side-by-side: the streams of
the same models replayed together, as scenes of one serve run per policy;
quicker, but a plan-only service with two scenes falls behind with its plans;
--in-process: no serve, no Zenoh, no clock: the frames through the service's
pipeline in this process, each plan in before the next frame, the same
decision logs; deterministic, for comparing two versions of the code; with
several --seed values each stream's scenarios are scenes of one run per policy,
scored together: more agents, a tighter interval).

Streams (each generated scenario: SEED, MINUTES of arrivals):
  in_distribution       the roundabout, served by --models
  new_map_merge         the merge, by models trained on the roundabout only
  new_map_intersection  the intersection, by the same
  noise                 the roundabout with --noise on every published position
  held_out_exits        the roundabout, by models trained on the targets leaving
                        by --train-exit only (experiment I: 3 of 4 exits unseen)
  recording             --recording FILE (--map MAP.osm), served by --models
The roundabout-only models are trained on first use on the quick data's
roundabout runs (about five minutes each on two cores) and kept under WORK
(--new-map-models, --exit-models to put them elsewhere). No real recording ships
with the project: held_out_exits stands in for one the models never saw.

examples:
  hybrid-predict shift
  hybrid-predict shift --minutes 1 --speed 4 --out runs/shift
  hybrid-predict shift --streams in_distribution noise --minutes 0.5
  hybrid-predict shift --in-process --seed 7 8 9 10 11 12 --out runs/shift-seeds
  hybrid-predict shift --recording DR_USA_Roundabout_FT/vehicle_tracks_000.csv \\
      --map DR_USA_Roundabout_FT.osm --streams in_distribution recording
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "shift",
        help="live hybrid vs e2e-only and plan-only under shift: new maps, noise, new exits",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("runs/shift"), help="output folder")
    p.add_argument("--models", type=Path, default=Path("runs/service-models"), help="models")
    p.add_argument("--work", type=Path, default=Path("runs"), help="training data and models")
    p.add_argument("--new-map-models", type=Path, default=None, help="roundabout-only models")
    p.add_argument("--exit-models", type=Path, default=None, help="one-exit roundabout models")
    p.add_argument(
        "--streams",
        nargs="+",
        default=list(STREAM_NAMES),
        choices=[*STREAM_NAMES, "recording"],
        metavar="STREAM",
        help=f"streams to run, of {', '.join(STREAM_NAMES)}, recording",
    )
    p.add_argument("--minutes", type=float, default=1.0, help="minutes of generated arrivals")
    p.add_argument("--speed", type=float, default=2.0, help="replay speed (x 10 Hz), > 0")
    p.add_argument(
        "--seed",
        type=int,
        nargs="+",
        default=[7],
        help="scenario seeds (not a training run's); several: scenes of one run per policy, "
        "scored together (with --in-process)",
    )
    p.add_argument("--noise", default="0.5,0.1", metavar="MEAN,STD", help="noise stream, m")
    p.add_argument("--train-exit", default="east", help="held_out_exits: the one training exit")
    p.add_argument("--recording", type=Path, default=None, help="a track file never trained on")
    p.add_argument("--map", type=Path, default=None, help="--recording's lanelet2 map")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples (0: none)")
    p.add_argument(
        "--side-by-side",
        action="store_true",
        help="replay the streams of the same models in one serve run per policy: faster, "
        "but the plan-only service falls behind with two scenes (a quick look, biased "
        "for the hybrid)",
    )
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the service's pipeline in this process, frame after frame (no serve, "
        "no timing: deterministic)",
    )
    p.add_argument(
        "--cv-baseline",
        action="store_true",
        help="a fourth run per stream, the Kalman filter alone (serve --policy cv): what the "
        "hybrid's fallback blend owes to the filter",
    )
    p.add_argument(
        "--route-prior",
        type=Path,
        action="append",
        default=[],
        metavar="FILE",
        help="every run's serve --route-prior (`routes prior`): the route belief of the "
        "streams on that map starts from it",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from service.commands.replay import parse_noise
    from service.offline.shift import ShiftConfig, format_table, run_shift

    noise = parse_noise(args.noise)
    assert noise is not None
    if not args.speed > 0:
        raise UserError(f"--speed must be > 0, got {args.speed:g}")
    streams = list(args.streams)
    if args.recording is not None and "recording" not in streams:
        streams.append("recording")
    for path in (args.recording, args.map, *args.route_prior):
        if path is not None and not path.is_file():
            raise UserError(f"{path}: no such file")
    from replay.routes.prior import PriorFileError, RoutePrior

    for path in args.route_prior:  # checked before anything is trained or replayed
        try:
            RoutePrior.load(path)
        except PriorFileError as exc:
            raise UserError(f"--route-prior: {exc}") from None
    try:
        config = ShiftConfig(
            out_dir=args.out,
            models_dir=args.models,
            work_dir=args.work,
            new_map_models_dir=args.new_map_models,
            exit_models_dir=args.exit_models,
            streams=tuple(streams),
            minutes=args.minutes,
            speed=args.speed,
            seeds=tuple(args.seed),
            noise=noise,
            train_exit=args.train_exit,
            recording=args.recording,
            recording_map=args.map,
            bootstrap=args.bootstrap,
            side_by_side=args.side_by_side,
            in_process=args.in_process,
            cv_baseline=args.cv_baseline,
            route_priors=tuple(args.route_prior),
        )
        result = run_shift(config)
    except (RuntimeError, ValueError, OSError) as exc:  # bad files and options, serve failing
        raise UserError(str(exc)) from None
    print(format_table(result))
    return 0
