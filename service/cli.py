"""`hybrid-predict`: one console script, one subcommand module each.

Each module in COMMAND_MODULES exposes `register(subparsers)`, which adds its
parser(s) and sets `run=callable(args) -> int` as a default. Heavy imports
happen inside the run functions so that `--help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from service.errors import UserError

COMMAND_MODULES = (
    "service.commands.synth",
    "service.commands.data",
    "service.commands.map",
    "service.commands.bench",
    "service.commands.train",
    "service.commands.experiment",
    "service.commands.serve",
    "service.commands.demo",
    "service.commands.shift",
    "service.commands.replay",
    "service.commands.latency",
    "service.commands.evaluate",
    "service.commands.router",
    "service.commands.routes",
)


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the examples in descriptions as written and shows defaults."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hybrid-predict",
        description="Streaming motion prediction with a learned predictor, a failure "
        "detector and a planning fallback.",
        formatter_class=HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()  # imports every command's module: Ctrl-C may come here
    except KeyboardInterrupt:
        return 130
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except UserError as exc:
        print(f"hybrid-predict {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
