"""`hybrid-predict routes`: route candidates and the online route belief
(replay/routes/) measured on track files, and their cost per frame."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from service.cli import HelpFormatter
from service.commands.map import add_map_options, read_map_argument
from service.errors import UserError

MAP_NAMES = ("roundabout", "intersection", "merge")  # replay.synth.maps_builtin.MAP_NAMES

ROUTES_DESCRIPTION = """\
Honest routes: which of a map's routes an agent may be on (the candidates: its
Frenet projection within a lateral and a heading gate), a Bayesian belief over
them updated every frame (an HMM forward filter), and map matching of whole
tracks (replay/routes/).

examples:
  hybrid-predict routes evaluate --map data/roundabout/map.osm \
      --tracks data/roundabout/vehicle_tracks_000.csv
  hybrid-predict routes bench --agents 50 --frames 300
"""

EVALUATE_DESCRIPTION = """\
Replay each track file frame by frame (all its vehicles together) through the
route belief and compare its most probable routes with the truth: a generated
file's track -> route assignment (routes_SSS.csv beside it, when the map has
every route it names), else the map matching of each whole track (ambiguous or
unmatched tracks are not scored). Reported over the agent-frames with at least
1 s (10 frames) of history: top-1 and top-3 accuracy, the same by distance to
the branching point along the true route (where it parts from the last route
sharing its way from the start; bins <-30, -30..-20, -20..-10, -10..0, 0..10,
>10 m), agents seen from their route's entry on and those first seen more
than 10 m along it, routes no other shares its start with and routes that
never part, the share of agents with no candidate, per route, and how map
matching agrees with the assignment, and the belief's cost per frame. Ties
between routes that share their way are scored as a random tie-break would be,
in expectation.

