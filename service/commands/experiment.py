"""`hybrid-predict experiment`: the paper's experiments I-III."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DESCRIPTION = """\
Reproduce one of the paper's experiments: build its train / validation / test
split (I: new roundabout exits, II: new maps, III: noisy histories), train the
social LSTM and fit the planner's cost by IRL on the training split (or reuse
the models cached for exactly that split), evaluate every method and write
OUT/results.json and the table.

Generated data (the default) is made on first use under WORK/data/<preset>.
Real INTERACTION recordings can be given instead with --train and --test.

examples:
  hybrid-predict experiment --exp 1 --quick --out runs/exp1
  hybrid-predict experiment --exp 2 --train roundabout/*.csv --test merging/*.csv
"""


def register(sub: argparse._SubParsersAction) -> None:
    from service.cli import HelpFormatter

    p = sub.add_parser(
        "experiment",
        help="reproduce the paper's experiments I-III",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    p.add_argument("--exp", type=int, choices=(1, 2, 3), required=True, help="which experiment")
    p.add_argument("--quick", action="store_true", help="small data and short training")
    p.add_argument("--out", type=Path, default=None, help="results folder (default runs/expN)")
    p.add_argument("--work", type=Path, default=Path("runs"), help="data and model cache")
    p.add_argument("--seed", type=int, default=0, help="seed of training and subsampling")
    p.add_argument("--train-exit", default=None, help="experiment I: the training exit")
    p.add_argument("--train", nargs="+", type=Path, default=(), help="real training files")
    p.add_argument("--test", nargs="+", type=Path, default=(), help="real test files")
    p.add_argument("--json", action="store_true", help="print results.json instead of the table")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from service.errors import UserError
    from service.offline.experiment import ExperimentConfig, format_table, run_experiment

    for path in (*args.train, *args.test):
        if not path.is_file():
            raise UserError(f"no such track file: {path}")
    try:
        config = ExperimentConfig(
            experiment=args.exp,
            quick=args.quick,
            out_dir=args.out or Path(f"runs/exp{args.exp}"),
            work_dir=args.work,
            seed=args.seed,
            train_exit=args.train_exit,
            train_files=tuple(args.train),
            test_files=tuple(args.test),
        )
        results = run_experiment(config)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        print(format_table(results))
        print(f"wrote {config.out_dir / 'results.json'}", file=sys.stderr)
    return 0
