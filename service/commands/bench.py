"""`hybrid-predict bench`: the project's own benchmarks, one subcommand each.

bench synth        simulated time / wall time of the scenario generator on one core
bench predictors   batched vs per-agent LSTM, parametrised vs rebuilt cvxpy problem,
                   stacked planner solves, IRL fit time
bench lstm         the social LSTM's inference engines (torch, TorchScript, torch.compile,
                   ONNX Runtime) on the service's batches
bench pipeline     the service's per-frame stages in one process, back to back and
                   paused between frames
bench io           reading an INTERACTION track file, logging frames to Rerun
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from replay.routes.ways import ROUTE_MODES, check_route_modes
from service.cli import HelpFormatter
from service.errors import UserError

DESCRIPTION = """\
Benchmarks that measure this project's components on this machine.

examples:
  hybrid-predict bench synth
  hybrid-predict bench predictors
  hybrid-predict bench lstm
  hybrid-predict bench pipeline
  hybrid-predict bench io
"""

IO_DESCRIPTION = """\
Time the two file paths of the project on this machine: reading an
INTERACTION vehicle file of --rows rows (written first to a temporary folder,
read --repeats times: best and median seconds, rows per second), and logging
--frames synthetic frames of --agents agents to a Rerun .rrd file (ms per
frame, batched score columns included).

example:
  hybrid-predict bench io --rows 1000000 --agents 50
"""

# service.bench.lstm.ENGINES, named here so that building the parser imports no torch
LSTM_ENGINES = ("torch", "torchscript", "compile", "onnx", "onnx-2")

LSTM_DESCRIPTION = """\
Compare the social LSTM's inference engines on this machine, in one run: eager
torch, TorchScript (torch.jit.trace), torch.compile (inductor; its first call
compiles for about a minute) and ONNX Runtime on one and on two threads
(onnx, onnx-2; the service's engine is onnx). The batches are those the
service builds from the latency benchmark's scene (--frames frames of each
--agents size, generated first: about 10 s per 50 agents), each predicted by
every engine in turn, the order rotated from frame to frame, --passes times.
torch runs on one thread, as the service does. Prints p50 / p90 of predict()
per engine, the ratio to eager torch, the largest difference from eager
torch's predictions (metres), each engine's setup time and the CPU model;
--json prints one JSON object. The weights are untrained (timing does not
depend on them); --members 5 times the stacked ensemble.

examples:
  hybrid-predict bench lstm
  hybrid-predict bench lstm --agents 50 --engine torch --engine onnx --members 5
"""

PIPELINE_DESCRIPTION = """\
Run the service's per-frame pipeline (tracks, detector, batched LSTM, policy;
the planner after each frame, untimed) in this process on the latency
benchmark's scene of --agents agents, one torch thread, no Zenoh: --frames
frames back to back, then the same frames with --pause-ms between them, as a
10 Hz stream leaves it. Prints each stage's p50 / p99 in both passes and the
ratio of the frame's time (paused / back to back): what cold caches cost.

example:
  hybrid-predict bench pipeline --agents 50 --frames 100 --pause-ms 100
"""

PREDICTORS_DESCRIPTION = """\
Measure the predictors in one run on this machine (one torch thread):
the social LSTM on a frame of --agents agents in one batched pass against one
call per agent (and the 5-member ensemble's one pass against member by
member); the planner's QP per agent with the parametrised (DPP) problem built
once against a problem rebuilt each call, and per agent in a stacked solve of
--stacked agents; the IRL fit on generated demonstrations. Prints figures and
ratios; --json prints them as one JSON object.

