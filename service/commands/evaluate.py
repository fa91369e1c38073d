"""`hybrid-predict evaluate`: decision logs of the service joined with the
recordings that were replayed to it (service.offline.evaluate)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli import HelpFormatter
from service.errors import UserError

DESCRIPTION = """\
Join decision logs (serve --decision-log LOG) with the track files that were
replayed to the service and report, per log: ADE / FDE of what was published,
overall and by source (e2e, plan, cv); the share of agent-frames on each
source; the e2e ADE and how many e2e predictions were bad; the switch delay
distribution (frames and ms from an agent's first bad e2e prediction to its
switch to the planner), missed episodes and false switches. Give the logs of a
hybrid, an e2e-only and a plan-only run of the same file for one table.

Like with like: runs skip different frames under load, so every row is over
the agent-frames that ALL the given logs scored (same track file, frame and
agent), "scored" in the table; "own" is what the log scored alone. Switches,
delays, missed episodes and false switches are over each log's own frames.
Each row's mean ADE difference to the baseline (the first log, or --baseline)
over those agent-frames comes with a 95 % bootstrap interval that resamples
whole agents (--bootstrap resamples, --seed: reproducible); with a hybrid and
an e2e or plan log, also the ratio ADE hybrid / min(ADE e2e, ADE plan).

Ids and frames are matched as `hybrid-predict replay FILE` publishes them
(scene = the file's stem; a single FILE and a single-scene log are paired
whatever the names; --loop passes map back to the recording). Only
agent-frames whose 30 future positions are all recorded are scored; the others
are counted as excluded.

Definitions (service/offline/evaluate.py, one log; service/offline/comparison.py, the rows):
  bad           e2e ADE > --bad-ade-m, by default the models' switch threshold
                in the log header (training mean + 2 std)
  episode       opens at an agent's first bad e2e prediction while it is
                published from e2e (frame f0); later bad ones extend it
  delay         switch frame - f0 (>= 1 frame; x 100 ms), if the switch comes
                within 30 frames of the episode's last bad prediction; else the
                episode is missed (open: the log ended first)
  false switch  a switch to the planner with none of the agent's judged e2e
                predictions of the 30 frames before it bad

A LOG.part (the service did not close it) is evaluated up to its last whole
record, with a warning. --json prints the whole report (rows, common,
comparison; each log's own report under logs); --out DIR also writes
DIR/evaluation.json.

examples:
  hybrid-predict evaluate --decisions hybrid.msgpack --tracks data/merge/vehicle_tracks_000.csv
  hybrid-predict evaluate --decisions hybrid.log e2e.log plan.log \\
      --tracks data/merge/vehicle_tracks_000.csv --out runs/eval
  hybrid-predict evaluate --decisions hybrid.log e2e.log --baseline e2e.log \\
      --tracks data/merge/vehicle_tracks_000.csv --bootstrap 5000 --seed 1
  hybrid-predict evaluate --decisions run.log --tracks a.csv b.csv --bad-ade-m 2.0 --json
  hybrid-predict evaluate --decisions run.log --scene ep0-000 \\
      --tracks vehicle_tracks_000.csv pedestrian_tracks_000.csv
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="ADE/FDE, source shares, switch delays and false switches of decision logs",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "--decisions",
        nargs="+",
        type=Path,
        required=True,
        metavar="LOG",
        help="decision logs (serve --decision-log), one table row each",
    )
    parser.add_argument(
        "--tracks",
        nargs="+",
        type=Path,
        required=True,
        metavar="FILE",
        help="the INTERACTION track files that were replayed",
    )
    parser.add_argument(
        "--scene",
        metavar="NAME",
        help="the --tracks files were replayed as one scene of this name (replay FILE... "
        "--scene NAME: one recording's vehicle and pedestrian files)",
    )
    parser.add_argument(
        "--bad-ade-m",
        type=float,
        default=None,
        metavar="M",
        help="an e2e prediction is bad above this ADE in m (None: each log header's threshold)",
    )
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        metavar="LOG",
        help="the row the ADE differences are to (one of --decisions; default the first)",
    )
    parser.add_argument(
        "--bootstrap",
        type=int,
        default=None,
        metavar="N",
        help="resamples of agents for the 95%% intervals (default 1000; 0: none)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the bootstrap resamples (default 0)"
    )
    parser.add_argument(
        "--stream",
        type=int,
        default=1,
        metavar="N",
        help="where a recording was replayed more than once into the serve run: which of "
        "its streams to evaluate (default 1, the first)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="write DIR/evaluation.json"
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.bad_ade_m is not None and not 0 < args.bad_ade_m < float("inf"):
        raise UserError(f"--bad-ade-m must be > 0, got {args.bad_ade_m:g}")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out}: exists and is not a folder")
    for path in args.tracks:
        if not path.is_file():
            raise UserError(f"--tracks {path}: no such file")
    twice = sorted({str(p) for p in args.decisions if args.decisions.count(p) > 1})
    if twice:
        raise UserError(f"--decisions: the same log given twice: {', '.join(twice)}")

    if args.bootstrap is not None and args.bootstrap < 0:
        raise UserError(f"--bootstrap must be >= 0, got {args.bootstrap}")

    from replay.files import atomic_write_text
    from service.commands.replay import file_scene_names
    from service.offline.comparison import evaluate, format_table
    from service.offline.evaluate import DEFAULT_BOOTSTRAP, EvaluationError, load_track_scene

    try:
        if args.scene is not None:
            tracks = [load_track_scene(list(args.tracks), args.scene)]
        else:
            names = file_scene_names(list(args.tracks))
            tracks = [load_track_scene(p, n) for p, n in zip(args.tracks, names)]
        report = evaluate(
            args.decisions,
            tracks,
            args.bad_ade_m,
            baseline=args.baseline,
            bootstrap=DEFAULT_BOOTSTRAP if args.bootstrap is None else args.bootstrap,
            seed=args.seed,
            stream=args.stream,
        )
    except EvaluationError as exc:
        raise UserError(str(exc)) from None
    warnings = [w for log in report["logs"] for w in log["warnings"]] + report["warnings"]
    for warning in warnings:
        print(f"hybrid-predict evaluate: warning: {warning}", file=sys.stderr)
    text = json.dumps(report, indent=1)
    if args.out is not None:
        target = args.out / "evaluation.json"
        try:
            atomic_write_text(target, text + "\n")
        except OSError as exc:
            raise UserError(f"--out {args.out}: cannot write {target.name} ({exc})") from None
        print(f"wrote {target}", file=sys.stderr)
    print(text if args.json else format_table(report))
    return 0
