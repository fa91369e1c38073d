"""Reading lanelet2 OSM maps (INTERACTION's maps and the generator's) into a RoadMap.

`read_lanelet_map(path, origin_latlon=None, speed_limit_mps=None)`:

1. A pre-check of the XML (xml.etree), so that a bad file is refused with the
   id of what is wrong: not XML, not OSM, a duplicate id, a node without
   coordinates, a way that names a missing node, a relation that names a
   missing member, a lanelet without exactly one left and one right way, no
   lanelets at all. lanelet2's own loader reads such files leniently (a
   missing way leaves a lanelet without a bound, a node without lat/lon lands
   at the origin) and lists errors instead; any error it lists is refused too.
   Nothing half read is ever returned: the result is the whole map or a
   MapFileError naming the file and the element.
2. lanelet2 loads the file (`lanelet2.io.loadRobust`) with a UTM projector at
   `origin_latlon`, default (0, 0): INTERACTION's maps are in lat/lon projected
   that way, and their track files are in that frame (x, y near 1000 m); the
   generator writes its maps the same way. A map elsewhere on earth needs its
   own origin: nodes more than `FAR_FROM_ORIGIN_DEG` from the origin are
   refused with a message saying so. Files whose nodes carry local `x` and `y`
   tags instead (INTERACTION's x/y variants) are read in those metres; all
   nodes must then carry both tags. lanelet2's loader ignores the tags: it puts
   a node without lat/lon at the origin and settles each lanelet's direction
   on that degenerate geometry while loading, so moving the points afterwards
   gives reversed lanelets. The reader therefore gives every node the lat/lon
   that the UTM projector at (0, 0) maps to its x, y (a copy of the file, in a
   temporary folder) and loads that with the same projector: the points come
   back at x, y within a micrometre.
3. Traffic rules: lanelet2's German rules for vehicles (the only location
   lanelet2 ships; a map whose lanelets name another `region` is read with them
   and its info says so). A lanelet's speed limit is lanelet2's
   (`TrafficRules.speedLimit`) where the lanelet names one, by a `speed_limit`
   regulatory element or a `speed_limit` tag ("50", "50 km/h", "13.9 m/s",
   "30 mph"); else `speed_limit_mps` when given; else the rules' default for
   its `location` (urban 50 km/h, nonurban 100 km/h). A tag lanelet2 cannot
   read as a positive speed is refused. The routing graph (lanelet2.routing)
   gives successors and left/right neighbours (lane change or adjacent).
4. Regulatory elements, counted by subtype: `right_of_way` (its yield
   lanelets give way where its ref_line crosses them, at their end without
   one; they yield to its right_of_way lanelets), `all_way_stop` (its lanelets
   stop at their stop lines, at their end without one), `traffic_sign` with a
   stop sign (de206, R1-1 or a type naming "stop") and ref_lines (the lanelets
   that reference it stop there), `speed_limit` (through the traffic rules).
   A line that misses its lanelet by more than `LINE_REACH_M` is listed in the
   map's errors and skipped.
5. Routes derived from the lanelets (`replay.lanelet.derive`); boundaries are
   the map's painted and physical lines (line_thin, line_thick, curbstone,
   road_border, guard_rail, wall, fence; by way id), not virtual lines,
   centrelines or the lines of regulatory elements. Lanelets that may be driven both ways
   (one_way=no) appear once per direction, the reverse one with the negated id
   (where the file has a lanelet of that id too: -(id + 10^d), 10^d past every
   id's magnitude; JOSM, an editor such maps are drawn in, gives the elements
   it has not uploaded negative ids, so a file may hold both i and -i).
   The map's name is its lanelets' `hp:map` tag, else the file's stem.
"""

from __future__ import annotations

import math
import re
import tempfile
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from replay.arrays import FloatArray
from replay.geometry import arc_length_m
from replay.lanelet.derive import MAX_ROUTES, derive_routes
from replay.map_model import Boundary, Lanelet, MapFileError, MapInfo, RoadMap

DEFAULT_ORIGIN_LATLON: Final = (0.0, 0.0)
FAR_FROM_ORIGIN_DEG: Final = 2.0
LINE_REACH_M: Final = 3.0
TRAFFIC_RULES_LOCATION: Final = "de"
BOUNDARY_KINDS: Final = {
    "curbstone": "curb",
    "road_border": "curb",
    "guard_rail": "curb",
    "wall": "curb",
    "fence": "curb",
}
PAINTED_LINES: Final = ("line_thin", "line_thick")
ENTRY_TAG: Final = "hp:entry"
EXIT_TAG: Final = "hp:exit"
MAP_NAME_TAG: Final = "hp:map"
BOUNDARY_ID_TAG: Final = "hp:id"
_SPEED = re.compile(r"^\s*(\d+(\.\d*)?|\.\d+)\s*(km/h|kmh|m/s|mps|mph)?\s*$", re.IGNORECASE)
_STOP_SIGN = re.compile(r"^de206$|r1-1|stop", re.IGNORECASE)