By default the belief starts uniform over an agent's candidates; with
--prior-tracks it starts from the route frequencies counted on those other
files (add-one smoothed): a prior that can favour a route before its fork;
--prior FILE reads one saved by `routes prior` (it must be this map's).
MAP is a map file (replay/maps.py) or a built-in map name (roundabout,
intersection, merge). --json prints one JSON object.

examples:
  hybrid-predict routes evaluate --map data/roundabout/map.osm \
      --tracks data/roundabout/vehicle_tracks_000.csv
  hybrid-predict routes evaluate --map merge --tracks data/merge/vehicle_tracks_*.csv --json
  hybrid-predict routes evaluate --map data/roundabout/map.osm \
      --tracks data/roundabout/vehicle_tracks_000.csv \
      --prior-tracks data/roundabout/vehicle_tracks_001.csv data/roundabout/vehicle_tracks_002.csv
"""

PRIOR_DESCRIPTION = """\
Count the routes the vehicle tracks of recordings of one map took (each
track's true route as `routes evaluate` takes it: a generated file's
assignment, else the unambiguous map match of the whole track), add
--pseudo-count to every route of the map (none is ruled out) and write the
frequencies to OUT (JSON, replay/routes/prior.py) with the routes they were
counted for. `serve --route-prior OUT` starts the route belief of every scene
on that map from them, and `routes evaluate --prior OUT` measures what they
give. Count on recordings other than the ones you evaluate on.

examples:
  hybrid-predict routes prior --map data/roundabout/map.osm \
      --tracks data/roundabout/vehicle_tracks_001.csv data/roundabout/vehicle_tracks_002.csv \
      --out runs/roundabout_prior.json
"""

BENCH_DESCRIPTION = """\
Time one route-belief update per frame for a scene of AGENTS vehicles driving
random routes of a map (replay/routes/bench.py); prints p50 / p90 / max ms per
frame and the CPU model.

examples:
  hybrid-predict routes bench
  hybrid-predict routes bench --map intersection --agents 100 --frames 500
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    routes = subparsers.add_parser(
        "routes",
        help="route candidates, the online route belief and map matching, measured",
        description=ROUTES_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    sub = routes.add_subparsers(dest="routes_command", required=True, metavar="SUBCOMMAND")
    evaluate = sub.add_parser(
        "evaluate",
        help="top-1 / top-3 route accuracy of the belief on track files",
        description=EVALUATE_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    evaluate.add_argument("--map", required=True, metavar="MAP", help="map file or built-in name")
    evaluate.add_argument(
        "--tracks", nargs="+", type=Path, required=True, metavar="FILE", help="track files"
    )
    evaluate.add_argument(
        "--prior-tracks",
        nargs="+",
        type=Path,
        default=[],
        metavar="FILE",
        help="other track files: start the belief from their route frequencies (default uniform)",
    )
    evaluate.add_argument(
        "--prior", type=Path, default=None, metavar="FILE", help="a route prior (`routes prior`)"
    )
    evaluate.add_argument("--json", action="store_true", help="print one JSON object")
    add_map_options(evaluate)
    evaluate.set_defaults(run=run_evaluate)
    prior = sub.add_parser(
        "prior",
        help="count the routes tracks took: a route prior for serve --route-prior",
        description=PRIOR_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    prior.add_argument("--map", required=True, metavar="MAP", help="map file or built-in name")
    prior.add_argument(
        "--tracks", nargs="+", type=Path, required=True, metavar="FILE", help="track files"
    )
    prior.add_argument(
        "--pseudo-count", type=float, default=1.0, help="added to every route's count"
    )
    prior.add_argument("--out", type=Path, required=True, help="the prior file to write")
    add_map_options(prior)
    prior.set_defaults(run=run_prior)
    bench = sub.add_parser(
        "bench",
        help="cost per frame of the route belief",
        description=BENCH_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    bench.add_argument(
        "--map", default="roundabout", metavar="MAP", help="map file or built-in name"
    )
    bench.add_argument("--agents", type=int, default=50, help="agents in the scene")
    bench.add_argument("--frames", type=int, default=300, help="frames timed")
    bench.add_argument("--seed", type=int, default=0, help="random seed")
    add_map_options(bench)
    bench.set_defaults(run=run_bench)


def _load_map(args: argparse.Namespace) -> Any:
    """--map: a map file (read as every command reads one), or a built-in map's name."""
    spec = args.map
    path = Path(spec)
    if path.exists():
        return read_map_argument(path, args.origin, args.speed_limit)
    if spec in MAP_NAMES:
        from replay.synth.maps_builtin import build_map

        return build_map(spec)
    raise UserError(f"--map {spec}: no such file, and not a built-in map ({', '.join(MAP_NAMES)})")


def _share(value: float | None) -> str:
    return "   -  " if value is None else f"{100 * value:5.1f}%"


def _print_report(report: dict[str, Any]) -> None:
    print(f"route belief on {report['map']} ({report['routes']} routes), "
          f"{len(report['files'])} file(s), scored after {report['history_frames']} frames "
          f"of history")  # fmt: skip
    for f in report["files"]:
        m = f["matching"]
        print(f"  {f['file']}: truth {f['truth']}, {f['scored_tracks']} of "
              f"{f['vehicle_tracks']} vehicle tracks scored; matching {json.dumps(m)}")  # fmt: skip
    print(f"{'':22}{'frames':>8} {'top-1':>7} {'top-3':>7} {'no cand':>8} {'mean p':>7} "
          f"{'way-1':>7} {'in ways':>7}")  # fmt: skip

    def row(label: str, t: dict[str, Any]) -> None:
        shares = (t["top1"], t["top3"], t["no_candidate"], t["mean_best_probability"],
                  t["first_way"], t["in_ways"])  # fmt: skip
        print(f"  {label:20}{t['frames']:8d} " + " ".join(f"{_share(v):>7}" for v in shares))

    row("all", report["after_history"])
    for label, t in report["by_distance_to_branch_m"].items():
        row(f"branch {label} m", t)
    print("  of them seen from their route's entry on:")
    for label, t in report["by_distance_to_branch_m_seen_from_entry"].items():
        row(f"branch {label} m", t)
    row("seen from the entry", report["from_entry"])
    row("first seen mid-route", report["first_seen_mid_route"])
    row("unshared routes", report["unshared_routes"])
    row("identical routes", report["identical_routes"])
    print(f"no candidate: {_share(report['no_candidate_share'])} of "
          f"{report['vehicle_frames']} vehicle agent-frames; skipped "
          f"{json.dumps(report['skipped_frames'])}")  # fmt: skip
    print("way-1: the true route runs the published predictions' way; in ways: it or one of "
          "the modes (the service's ways per agent, replay.routes.ways)")  # fmt: skip
    if report["update_ms"]:
        t = report["update_ms"]
        print(f"belief update: p50 {t['p50']:.3f} ms, p90 {t['p90']:.3f} ms per frame "
              f"({t['mean_agents']} vehicles on average, at most {t['max_agents']})")  # fmt: skip


def _check_files(option: str, paths: list[Path]) -> None:
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise UserError(f"{option}: no such file: {', '.join(missing)}")


def run_evaluate(args: argparse.Namespace) -> int:
    road_map = _load_map(args)
    _check_files("--tracks", args.tracks)
    _check_files("--prior-tracks", args.prior_tracks)
    if args.prior is not None and args.prior_tracks:
        raise UserError("give --prior or --prior-tracks, not both")
    from replay.interaction.format import TrackFileError
    from replay.maps import MapFileError
    from replay.routes.evaluate import evaluate_files
    from replay.routes.prior import RoutePrior, count_route_prior

    try:
        prior = None
        if args.prior is not None:
            prior = RoutePrior.load(args.prior)
        elif args.prior_tracks:
            prior = count_route_prior(road_map, args.prior_tracks)
        report = evaluate_files(road_map, args.tracks, route_prior=prior)
    except (TrackFileError, MapFileError, ValueError, OSError) as exc:
        raise UserError(str(exc)) from None
    for f in report["files"]:
        if f["scored_tracks"] < 0.5 * f["vehicle_tracks"]:
            print(f"routes evaluate: warning: {f['file']}: only {f['scored_tracks']} of its "
                  f"{f['vehicle_tracks']} vehicle tracks follow a route of {report['map']}: "
                  "is it a recording of this map?", file=sys.stderr)  # fmt: skip
    if args.json:
        print(json.dumps(report))
    else:
        _print_report(report)
    return 0


def run_prior(args: argparse.Namespace) -> int:
    road_map = _load_map(args)
    _check_files("--tracks", args.tracks)
    if not args.pseudo_count > 0:
        raise UserError(f"--pseudo-count must be > 0 (no route ruled out), got {args.pseudo_count}")
    from replay.interaction.format import TrackFileError
    from replay.maps import MapFileError
    from replay.routes.prior import count_route_prior

    try:
        prior = count_route_prior(road_map, args.tracks, args.pseudo_count)
        prior.save(args.out)
    except (TrackFileError, MapFileError, ValueError, OSError) as exc:
        raise UserError(str(exc)) from None
    print(f"route prior of {road_map.name}: {prior.tracks} tracks counted over "
          f"{len(prior.weights)} routes (pseudo-count {prior.pseudo_count:g}) -> "
          f"{args.out}")  # fmt: skip
    for rid, p in sorted(prior.weights.items(), key=lambda kv: -kv[1]):
        print(f"  {rid:32} {100 * p:5.1f}%")
    return 0


def run_bench(args: argparse.Namespace) -> int:
    if args.agents < 1 or args.frames < 1:
        raise UserError("--agents and --frames must be >= 1")
    from replay.routes.bench import bench_belief

    bench_belief(args.agents, args.frames, _load_map(args), seed=args.seed)
    return 0