example:
  hybrid-predict bench predictors --agents 50 --stacked 20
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
    pred = sub.add_parser(
        "predictors",
        help="LSTM batching, cvxpy parametrisation and stacking, IRL fit time",
        description=PREDICTORS_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    pred.add_argument("--agents", type=int, default=50, help="agents in the LSTM frame")
    pred.add_argument("--stacked", type=int, default=20, help="agents per stacked QP solve")
    pred.add_argument("--repeats", type=int, default=30, help="timed repeats")
    pred.add_argument("--json", action="store_true", help="print one JSON object")
    pred.set_defaults(run=run_predictors)
    lstm = sub.add_parser(
        "lstm",
        help="the social LSTM's inference engines on the service's batches",
        description=LSTM_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    lstm.add_argument(
        "--agents", type=int, nargs="+", default=[50, 100], help="agents per frame, each size"
    )
    lstm.add_argument("--frames", type=int, default=100, help="frames per size")
    lstm.add_argument("--passes", type=int, default=3, help="times each frame is predicted")
    lstm.add_argument("--members", type=int, default=1, help="stacked members of the model")
    lstm.add_argument(
        "--engine",
        action="append",
        choices=LSTM_ENGINES,
        default=None,
        help="an engine to time (repeatable; default all; torch is always timed)",
    )
    lstm.add_argument("--json", action="store_true", help="print one JSON object")
    lstm.set_defaults(run=run_lstm)
    pipe = sub.add_parser(
        "pipeline",
        help="the service's per-frame stages, back to back and paused",
        description=PIPELINE_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    pipe.add_argument("--agents", type=int, default=50, help="agents in every frame")
    pipe.add_argument("--frames", type=int, default=100, help="measured frames per pass")
    pipe.add_argument("--pause-ms", type=float, default=100.0, help="pause between frames")
    pipe.add_argument("--planner-agents", type=int, default=5, help="agents held on the planner")
    pipe.add_argument(
        "--route-modes", type=int, default=ROUTE_MODES, metavar="K", help="serve --route-modes"
    )
    pipe.add_argument("--models", type=Path, default=None, help="models (default: the service's)")
    pipe.add_argument("--work", type=Path, default=Path("runs"), help="data to train them on")
    pipe.add_argument("--json", action="store_true", help="print one JSON object")
    pipe.set_defaults(run=run_pipeline)
    io = sub.add_parser(
        "io",
        help="track-file reading and Rerun logging speed",
        description=IO_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    io.add_argument("--rows", type=int, default=1_000_000, help="rows of the track file")
    io.add_argument("--repeats", type=int, default=3, help="timed reads")
    io.add_argument("--agents", type=int, default=50, help="agents per Rerun frame")
    io.add_argument("--frames", type=int, default=200, help="Rerun frames")
    io.set_defaults(run=run_io)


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
        raise UserError(f"unknown map {args.map!r}; maps: {', '.join(MAP_NAMES)}")
    try:
        config = ScenarioConfig(args.map, args.minutes, args.seed, density=args.density)
    except ValueError as exc:
        raise UserError(str(exc)) from None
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


def run_predictors(args: argparse.Namespace) -> int:
    import json

    from service.bench.lstm import bench_lstm
    from service.bench.planner import bench_planner

    if args.agents < 1 or args.stacked < 1 or args.repeats < 2:
        raise UserError("--agents and --stacked must be >= 1, --repeats >= 2")
    lstm = bench_lstm(agents=args.agents, repeats=args.repeats)
    plan = bench_planner(agents=args.stacked, repeats=max(args.repeats // 3, 3))
    if args.json:
        print(json.dumps({"lstm": lstm, "planner": plan}, indent=1))
        return 0
    n = lstm["agents"]
    print(f"bench predictors (one torch thread; {lstm['parameters']} LSTM parameters)")
    print(f"  LSTM batch of {n}: {lstm['batched_predict_ms_p50']:.2f} ms p50 "
          f"({lstm['batched_predict_ms_p90']:.2f} p90); {n} single calls "
          f"{lstm['single_calls_total_ms_p50']:.1f} ms; "
          f"batched {lstm['speedup_batched_vs_single']:.1f}x faster")  # fmt: skip
    print(f"  batch building from track arrays: {lstm['build_batch_ms_p50']:.2f} ms, "
          f"with arc-length hints {lstm['build_batch_hinted_ms_p50']:.2f} ms")  # fmt: skip
    for key, value in lstm.items():
        if key.startswith("ensemble") and key.endswith("ms_p50"):
            print(f"  {key}: {value:.2f}")
    print(f"  planner, one agent: parametrised {1e3 * plan['per_agent_parametrised_s']:.2f} ms, "
          f"rebuilt {1e3 * plan['per_agent_rebuilt_s']:.2f} ms; "
          f"parametrised {plan['rebuild_speedup']:.1f}x faster")  # fmt: skip
    print(f"  planner, stacked solve of {args.stacked}: "
          f"{1e3 * plan['per_agent_stacked_s']:.2f} ms per agent (OSQP), "
          f"{1e3 * plan['per_agent_stacked_clarabel_s']:.2f} ms (Clarabel)")  # fmt: skip
    print(f"  IRL fit: {plan['irl_fit_s']:.2f} s, max relative theta error "
          f"{plan['irl_max_rel_error']:.3f}")  # fmt: skip
    return 0


def run_lstm(args: argparse.Namespace) -> int:
    import json

    from service.bench.lstm import bench_engines

    if min(args.agents) < 1 or args.frames < 1 or args.passes < 1 or args.members < 1:
        raise UserError("--agents, --frames, --passes and --members must be >= 1")
    result = bench_engines(
        args.agents, args.frames, args.passes, args.members, args.engine or LSTM_ENGINES
    )
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    members = f"{args.members} member{'s' if args.members > 1 else ''}"
    print(f"bench lstm: {result['cpu']}, torch {result['torch_version']} on "
          f"{result['torch_threads']} thread, onnxruntime {result['onnxruntime_version']}, "
          f"{members}, {args.passes} passes, engines alternating")  # fmt: skip
    setup = ", ".join(f"{name} {s:.2f} s" for name, s in result["setup_s"].items())
    print(f"  setup (build + first predict): {setup}")
    for n, size in result["agents"].items():
        print(f"  {n} agents: {size['frames']} frames, on average {size['targets_mean']:.1f} "
              f"targets, {size['motion_rows_mean']:.1f} motion rows, "
              f"{size['neighbour_slots_mean']:.1f} neighbour slots")  # fmt: skip
        print(f"    {'engine':<12}{'p50 ms':>9}{'p90 ms':>9}{'p50/torch':>11}{'max |diff| m':>14}")
        for name, e in size["engines"].items():
            print(f"    {name:<12}{e['p50_ms']:9.3f}{e['p90_ms']:9.3f}"
                  f"{e['p50_over_torch']:11.2f}{e['max_abs_diff_m']:14.1e}")  # fmt: skip
    return 0


def run_pipeline(args: argparse.Namespace) -> int:
    import json

    import torch

    from service.bench.pipeline import bench_pipeline
    from service.models import DEFAULT_MODELS_DIR
    from service.offline.first_use import ensure_models

    if args.agents < 1 or args.frames < 1 or not args.pause_ms >= 0:
        raise UserError("--agents and --frames must be >= 1, --pause-ms >= 0")
    if not 0 <= args.planner_agents <= args.agents:
        raise UserError("--planner-agents must be in [0, --agents]")
    try:
        check_route_modes(args.route_modes)
    except ValueError as exc:
        raise UserError(f"--route-modes: {exc}") from None
    torch.set_num_threads(1)
    models_dir = args.models or DEFAULT_MODELS_DIR
    ensure_models(models_dir, args.work)  # trained on first use, as `serve` does
    result = bench_pipeline(
        models_dir,
        args.agents,
        args.frames,
        args.pause_ms / 1e3,
        args.planner_agents,
        route_modes=args.route_modes,
    )
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    hot, cold = result["back_to_back_ms"], result["paused_ms"]
    print(f"bench pipeline: {args.agents} agents, {args.frames} frames per pass, "
          f"{args.planner_agents} on the planner, {args.route_modes} ways per agent, "
          "one torch thread")  # fmt: skip
    print(f"  {'ms':<12}{'back to back':>16}{f'paused {args.pause_ms:g} ms':>22}")
    print(f"  {'':<12}{'p50':>8}{'p99':>8}{'p50':>11}{'p99':>11}")
    for name in hot:
        print(f"  {name:<12}{hot[name]['p50']:8.2f}{hot[name]['p99']:8.2f}"
              f"{cold[name]['p50']:11.2f}{cold[name]['p99']:11.2f}")  # fmt: skip
    r = result["paused_over_back_to_back"]
    print(f"  a frame paused / back to back: p50 {r['p50']:.2f}x, p99 {r['p99']:.2f}x")
    return 0


def run_io(args: argparse.Namespace) -> int:
    from service.bench.interaction import bench_read_interaction
    from service.bench.rerun import bench_rerun

    if args.rows < 1 or args.repeats < 1 or args.agents < 1 or args.frames < 1:
        raise UserError("--rows, --repeats, --agents and --frames must be >= 1")
    read = bench_read_interaction(args.rows, args.repeats)
    print(f"bench io: INTERACTION file of {args.rows} rows ({read['file_mb']:.1f} MB): "
          f"read best {read['read_best_s']:.2f} s, median {read['read_median_s']:.2f} s "
          f"({args.rows / read['read_best_s'] / 1e6:.2f} M rows/s); written in "
          f"{read['write_s']:.2f} s")  # fmt: skip
    rerun_ms = bench_rerun(args.agents, args.frames)
    print(f"  Rerun: {rerun_ms:.2f} ms per frame of {args.agents} agents ({args.frames} frames)")
    return 0
