"""`hybrid-predict map`: look at map files.

    map inspect MAP [--origin LAT,LON] [--speed-limit MPS]   one JSON object

Exit 0 when the map was read, 2 (with the reason on stderr) when it cannot be.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Final

from service.cli import HelpFormatter
from service.errors import UserError

INSPECT_KEYS = (
    "file", "lanelets", "routes", "regulatory_elements", "speed_limits_mps", "bounds_m", "errors",
)  # fmt: skip

MAP_DESCRIPTION = """\
Inspect map files: lanelet2 OSM maps (the format INTERACTION ships its maps in,
and what `hybrid-predict synth` writes as map.osm) or JSON maps.

example:
  hybrid-predict map inspect data/roundabout/map.osm
"""

INSPECT_DESCRIPTION = """\
Read MAP (by suffix: .osm a lanelet2 map, .json a JSON map) and print one JSON
object with the keys file, lanelets (how many), routes (how many entry -> exit
lanelet sequences; the derivation is in replay/lanelet/derive.py),
regulatory_elements (count by subtype), speed_limits_mps (the distinct lanelet
speed limits, sorted; the routes' for a map without lanelets), bounds_m ([xmin,
ymin, xmax, ymax] of every lanelet bound, centreline and boundary, metres) and
errors (problems read past: a stop or yield line that misses its lanelet, the
route count capped; each names the element).

Coordinates: nodes in lat/lon are projected with a UTM projector at --origin
(default 0,0: INTERACTION's maps and their track files use it); nodes with
local x/y tags are read in those metres and --origin does not apply. Lanelets
that name no speed limit (a speed_limit regulatory element or tag) get
--speed-limit, else lanelet2's German default for their location (urban
50 km/h, nonurban 100 km/h).

exit status: 0 when the map was read; 2 when it cannot be (not XML, not OSM, a
missing way or node, no lanelets, ...: the error names the file and element).

example:
  hybrid-predict map inspect DR_USA_Roundabout_FT.osm --speed-limit 11
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "map",
        help="inspect lanelet2 (OSM) and JSON map files",
        description=MAP_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    sub = parser.add_subparsers(dest="map_command", required=True, metavar="SUBCOMMAND")
    inspect = sub.add_parser(
        "inspect",
        help="counts, speed limits, extent and errors of a map, as JSON",
        description=INSPECT_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    inspect.add_argument("map_file", type=Path, metavar="MAP", help="map file (.osm or .json)")
    add_map_options(inspect)
    inspect.set_defaults(run=run_inspect)


# above any road's limit (252 km/h): a larger one is a unit slip (km/h or mph as m/s)
MAX_SPEED_LIMIT_MPS: Final = 70.0


def add_map_options(parser: argparse.ArgumentParser) -> None:
    """--origin and --speed-limit: how a map file is read (every command that reads one)."""
    parser.add_argument(
        "--origin",
        metavar="LAT,LON",
        default=None,
        help="projection origin of a lat/lon map in degrees (default 0,0, INTERACTION's)",
    )
    parser.add_argument(
        "--speed-limit",
        type=float,
        default=None,
        metavar="MPS",
        help="speed limit (m/s) of lanelets that name none",
    )


def read_map_argument(path: Path, origin: str | None, speed_limit_mps: float | None) -> Any:
    """The RoadMap a command's map arguments name, or UserError saying what is wrong."""
    origin_latlon = parse_origin(origin)
    if speed_limit_mps is not None and not (0 < speed_limit_mps <= MAX_SPEED_LIMIT_MPS):
        raise UserError(
            f"--speed-limit must be a road's speed limit, 0 < MPS <= {MAX_SPEED_LIMIT_MPS:g} m/s "
            f"(a limit in km/h or mph is given as m/s: 50 km/h = 13.9), got {speed_limit_mps:g}"
        )

    from replay.maps import MapFileError, load_map

    try:
        return load_map(path, origin_latlon, speed_limit_mps)
    except MapFileError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read it ({exc.strerror or exc})") from None


def parse_origin(text: str | None) -> tuple[float, float] | None:
    """'LAT,LON' in degrees, or UserError."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        lat, lon = (float(p) for p in parts) if len(parts) == 2 else (math.nan, math.nan)
    except ValueError:
        lat = lon = math.nan
    if not (abs(lat) <= 90 and abs(lon) <= 180):
        raise UserError(f"--origin {text!r}: want LAT,LON in degrees, e.g. 49.01,8.42")
    return lat, lon


def map_summary(road_map: Any, file: Path) -> dict[str, Any]:
    """The inspect object of a read map (INSPECT_DESCRIPTION)."""
    import numpy as np

    if road_map.lanelets:
        limits = {ll.speed_limit_mps for ll in road_map.lanelets.values() if ll.drivable}
    else:
        limits = {float(v) for r in road_map.routes.values() for v in r.speed_limit_mps}
    parts = [b.xy_m for b in road_map.boundaries] + [r.xy_m for r in road_map.routes.values()]
    for ll in road_map.lanelets.values():
        parts += [ll.left_m, ll.right_m, ll.centre_m]
    xy = np.concatenate(parts) if parts else np.zeros((0, 2))
    bounds = [round(float(v), 3) for v in (*xy.min(axis=0), *xy.max(axis=0))] if len(xy) else None
    info = road_map.info
    return {
        "file": str(file),
        "lanelets": len(road_map.lanelets),
        "routes": len(road_map.routes),
        "regulatory_elements": {} if info is None else dict(info.regulatory_elements),
        "speed_limits_mps": sorted(round(v, 4) for v in limits),
        "bounds_m": bounds,
        "errors": [] if info is None else list(info.errors),
    }


def run_inspect(args: argparse.Namespace) -> int:
    road_map = read_map_argument(args.map_file, args.origin, args.speed_limit)
    summary = map_summary(road_map, args.map_file)
    print(json.dumps({k: summary[k] for k in INSPECT_KEYS}), flush=True)
    return 0
