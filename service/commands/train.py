"""`hybrid-predict train {lstm,ensemble,irl}`: fit a model on track files."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from replay.sources import TrackSource
    from service.console import Console
    from service.offline.training import TrainingRecipe

DESCRIPTION = """\
Train one model on INTERACTION track files (generated or real). The tracks are
cut into 40-frame samples; one track in five is held out for validation. With
no --data, the generated 'experiments' dataset (all maps; 'quick' with
--quick) is used, made under WORK/data on first use.

  lstm      the social LSTM (negative log-likelihood, early stopping on validation ADE)
  ensemble  --members social LSTMs with different seeds and data order
  irl       the planner's cost weights by maximum-entropy IRL

The training recipe is service.offline.training's QUICK with --quick, else FULL
(its data and LSTM schedule); every sample of the data is used, and irl fits on
at most 5000 of them (FULL's cap, with or without --quick).

A model file holds weights only (loaded with weights_only=True) plus JSON metadata.

example:
  hybrid-predict train {kind} --data data/roundabout/vehicle_tracks_000.csv --out {out}
"""

DEFAULT_OUT = {
    "lstm": Path("runs/models/default/lstm.pt"),
    "ensemble": Path("runs/models/default/ensemble.pt"),
    "irl": Path("runs/models/default/planner_weights.json"),
}


def register(sub: argparse._SubParsersAction) -> None:
    from service.cli import HelpFormatter

    p = sub.add_parser("train", help="train the LSTM, the ensemble or the planner's cost")
    kinds = p.add_subparsers(dest="kind", required=True, metavar="MODEL")
    for kind, summary in (
        ("lstm", "train the social LSTM"),
        ("ensemble", "train an ensemble of social LSTMs"),
        ("irl", "fit the planner's cost weights by max-ent IRL"),
    ):
        k = kinds.add_parser(
            kind,
            help=summary,
            description=DESCRIPTION.format(kind=kind, out=DEFAULT_OUT[kind], preset="experiments"),
            formatter_class=HelpFormatter,
        )
        k.add_argument("--data", nargs="+", type=Path, default=(), help="track files")
        k.add_argument("--out", type=Path, default=DEFAULT_OUT[kind], help="model file")
        k.add_argument("--work", type=Path, default=Path("runs"), help="generated data cache")
        k.add_argument("--seed", type=int, default=0, help="seed")
        k.add_argument("--quick", action="store_true", help="the small dataset, short schedule")
        if kind == "ensemble":
            k.add_argument("--members", type=int, default=5, help="ensemble size (>= 2)")
        k.set_defaults(run=run, command=f"train {kind}")


def _sources(
    args: argparse.Namespace, recipe: TrainingRecipe, console: Console
) -> list[TrackSource]:
    from replay.sources import load_source
    from service.errors import UserError
    from service.offline.training import generated

    if not args.data:
        return [s for runs in generated(args.work, recipe.preset, console).values() for s in runs]
    for path in args.data:
        if not path.is_file():
            raise UserError(f"no such track file: {path}")
    return [load_source(p) for p in args.data]


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from replay.samples import SampleConfig
    from replay.splits import split_train_val, subsample
    from service.console import Console
    from service.errors import UserError
    from service.offline.training import FULL, QUICK

    if args.kind == "ensemble" and args.members < 2:
        raise UserError(f"--members must be >= 2, got {args.members}")
    console = Console(sys.stderr)
    recipe = replace(QUICK if args.quick else FULL, seed=args.seed)
    try:
        # every sample: this command applies none of the recipe's caps
        train, val = split_train_val(_sources(args, recipe, console), SampleConfig())
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if not train or not val:
        raise UserError(f"too little data: {len(train)} training, {len(val)} validation samples")
    console.say(f"{len(train)} training, {len(val)} validation samples")
    if args.kind == "irl":
        from service.offline.training import fit_planner_cost

        # FULL's demonstration cap with or without --quick, drawn with the seed
        # itself: what this command has always fitted on
        result = fit_planner_cost(subsample(train, FULL.irl_samples, args.seed), console)
        result.save(args.out)
        print(f"theta {result.theta.tolist()}; log-likelihood {result.training_log_likelihood:.2f}")
    else:
        from predictors.lstm.ensemble import train_ensemble
        from predictors.lstm.model_io import save_trained
        from service.offline.training import train_social_lstm

        if args.kind == "lstm":
            model, metrics = train_social_lstm(train, val, recipe, console)
            save_trained(args.out, model, metrics)
            print(
                f"validation ADE {metrics.best_val_ade_m:.3f} m, FDE {metrics.best_val_fde_m:.3f} m"
            )
        else:
            model, runs = train_ensemble(
                train,
                val,
                seed=recipe.seed,
                members=args.members,
                train_config=recipe.schedule,
                progress=console.training(),
            )
            save_trained(args.out, model, runs)
            ades = ", ".join(f"{r.best_val_ade_m:.3f}" for r in runs)
            print(f"validation ADE per member: {ades} m")
    console.say(f"wrote {args.out}")
    return 0