@dataclass
class _Scan:
    """What the XML pre-check learnt: the parsed document; local node coordinates
    (x/y tags), or None; the node lat/lons; the ways that are centrelines or lines
    of regulatory elements; the lanelet relation ids."""

    root: ET.Element
    local_xy: dict[int, tuple[float, float]] | None
    latlon: dict[int, tuple[float, float]] = field(default_factory=dict)
    centrelines: set[int] = field(default_factory=set)
    regulatory_lines: set[int] = field(default_factory=set)
    lanelets: list[int] = field(default_factory=list)


def _int_id(element: ET.Element, path: Path, index: int) -> int:
    raw = element.get("id")
    try:
        return int(raw) if raw is not None else int("x")
    except ValueError:
        raise MapFileError(
            f"{path}: <{element.tag}> number {index + 1}: id {raw!r} is not an integer"
        ) from None


def _float(value: str | None) -> float | None:
    if value is None:
        return None
    try:
        out = float(value)
    except ValueError:
        return None
    return out if math.isfinite(out) else None


def _scan(path: Path) -> _Scan:
    """The pre-check (module docstring, step 1)."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise MapFileError(f"{path}: not XML ({exc})") from None
    if root.tag != "osm":
        raise MapFileError(f"{path}: not an OSM map (its root element is <{root.tag}>, not <osm>)")
    ids: dict[str, dict[int, ET.Element]] = {"node": {}, "way": {}, "relation": {}}
    for index, element in enumerate(root):
        if element.tag not in ids:
            continue
        if element.get("action") == "delete":
            continue
        element_id = _int_id(element, path, index)
        if element_id in ids[element.tag]:
            raise MapFileError(f"{path}: duplicate {element.tag} id {element_id}")
        ids[element.tag][element_id] = element

    def tags(element: ET.Element) -> dict[str, str]:
        return {t.get("k", ""): t.get("v", "") for t in element.findall("tag")}

    nodes = ids["node"]
    local = any("x" in tags(n) or "y" in tags(n) for n in nodes.values())
    scan = _Scan(root, local_xy={} if local else None)
    for node_id, node in nodes.items():
        if local:
            t = tags(node)
            x, y = _float(t.get("x")), _float(t.get("y"))
            if x is None or y is None:
                raise MapFileError(
                    f"{path}: node {node_id}: no numeric x and y tags (other nodes of the "
                    "map carry local x/y tags, so every node must)"
                )
            assert scan.local_xy is not None
            scan.local_xy[node_id] = (x, y)
        else:
            lat, lon = _float(node.get("lat")), _float(node.get("lon"))
            if lat is None or lon is None:
                raise MapFileError(f"{path}: node {node_id}: no numeric lat and lon")
            scan.latlon[node_id] = (lat, lon)
    for way_id, way in ids["way"].items():
        refs = [nd.get("ref") for nd in way.findall("nd")]
        if not refs:
            raise MapFileError(f"{path}: way {way_id}: has no nodes")
        for ref in refs:
            if ref is None or not ref.lstrip("-").isdigit() or int(ref) not in nodes:
                raise MapFileError(f"{path}: way {way_id}: references missing node {ref}")
    for relation_id, relation in ids["relation"].items():
        kind = tags(relation).get("type", "")
        roles: Counter[str] = Counter()
        for member in relation.findall("member"):
            member_type, ref, role = member.get("type"), member.get("ref"), member.get("role", "")
            if member_type not in ids:
                raise MapFileError(
                    f"{path}: relation {relation_id}: member of unknown type {member_type!r}"
                )
            if ref is None or not ref.lstrip("-").isdigit() or int(ref) not in ids[member_type]:
                raise MapFileError(
                    f"{path}: relation {relation_id} ({kind or 'untyped'}): references "
                    f"missing {member_type} {ref}"
                )
            roles[role] += 1
            if member_type == "way" and role == "centerline":
                scan.centrelines.add(int(ref))
            if member_type == "way" and kind == "regulatory_element":
                scan.regulatory_lines.add(int(ref))
        if kind == "lanelet":
            for side in ("left", "right"):
                if roles[side] != 1:
                    raise MapFileError(
                        f"{path}: lanelet {relation_id}: has {roles[side]} {side} ways, "
                        "not exactly one"
                    )
            scan.lanelets.append(relation_id)
    if not scan.lanelets:
        raise MapFileError(f"{path}: no lanelets (no relation tagged type=lanelet)")
    return scan


def _with_latlon(scan: _Scan, projector: Any) -> ET.ElementTree:
    """The scanned tree with every node's lat/lon set to what `projector` maps to
    the node's x/y tags (module docstring, step 2)."""
    from lanelet2.core import BasicPoint3d

    assert scan.local_xy is not None
    for node in scan.root.iter("node"):
        node_id = node.get("id")
        if node_id is None or int(node_id) not in scan.local_xy:
            continue
        x, y = scan.local_xy[int(node_id)]
        gps = projector.reverse(BasicPoint3d(x, y, 0.0))
        node.set("lat", repr(float(gps.lat)))
        node.set("lon", repr(float(gps.lon)))
    return ET.ElementTree(scan.root)


