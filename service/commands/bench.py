"""`hybrid-predict bench`: the project's own benchmarks, one subcommand each.

bench synth   simulated time / wall time of the scenario generator on one core
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager

from service.cli import CliError, HelpFormatter

DESCRIPTION = """\
Benchmarks that measure this project's components on this machine.

example:
  hybrid-predict bench synth
"""

SYNTH_DESCRIPTION = """\
Run the scenario generator on a busy roundabout (no files written) pinned to one
CPU core and print simulated time / wall time: how many times faster than real
time a recording is generated. The simulated time includes the warm-up and the
drain at the end; the wall time includes building the map's route tables.

example:
  hybrid-predict bench synth --minutes 10 --density 1.5
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser(
        "bench", help="benchmarks", description=DESCRIPTION, formatter_class=HelpFormatter
    )
    sub = bench.add_subparsers(dest="bench_command", required=True, metavar="BENCHMARK")
    synth = sub.add_parser(
        "synth",
        help="scenario generator speed, simulated / wall time",
        description=SYNTH_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    synth.add_argument("--map", default="roundabout", help="built-in map")
    synth.add_argument("--minutes", type=float, default=10.0, help="minutes of arrivals")
    synth.add_argument("--density", type=float, default=1.5, help="traffic, relative to default")
    synth.add_argument("--seed", type=int, default=0, help="random seed")
    synth.set_defaults(run=run_synth)


@contextmanager
def _one_core() -> Iterator[str]:
    """Restrict this process to one CPU where the OS allows it, for the duration;
    yields what was done."""
    if not hasattr(os, "sched_setaffinity"):
        yield "not pinned (no sched_setaffinity here)"
        return
    before = os.sched_getaffinity(0)
    cpu = min(before)
    os.sched_setaffinity(0, {cpu})
    try:
        yield f"pinned to CPU {cpu}"
    finally:
        os.sched_setaffinity(0, before)


def run_synth(args: argparse.Namespace) -> int:
    from replay.synth.maps_builtin import MAP_NAMES
    from replay.synth.scenario import ScenarioConfig
    from replay.synth.simulate import Simulator

    if args.map not in MAP_NAMES:
        raise CliError(f"unknown map {args.map!r}; maps: {', '.join(MAP_NAMES)}")
    try:
        config = ScenarioConfig(args.map, args.minutes, args.seed, density=args.density)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    with _one_core() as pinned:
        start = time.perf_counter()
        simulator = Simulator(config)
        built = time.perf_counter()
        result = simulator.run()
        wall = time.perf_counter() - start
    rows = sum(len(t) for t in result.recording.tracks)
    frames = max(t.last_frame for t in result.recording.tracks)
    print(f"bench synth: {args.map}, density {args.density:g}, {args.minutes:g} min of arrivals, "
          f"seed {args.seed}, {pinned}")  # fmt: skip
    print(f"  vehicles {result.arrivals}, rows written {rows}, "
          f"mean vehicles present {rows / frames:.1f}")  # fmt: skip
    print(f"  simulated {result.simulated_s:.1f} s, wall {wall:.2f} s "
          f"(route tables {built - start:.2f} s)")  # fmt: skip
    print(f"  simulated / wall = {result.simulated_s / wall:.1f}x real time")
    return 0
