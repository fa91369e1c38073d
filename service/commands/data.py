"""`hybrid-predict data`: look at INTERACTION track files.

    data inspect FILE...         one JSON object per file, one per line (JSON Lines)
    data stats FILE... [--json]  motion quantiles beside the real-recording reference

Both read every file given, also after one fails, and exit 0 when every file was
read, 1 when any could not be (the reason is in "errors" for inspect, on stderr
for stats). Warnings (unknown agent types and the like) do not change the status.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from pathlib import Path
from typing import Any

from service.cli import HelpFormatter

INSPECT_KEYS = (
    "file", "format", "cases", "tracks", "rows", "agent_types", "frames", "duration_s",
    "samples", "extra_columns", "defaulted_agent_type", "warnings", "errors",
)  # fmt: skip

DATA_DESCRIPTION = """\
Inspect and summarise INTERACTION track files (vehicle, pedestrian/bicycle and
prediction-challenge variants; see replay/interaction/ for what is accepted).

examples:
  hybrid-predict data inspect data/roundabout/vehicle_tracks_000.csv
  hybrid-predict data stats --json data/*/vehicle_tracks_*.csv
"""

INSPECT_DESCRIPTION = f"""\
Read each FILE and print one JSON object per file, one per line (JSON Lines, for
grep and jq), with the keys
{textwrap.fill(", ".join(INSPECT_KEYS), 78, initial_indent="  ", subsequent_indent="  ")}.
cases is null outside prediction-challenge files; agent_types counts tracks per
type; frames counts distinct frame ids and duration_s spans first to last
timestamp, both summed over cases; samples is the number of windows
replay.samples.count_windows cuts with the default SampleConfig. A file that
cannot be read still gets its object, with the reason in "errors" (naming line
and column) and null counts.

exit status: 0 when every file was read, 1 when any had errors.

example:
  hybrid-predict data inspect vehicle_tracks_000.csv | jq -c '{{file, tracks, samples}}'
"""

STATS_DESCRIPTION = """\
Print, for each FILE, the 5/25/50/75/95 % quantiles of speed, longitudinal
acceleration, jerk and yaw rate over its vehicle tracks (replay/realism.py), with
the figures measured on the vehicles of real INTERACTION recordings beside them,
then the same over its other tracks (pedestrians, bicycles: no reference; yaw
rate only above 2 m/s). With --json, one JSON object per file and line instead:
{"file", "tracks", "vehicle_tracks", "quantiles": {quantity: {"p5", ..., "p95",
"n"}}, "other_tracks", "other_quantiles"} (null where a quantity has no values).

exit status: 0 when every file was read, 1 when any could not be (reason on stderr).

example:
  hybrid-predict data stats data/roundabout/vehicle_tracks_000.csv
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    data = subparsers.add_parser(
        "data",
        help="inspect and summarise track files",
        description=DATA_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    sub = data.add_subparsers(dest="data_command", required=True, metavar="SUBCOMMAND")
    inspect = sub.add_parser(
        "inspect",
        help="counts and errors per file, as JSON lines",
        description=INSPECT_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    inspect.add_argument("files", nargs="+", type=Path, metavar="FILE", help="track files")
    inspect.set_defaults(run=run_inspect)
    stats = sub.add_parser(
        "stats",
        help="motion quantiles per file against real recordings",
        description=STATS_DESCRIPTION,
        formatter_class=HelpFormatter,
    )
    stats.add_argument("files", nargs="+", type=Path, metavar="FILE", help="track files")
    stats.add_argument("--json", action="store_true", help="one JSON object per file and line")
    stats.set_defaults(run=run_stats)


def _json_safe(value: Any) -> Any:
    """NaN -> null: strict JSON has no NaN."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    return value


def run_inspect(args: argparse.Namespace) -> int:
    from replay.interaction import inspect_file

    failed = False
    for path in args.files:
        info = inspect_file(path)
        failed |= bool(info["errors"])
        print(json.dumps({k: info[k] for k in INSPECT_KEYS}), flush=True)
    return 1 if failed else 0


def run_stats(args: argparse.Namespace) -> int:
    from replay.interaction import TrackFileError, read_recording_with_warnings
    from replay.realism import format_quantile_table, motion_quantiles

    failed = printed = False
    for path in args.files:
        try:
            recording, warnings = read_recording_with_warnings(path)
        except (TrackFileError, OSError) as exc:
            reason = str(exc) if isinstance(exc, TrackFileError) else f"{path}: {exc.strerror}"
            print(f"hybrid-predict data stats: error: {reason}", file=sys.stderr)
            failed = True
            continue
        for warning in warnings:
            print(f"hybrid-predict data stats: warning: {path}: {warning}", file=sys.stderr)
        vehicles = [t for t in recording.tracks if t.agent_type.is_vehicle]
        others = [t for t in recording.tracks if not t.agent_type.is_vehicle]
        quantiles, other_quantiles = motion_quantiles(vehicles), motion_quantiles(others)
        if args.json:
            out = {
                "file": str(path),
                "tracks": len(recording.tracks),
                "vehicle_tracks": len(vehicles),
                "quantiles": quantiles,
                "other_tracks": len(others),
                "other_quantiles": other_quantiles,
            }
            print(json.dumps(_json_safe(out)), flush=True)
        else:
            title = f"{path}: {len(recording.tracks)} tracks, {recording.format.value}"
            tables = []
            if vehicles or not others:
                tables.append(
                    format_quantile_table(quantiles, f"vehicles ({len(vehicles)} tracks)")
                )
            if others:
                heading = (
                    f"pedestrians, bicycles and others ({len(others)} tracks; no real "
                    "reference: the real figures are vehicles')"
                )
                tables.append(format_quantile_table(other_quantiles, heading, reference=False))
            print(("\n" if printed else "") + title + "\n" + "\n".join(tables), flush=True)
            printed = True
    return 1 if failed else 0