def _check_origin(path: Path, scan: _Scan, origin: tuple[float, float]) -> None:
    if scan.local_xy is not None or not scan.latlon:
        return
    lat, lon = np.mean(np.array(list(scan.latlon.values())), axis=0)
    if abs(lat - origin[0]) > FAR_FROM_ORIGIN_DEG or abs(lon - origin[1]) > FAR_FROM_ORIGIN_DEG:
        raise MapFileError(
            f"{path}: the nodes lie around lat {lat:.5f}, lon {lon:.5f}, far from the "
            f"projection origin ({origin[0]:g}, {origin[1]:g}): give the map's origin "
            "(origin_latlon; --origin LAT,LON on the command line)"
        )


def _xy(line: Any) -> FloatArray:
    return np.array([[p.x, p.y] for p in line], dtype=np.float64).reshape(-1, 2)


def _crossing_s(line_xy: FloatArray, centre: FloatArray) -> float | None:
    """Arc length along `centre` where `line_xy` crosses it; where it does not,
    the foot of the line's midpoint when within LINE_REACH_M; else None."""
    s = arc_length_m(centre)
    p, r = centre[:-1], np.diff(centre, axis=0)
    for q, e in zip(line_xy[:-1], np.diff(line_xy, axis=0)):
        denom = r[:, 0] * e[1] - r[:, 1] * e[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((q[0] - p[:, 0]) * e[1] - (q[1] - p[:, 1]) * e[0]) / denom
            u = ((q[0] - p[:, 0]) * r[:, 1] - (q[1] - p[:, 1]) * r[:, 0]) / denom
        hit = np.flatnonzero((np.abs(denom) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1))
        if len(hit):
            k = int(hit[0])
            return float(s[k] + t[k] * np.hypot(*r[k]))
    mid = line_xy.mean(axis=0)
    seg_len2 = np.maximum(np.einsum("sk,sk->s", r, r), 1e-12)
    t = np.clip(np.einsum("sk,sk->s", mid - p, r) / seg_len2, 0.0, 1.0)
    d = np.hypot(*(p + t[:, None] * r - mid).T)
    k = int(np.argmin(d))
    if d[k] > LINE_REACH_M:
        return None
    return float(s[k] + t[k] * np.hypot(*r[k]))


def _boundary_kind(attributes: dict[str, str]) -> str | None:
    kind = attributes.get("type", "")
    if kind in PAINTED_LINES:
        return "dashed" if "dashed" in attributes.get("subtype", "") else "solid"
    return BOUNDARY_KINDS.get(kind)


def read_lanelet_map(
    path: Path | str,
    origin_latlon: tuple[float, float] | None = None,
    speed_limit_mps: float | None = None,
) -> RoadMap:
    """The map in a lanelet2 OSM file (module docstring)."""
    import lanelet2
    from lanelet2.core import AllWayStop, RightOfWay, SpeedLimit, TrafficSign
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector
    from lanelet2.routing import RoutingGraph
    from lanelet2.traffic_rules import Participants

    path = Path(path)
    if speed_limit_mps is not None and not (math.isfinite(speed_limit_mps) and speed_limit_mps > 0):
        raise MapFileError(f"{path}: speed limit {speed_limit_mps!r} m/s is not positive")
    if not path.is_file():
        raise FileNotFoundError(2, "No such file", str(path))
    scan = _scan(path)
    origin = DEFAULT_ORIGIN_LATLON if origin_latlon is None else tuple(origin_latlon)
    if not (len(origin) == 2 and abs(origin[0]) <= 90 and abs(origin[1]) <= 180):
        raise MapFileError(f"{path}: origin {origin!r} is not a (lat, lon) in degrees")
    _check_origin(path, scan, (float(origin[0]), float(origin[1])))
    if scan.local_xy is not None:
        origin = DEFAULT_ORIGIN_LATLON
    try:
        projector = UtmProjector(Origin(float(origin[0]), float(origin[1])))
        if scan.local_xy is None:
            lmap, load_errors = lanelet2.io.loadRobust(str(path), projector)
        else:
            with tempfile.TemporaryDirectory(prefix="hp-lanelet-") as tmp:
                copy = Path(tmp) / path.name
                _with_latlon(scan, projector).write(copy, encoding="utf-8", xml_declaration=True)
                lmap, load_errors = lanelet2.io.loadRobust(str(copy), projector)
    except RuntimeError as exc:
        raise MapFileError(f"{path}: lanelet2 cannot read it ({exc})") from None
    problems = [e.strip().lstrip("- ").strip() for e in load_errors if e.strip()]
    problems = [p for p in problems if not p.lower().startswith("errors ocurred")]
    if problems or load_errors:
        shown = "; ".join(problems[:5]) + (
            f"; ... ({len(problems)} in all)" if len(problems) > 5 else ""
        )
        raise MapFileError(f"{path}: lanelet2: {shown or load_errors[0]}")
    if scan.local_xy is not None:
        projection = "local x/y node tags (metres)"
    else:
        projection = f"UTM, origin lat {origin[0]:g} lon {origin[1]:g}"

    errors: list[str] = []
    regions = Counter(
        ll.attributes["region"] for ll in lmap.laneletLayer if "region" in ll.attributes
    )
    rules_name = f"{TRAFFIC_RULES_LOCATION} vehicle"
    others = sorted(r for r in regions if r.lower() != TRAFFIC_RULES_LOCATION)
    if others:
        rules_name += f" (lanelet2 has no rules for region {', '.join(others)}: German rules used)"
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, Participants.Vehicle
    )

    limits: dict[int, float] = {}
    for ll in lmap.laneletLayer:
        explicit = "speed_limit" in ll.attributes or any(
            isinstance(r, SpeedLimit) for r in ll.regulatoryElements
        )
        if "speed_limit" in ll.attributes and not _SPEED.match(ll.attributes["speed_limit"]):
            raise MapFileError(
                f"{path}: lanelet {ll.id}: speed_limit {ll.attributes['speed_limit']!r} is not a "
                "speed (e.g. '50', '50 km/h', '13.9 m/s', '30 mph')"
            )
        try:
            rule_limit = float(rules.speedLimit(ll).speedLimitMPS)
        except RuntimeError as exc:
            raise MapFileError(f"{path}: lanelet {ll.id}: speed limit: {exc}") from None
        if explicit and not (math.isfinite(rule_limit) and rule_limit > 0):
            raise MapFileError(f"{path}: lanelet {ll.id}: its speed limit is not positive")
        if explicit or speed_limit_mps is None:
            limits[ll.id] = round(rule_limit, 6)
        else:
            limits[ll.id] = float(speed_limit_mps)
    try:
        graph = RoutingGraph(lmap, rules)
    except RuntimeError as exc:
        raise MapFileError(f"{path}: lanelet2 routing graph: {exc}") from None

    ids = {int(ll.id) for ll in lmap.laneletLayer}
    # past every id's magnitude: a reversed lanelet whose negated id is taken (a
    # file mixing ids i and -i, as JOSM leaves one partly uploaded) gets -(i + span)
    span = 10 ** len(str(max(abs(i) for i in ids)))

    def key(ll: Any) -> int:
        i = int(ll.id)
        if not ll.inverted():
            return i
        return -i if -i not in ids else -(i + span if i > 0 else i - span)

    stops: dict[int, list[float]] = {}
    yields: dict[int, list[float]] = {}
    yields_to: dict[int, set[int]] = {}
    all_way: set[int] = set()
    counts: Counter[str] = Counter()
    centres: dict[int, FloatArray] = {}

    def centre(ll: Any) -> FloatArray:
        k = key(ll)
        if k not in centres:
            centres[k] = _xy(ll.centerline)
        return centres[k]

    def at_line(element: str, line: Any, ll: Any) -> float | None:
        s = _crossing_s(_xy(line), centre(ll))
        if s is None:
            errors.append(
                f"{element}: line {line.id} misses lanelet {ll.id} (by more than "
                f"{LINE_REACH_M:g} m): skipped"
            )
        return s

    for element in lmap.regulatoryElementLayer:
        subtype = element.attributes["subtype"] if "subtype" in element.attributes else "?"
        counts[subtype] += 1
        name = f"{subtype} {element.id}"
        if isinstance(element, RightOfWay):
            line = element.stopLine
            over = {key(r) for r in element.rightOfWayLanelets()}
            for ll in element.yieldLanelets():
                s = float(arc_length_m(centre(ll))[-1]) if line is None else at_line(name, line, ll)
                if s is not None:
                    yields.setdefault(key(ll), []).append(s)
                    yields_to.setdefault(key(ll), set()).update(over)
        elif isinstance(element, AllWayStop):
            lanes, lines = element.lanelets(), element.stopLines()
            for k, ll in enumerate(lanes):
                all_way.add(key(ll))
                if not lines:
                    stop_s: float | None = float(arc_length_m(centre(ll))[-1])
                else:
                    line = lines[k] if len(lines) == len(lanes) else lines[0]
                    stop_s = at_line(name, line, ll)
                if stop_s is not None:
                    stops.setdefault(key(ll), []).append(stop_s)
        elif isinstance(element, TrafficSign) and not isinstance(element, SpeedLimit):
            if not _STOP_SIGN.search(element.type() or "") or not element.refLines():
                continue
            for ll in lmap.laneletLayer.findUsages(element):
                for line in element.refLines():
                    s = at_line(name, line, ll)
                    if s is not None:
                        stops.setdefault(key(ll), []).append(s)

    lanelets: dict[int, Lanelet] = {}
    names: Counter[str] = Counter()
    for base in lmap.laneletLayer:
        one_way = rules.isOneWay(base)
        for ll in (base,) if one_way else (base, base.invert()):
            k = key(ll)
            neighbours = [
                graph.left(ll) or graph.adjacentLeft(ll),
                graph.right(ll) or graph.adjacentRight(ll),
            ]
            attributes = {a: ll.attributes[a] for a in ll.attributes.keys()}
            if MAP_NAME_TAG in attributes:
                names[attributes[MAP_NAME_TAG]] += 1
            drivable = bool(rules.canPass(ll))
            limit = limits[base.id] if drivable or limits[base.id] > 0 else math.nan
            lanelets[k] = Lanelet(
                lanelet_id=k,
                centre_m=centre(ll),
                left_m=_xy(ll.leftBound),
                right_m=_xy(ll.rightBound),
                successors=tuple(sorted(key(s) for s in graph.following(ll))) if drivable else (),
                left=None if neighbours[0] is None else key(neighbours[0]),
                right=None if neighbours[1] is None else key(neighbours[1]),
                speed_limit_mps=limit,
                stop_s_m=tuple(sorted(round(s, 4) for s in stops.get(k, []))),
                yield_s_m=tuple(sorted(round(s, 4) for s in yields.get(k, []))),
                yields_to=tuple(sorted(yields_to.get(k, set()))),
                all_way_stop=k in all_way,
                entry=attributes.get(ENTRY_TAG),
                exit=attributes.get(EXIT_TAG),
                subtype=attributes.get("subtype", ""),
                drivable=drivable,
            )
    routes, capped = derive_routes(lanelets, max_routes=MAX_ROUTES)
    if capped:
        errors.append(
            f"routes: enumeration stopped at {len(routes)} routes (cap {MAX_ROUTES}); "
            "the map has more entry -> exit lanelet sequences"
        )
    boundaries = []
    for line in sorted(lmap.lineStringLayer, key=lambda line: line.id):
        if line.id in scan.centrelines or line.id in scan.regulatory_lines:
            continue
        attributes = {a: line.attributes[a] for a in line.attributes.keys()}
        kind = _boundary_kind(attributes)
        if kind is None or len(line) < 2:
            continue
        boundaries.append(Boundary(attributes.get(BOUNDARY_ID_TAG, str(line.id)), kind, _xy(line)))
    info = MapInfo(
        file=str(path),
        projection=projection,
        traffic_rules=rules_name,
        regulatory_elements=dict(sorted(counts.items())),
        errors=tuple(errors),
        routes_capped=capped,
    )
    name = names.most_common(1)[0][0] if names else path.stem
    return RoadMap(name, tuple(boundaries), routes, lanelets, info)
