"""`hybrid-predict replay`: publish track files or a generated scene over Zenoh as
paced obs messages (replay.stream.publisher, replay.stream.wire), the streaming service's input."""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from service.cli import HelpFormatter
from service.commands.map import add_map_options, read_map_argument
from service.errors import UserError
from service.zenoh_session import add_zenoh_arguments, open_config, zenoh_config

MAP_NAMES = ("roundabout", "intersection", "merge")  # replay.synth.maps_builtin.MAP_NAMES

DESCRIPTION = """\
Replay recordings over Zenoh at 10 Hz x SPEED, one obs message per frame, on an
absolute schedule (never drifting; when behind, frames go out at once and the
lateness is counted). Each FILE is a scene of its own (named after the file),
replayed side by side; with --scene NAME the FILEs are one scene: one
recording's files (INTERACTION's vehicle_tracks_NNN.csv and
pedestrian_tracks_NNN.csv), so the cars and the pedestrians are each other's
neighbours. --synthetic simulates a scene on a built-in map in memory (named
MAP-SEED).

Keys, under --prefix (message schema: replay/stream/wire.py):
  PREFIX/SCENE/obs     observations (reliable)
  PREFIX/SCENE/truth   the next 30 recorded positions per agent (with --truth)
  PREFIX/SCENE/map     the map and routes: queryable, also published at start
  PREFIX/SCENE/alive   liveliness token while the replay runs

Maps and routes. A generated file (with map.osm and routes_SSS.csv beside it)
brings its map; --map MAP.osm gives a recording its lanelet2 map (INTERACTION's
maps: UTM at --origin, default 0,0). Either way the observations name no
route: the service infers each agent's route from the map. --oracle-routes
publishes the true routes as well, for comparison runs: the generator's
assignment, or with --map the route that best matches each whole recorded
track. A file with neither gets a map with one route per track, "track-ID",
along the track's own smoothed path, always published: an oracle (the track's
future), said so at start. A prediction-challenge file plays its
cases one after another as one scene. --speed 0 sends as fast as possible with
nothing dropped. --loop starts again at the end, frame ids still increasing and
agent ids offset per pass (by the power of ten above the largest id), until
SIGINT or SIGTERM. --noise adds Gaussian noise to the published positions
(velocity and yaw then follow the noisy positions); truth stays clean.
At the end (or on SIGINT/SIGTERM) a summary line per scene goes to stderr and
the exit status is 0.

examples:
  hybrid-predict replay --synthetic roundabout --minutes 5 --seed 0 --truth
  hybrid-predict replay data/roundabout/vehicle_tracks_000.csv --speed 2 --loop
  hybrid-predict replay DR_USA_Roundabout_FT/vehicle_tracks_000.csv \\
      --map maps/DR_USA_Roundabout_FT.osm --truth
  hybrid-predict replay DR_USA_Intersection_EP0/vehicle_tracks_000.csv \\
      DR_USA_Intersection_EP0/pedestrian_tracks_000.csv --scene ep0-000 \\
      --map maps/DR_USA_Intersection_EP0.osm
  hybrid-predict replay DR_USA_Roundabout_FT/vehicle_tracks_000.csv --scene ft \\
      --noise 0.5,0.1 --mode client --connect tcp/10.0.0.5:7447
  hybrid-predict replay --synthetic merge --minutes 1 --speed 0 --zenoh-config zenoh.json5
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="publish track files or a generated scene over Zenoh, paced",
        description=DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "files", nargs="*", type=Path, metavar="FILE", help="INTERACTION track files"
    )
    parser.add_argument(
        "--synthetic", metavar="MAP", help=f"simulate a scene instead: {', '.join(MAP_NAMES)}"
    )
    parser.add_argument(
        "--minutes", type=float, default=1.0, help="--synthetic: minutes of arrivals"
    )
    parser.add_argument("--seed", type=int, default=0, help="--synthetic: random seed (>= 0)")
    parser.add_argument(
        "--speed", type=float, default=1.0, help="replay speed (x 10 Hz); 0: as fast as possible"
    )
    parser.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    parser.add_argument(
        "--noise",
        metavar="MEAN,STD",
        default=None,
        help="Gaussian noise on published positions, metres (experiment III: 0.5,0.1)",
    )
    parser.add_argument("--noise-seed", type=int, default=0, help="seed of --noise")
    parser.add_argument(
        "--scene",
        metavar="NAME",
        help="scene name (--synthetic, or the FILEs as one recording's: one scene)",
    )
    parser.add_argument(
        "--truth", action="store_true", help="also publish each frame's future on SCENE/truth"
    )
    parser.add_argument(
        "--map",
        type=Path,
        metavar="MAP.osm",
        help="the recordings' lanelet2 map (or a JSON map); routes are then the map's",
    )
    add_map_options(parser)
    parser.add_argument(
        "--oracle-routes",
        action="store_true",
        help="also publish each agent's true route (comparison runs; by default none)",
    )
    parser.add_argument(
        "--drop-when-congested",
        action="store_true",
        help="paced: drop a frame rather than wait when Zenoh's queue is full (a sensor's "
        "choice; by default nothing is dropped)",
    )
    parser.add_argument("--prefix", default="hp", help="key prefix")
    parser.add_argument(
        "--wait-subscriber",
        type=float,
        default=1.0,
        metavar="SECONDS",
        help="wait up to this long for a subscriber (of obs or truth) before the first frame",
    )
    add_zenoh_arguments(parser, "connect")
    parser.set_defaults(run=run)


def parse_noise(text: str | None) -> tuple[float, float] | None:
    """--noise MEAN,STD (metres) as (mean, std); None when not given; UserError naming it."""
    if text is None:
        return None
    try:
        mean, std = (float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"--noise {text!r}: want MEAN,STD in metres, e.g. 0.5,0.1") from None
    if not (abs(mean) < float("inf") and 0 <= std < float("inf")):
        raise UserError(f"--noise {text!r}: MEAN must be finite and STD finite and >= 0")
    return mean, std


def file_scene_names(files: list[Path]) -> list[str]:
    """Scene names from file names: the stem, with the folder's name in front where
    two files share a stem."""

    def clean(text: str) -> str:
        return re.sub(r"[^A-Za-z0-9_.-]", "_", text)[:64] or "scene"

    names = [clean(f.stem) for f in files]
    if len(set(names)) != len(names):
        names = [clean(f"{f.resolve().parent.name}-{f.stem}") for f in files]
    if len(set(names)) != len(names):
        raise UserError("two FILEs give the same scene name; replay them in separate commands")
    return [n if n != "status" else "status_" for n in names]


def _scenes(args: argparse.Namespace) -> list[Any]:
    from replay.interaction import TrackFileError
    from replay.maps import MapFileError
    from replay.sources import load_sources
    from replay.stream.scene import scene_from_source, synthetic_scene
    from replay.stream.wire import WireError, check_name

    if args.scene is not None:
        try:
            check_name(args.scene)
        except WireError as exc:
            raise UserError(f"--scene: {exc.detail}") from None
    if args.synthetic is not None:
        if args.synthetic not in MAP_NAMES:
            raise UserError(f"unknown map {args.synthetic!r}; maps: {', '.join(MAP_NAMES)}")
        if not args.minutes > 0:
            raise UserError(f"--minutes must be > 0, got {args.minutes:g}")
        if args.seed < 0:
            raise UserError(f"--seed must be >= 0, got {args.seed}")
        return [
            synthetic_scene(
                args.synthetic,
                args.minutes,
                args.seed,
                args.scene,
                publish_routes=args.oracle_routes,
            )
        ]
    # --scene NAME: the FILEs are one recording's (its vehicle and pedestrian files), one scene
    groups = [list(args.files)] if args.scene is not None else [[f] for f in args.files]
    names = [args.scene] if args.scene is not None else file_scene_names(args.files)
    road_map = None
    if args.map is not None:
        road_map = read_map_argument(args.map, args.origin, args.speed_limit)
    scenes = []
    for group, name in zip(groups, names):
        path = " + ".join(str(f) for f in group)
        try:
            source = load_sources(group, road_map=road_map)
            scene = scene_from_source(source, name, publish_routes=args.oracle_routes)
            if scene.oracle_routes_only:
                print(
                    f"replay: {path}: no map, so each agent's route is its own recorded "
                    "track (an oracle: its future); give --map for honest routes",
                    file=sys.stderr,
                )
            elif source.oracle_keys and road_map is not None:
                print(
                    f"replay: {path}: {len(source.routes)} tracks matched to the map's "
                    f"routes, {len(source.oracle_keys)} matched none (pedestrians, cars off "
                    "the lanes: no true route for --oracle-routes; the service infers "
                    "routes for all)",
                    file=sys.stderr,
                )
                vehicles = {t.key for t in source.recording.tracks if t.agent_type.is_vehicle}
                if vehicles and len(vehicles & source.oracle_keys) > len(vehicles) / 2:
                    print(
                        f"replay: warning: {path}: {len(vehicles & source.oracle_keys)} of "
                        f"{len(vehicles)} vehicle tracks follow none of the map's routes: is "
                        f"{args.map} this recording's map (and --origin its origin)?",
                        file=sys.stderr,
                    )
            scenes.append(scene)
        except (TrackFileError, MapFileError) as exc:
            raise UserError(str(exc)) from None
        except OSError as exc:
            raise UserError(f"{path}: cannot read it ({exc.strerror or exc})") from None
        except ValueError as exc:
            raise UserError(f"{path}: {exc}") from None
    return scenes


def run(args: argparse.Namespace) -> int:
    if bool(args.files) == (args.synthetic is not None):
        raise UserError("give FILE... or --synthetic MAP (one of them)")
    if not (0 <= args.speed < float("inf")):
        raise UserError(f"--speed must be >= 0, got {args.speed:g}")
    if not args.wait_subscriber >= 0:
        raise UserError(f"--wait-subscriber must be >= 0, got {args.wait_subscriber:g}")
    noise = parse_noise(args.noise)

    from replay.stream.publisher import ReplayPublisher, ReplayStats
    from replay.stream.wire import WireError, check_prefix

    try:
        check_prefix(args.prefix)
    except WireError as exc:
        raise UserError(f"--prefix: {exc.detail}") from None
    config = zenoh_config(args)  # a bad file or endpoint fails before any work
    scenes = _scenes(args)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    session = open_config(config)
    failures: list[str] = []
    results: list[ReplayStats] = []
    try:
        publishers = [
            ReplayPublisher(
                session,
                scene,
                prefix=args.prefix,
                speed=args.speed,
                loop=args.loop,
                noise=noise,
                noise_seed=args.noise_seed + i,
                truth=args.truth,
                drop_when_congested=args.drop_when_congested,
            )
            for i, scene in enumerate(scenes)
        ]

        def work(publisher: ReplayPublisher) -> None:
            try:
                publisher.run(stop, args.wait_subscriber)
            except Exception as exc:  # reported below; the other scenes stop too
                failures.append(f"{publisher.scene.name}: {type(exc).__name__}: {exc}")
                stop.set()

        threads = [threading.Thread(target=work, args=(p,), daemon=True) for p in publishers]
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():
                t.join(0.2)
        results = [p.stats for p in publishers]
    finally:
        session.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    for stats in results:
        print(stats.summary(), file=sys.stderr)
    if failures:
        raise UserError("; ".join(failures))
    return 0
