"""Maps: lane boundaries, routes (entry -> exit centrelines), speed limits, stop
lines; saved as JSON and read back. Also the track -> route assignment file that
accompanies a generated track file.

Map file (JSON, version 1):
    {"version": 1, "name": str, "frame": "world, metres",
     "boundaries": [{"id": str, "kind": "solid"|"dashed"|"curb", "xy_m": [[x, y], ...]}],
     "routes": [{"id": str, "entry": str, "exit": str, "xy_m": [[x, y], ...],
                 "speed_limit_mps": [v per vertex], "stop_s_m": [s, ...],
                 "yield_s_m": [s, ...]}]}
Route ids are "<entry>-><exit>". `stop_s_m` are full stops (all-way stop),
`yield_s_m` are give-way points (roundabout entry, merge end), both arc lengths
along the route's own centreline.

Assignment file (CSV): header `track_id,route_id,entry,exit`, one row per track.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from replay.arrays import FloatArray
from replay.files import atomic_write_text
from replay.geometry import ReferencePath, arc_length_m

MAP_FILE_VERSION: Final = 1


class MapFileError(ValueError):
    """A map or assignment file that cannot be read; the message names file and field."""


@dataclass(frozen=True, eq=False)
class Boundary:
    """A lane boundary polyline, (P, 2) world metres."""

    boundary_id: str
    kind: str
    xy_m: FloatArray


@dataclass(frozen=True, eq=False)
class Route:
    """One way through the map. xy_m (P, 2) centreline; speed_limit_mps (P,) per vertex."""

    route_id: str
    entry: str
    exit: str
    xy_m: FloatArray
    speed_limit_mps: FloatArray
    stop_s_m: tuple[float, ...] = ()
    yield_s_m: tuple[float, ...] = ()

    @property
    def length_m(self) -> float:
        return float(arc_length_m(self.xy_m)[-1])

    def reference_path(self) -> ReferencePath:
        """The route's centreline as a reference path (generated data)."""
        return ReferencePath.from_polyline(
            self.route_id, self.xy_m, self.speed_limit_mps, self.stop_s_m
        )


@dataclass(frozen=True, eq=False)
class RoadMap:
    """A named map: its lane boundaries and routes (by id)."""

    name: str
    boundaries: tuple[Boundary, ...]
    routes: dict[str, Route]

    def reference_paths(self) -> dict[str, ReferencePath]:
        return {rid: r.reference_path() for rid, r in self.routes.items()}

    def to_json(self) -> dict[str, Any]:
        def pts(a: FloatArray) -> list[list[float]]:
            return [[round(float(x), 4), round(float(y), 4)] for x, y in a]

        return {
            "version": MAP_FILE_VERSION,
            "name": self.name,
            "frame": "world, metres",
            "boundaries": [
                {"id": b.boundary_id, "kind": b.kind, "xy_m": pts(b.xy_m)} for b in self.boundaries
            ],
            "routes": [
                {
                    "id": r.route_id,
                    "entry": r.entry,
                    "exit": r.exit,
                    "xy_m": pts(r.xy_m),
                    "speed_limit_mps": [round(float(v), 4) for v in r.speed_limit_mps],
                    "stop_s_m": [round(float(s), 4) for s in r.stop_s_m],
                    "yield_s_m": [round(float(s), 4) for s in r.yield_s_m],
                }
                for r in self.routes.values()
            ],
        }

    @classmethod
    def from_json(cls, doc: Any, source: str = "<map>") -> RoadMap:
        def need(obj: Any, key: str, where: str) -> Any:
            if not isinstance(obj, dict) or key not in obj:
                raise MapFileError(f"{source}: {where}: missing field '{key}'")
            return obj[key]

        def array(value: Any, where: str, shape_tail: tuple[int, ...]) -> FloatArray:
            try:
                a = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise MapFileError(f"{source}: {where}: not numeric ({exc})") from None
            if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or len(a) == 0:
                raise MapFileError(f"{source}: {where}: shape {a.shape} is not (n{shape_tail})")
            if not np.all(np.isfinite(a)):
                raise MapFileError(f"{source}: {where}: NaN or infinite value")
            return a

        version = need(doc, "version", "top level")
        if version != MAP_FILE_VERSION:
            raise MapFileError(f"{source}: version {version!r} is not {MAP_FILE_VERSION}")
        boundaries = []
        for i, b in enumerate(need(doc, "boundaries", "top level")):
            where = f"boundaries[{i}]"
            boundaries.append(
                Boundary(
                    str(need(b, "id", where)),
                    str(need(b, "kind", where)),
                    array(need(b, "xy_m", where), f"{where}.xy_m", (2,)),
                )
            )
        routes: dict[str, Route] = {}
        for i, r in enumerate(need(doc, "routes", "top level")):
            where = f"routes[{i}]"
            xy = array(need(r, "xy_m", where), f"{where}.xy_m", (2,))
            limit = array(need(r, "speed_limit_mps", where), f"{where}.speed_limit_mps", ())
            if limit.shape != (len(xy),):
                raise MapFileError(f"{source}: {where}: one speed limit per vertex")
            route = Route(
                route_id=str(need(r, "id", where)),
                entry=str(need(r, "entry", where)),
                exit=str(need(r, "exit", where)),
                xy_m=xy,
                speed_limit_mps=limit,
                stop_s_m=tuple(float(s) for s in r.get("stop_s_m", [])),
                yield_s_m=tuple(float(s) for s in r.get("yield_s_m", [])),
            )
            if route.route_id in routes:
                raise MapFileError(f"{source}: {where}: duplicate route id {route.route_id!r}")
            routes[route.route_id] = route
        return cls(str(need(doc, "name", "top level")), tuple(boundaries), routes)


def save_map(road_map: RoadMap, path: Path) -> None:
    atomic_write_text(path, json.dumps(road_map.to_json(), indent=1) + "\n")


def load_map(path: Path) -> RoadMap:
    try:
        doc = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise MapFileError(f"{path}: line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    return RoadMap.from_json(doc, str(path))


ASSIGNMENT_HEADER: Final = ("track_id", "route_id", "entry", "exit")


def save_assignment(assignment: dict[int, Route], path: Path) -> None:
    """Write the track -> route file that accompanies a generated track file."""
    lines = [",".join(ASSIGNMENT_HEADER)]
    lines += [f"{tid},{r.route_id},{r.entry},{r.exit}" for tid, r in sorted(assignment.items())]
    atomic_write_text(path, "\n".join(lines) + "\n")


def load_assignment(path: Path, road_map: RoadMap | None = None) -> dict[int, str]:
    """track_id -> route_id; with a map, every route id must exist in it."""
    out: dict[int, str] = {}
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or tuple(h.strip() for h in header) != ASSIGNMENT_HEADER:
            raise MapFileError(f"{path}: line 1: header must be {','.join(ASSIGNMENT_HEADER)}")
        for lineno, row in enumerate(reader, start=2):
            if len(row) != len(ASSIGNMENT_HEADER):
                raise MapFileError(f"{path}: line {lineno}: want 4 fields, got {len(row)}")
            try:
                tid = int(row[0])
            except ValueError:
                raise MapFileError(f"{path}: line {lineno} column track_id: {row[0]!r}") from None
            if tid in out:
                raise MapFileError(f"{path}: line {lineno}: track {tid} assigned twice")
            if road_map is not None and row[1] not in road_map.routes:
                raise MapFileError(f"{path}: line {lineno} column route_id: unknown {row[1]!r}")
            out[tid] = row[1]
    return out
