"""A route prior counted on a site's recordings, saved for the service.

Before a fork the route belief cannot tell an agent's routes apart from its
motion (they share their way so far), so they keep their prior share: uniform
over the candidates unless the belief is given a prior (belief.py). At a real
site that share is its traffic: most cars on an entry may go straight on. A
`RoutePrior` holds the route frequencies counted on recordings of one map
(`count_route_prior`: each track's true route as `routes evaluate` takes it,
the generator's assignment or the map-matched whole track, add-`pseudo_count`
smoothed so that no route is ruled out) together with the routes it was
counted for: each route's id and lanelet sequence. It applies to a map only
if that map has exactly those routes (`mismatch` says why not), so a prior of
one site is never used on another, or on an edited map, by a name that
happens to match.

File (JSON, written atomically):
    {"format": "hybrid-predict route prior", "version": 1, "map": NAME,
     "tracks": N, "pseudo_count": C, "files": [...],
     "routes": [{"id": ROUTE, "lanelets": [...], "p": P}, ...]}
`load` checks every field and names the file and the field that is wrong.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, TypeGuard

from replay.files import atomic_write_text
from replay.maps import RoadMap
from replay.routes.belief import fit_route_prior
from replay.routes.candidates import RouteIndex
from replay.routes.matching import recording_truth
from replay.sources import load_source

PRIOR_FORMAT: Final = "hybrid-predict route prior"
PRIOR_VERSION: Final = 1


class PriorFileError(ValueError):
    """A route prior file that cannot be used: names the file and what is wrong."""


def route_signature(road_map: RoadMap) -> dict[str, tuple[int, ...]]:
    """Route id -> its lanelet sequence (empty for a map without lanelets)."""
    return {rid: tuple(r.lanelet_ids) for rid, r in road_map.routes.items()}


@dataclass(frozen=True)
class RoutePrior:
    """Route frequencies of one map (module docstring). weights: route id ->
    probability (every route of the map, > 0, summing to 1); lanelets: route
    id -> its lanelet sequence; tracks: how many tracks were counted; files:
    the track files they came from; source: the file it was read from."""

    map_name: str
    weights: dict[str, float]
    lanelets: dict[str, tuple[int, ...]]
    tracks: int
    pseudo_count: float
    files: tuple[str, ...] = ()
    source: str = ""

    def mismatch(self, road_map: RoadMap) -> str | None:
        """None if the prior was counted for `road_map`'s routes, else why not."""
        mine, theirs = self.lanelets, route_signature(road_map)
        missing = sorted(set(mine) - set(theirs))
        extra = sorted(set(theirs) - set(mine))
        if missing or extra:
            parts = [f"the map has {len(theirs)} routes, the prior {len(mine)}"]
            if extra:
                parts.append(f"{len(extra)} of the map's are not in the prior (e.g. {extra[:2]})")
            if missing:
                parts.append(
                    f"{len(missing)} of the prior's are not on the map (e.g. {missing[:2]})"
                )
            return "; ".join(parts)
        moved = sorted(rid for rid in mine if mine[rid] != theirs[rid])
        if moved:
            return f"{len(moved)} routes run through other lanelets on the map (e.g. {moved[:2]})"
        return None

    def describe(self) -> str:
        where = f", {self.source}" if self.source else ""
        return f"route prior of {self.map_name} ({self.tracks} tracks{where})"

    def to_json(self) -> dict[str, Any]:
        return {
            "format": PRIOR_FORMAT,
            "version": PRIOR_VERSION,
            "map": self.map_name,
            "tracks": self.tracks,
            "pseudo_count": self.pseudo_count,
            "files": list(self.files),
            "routes": [
                {"id": rid, "lanelets": list(self.lanelets[rid]), "p": round(p, 6)}
                for rid, p in self.weights.items()
            ],
        }

    def save(self, path: Path | str) -> None:
        """Written atomically, one route per line."""
        doc = self.to_json()
        routes = ",\n".join("  " + json.dumps(r) for r in doc.pop("routes"))
        head = json.dumps(doc, indent=1)[:-2]  # without the closing brace
        atomic_write_text(path, f'{head},\n "routes": [\n{routes}\n ]\n}}\n')

    @classmethod
    def from_json(cls, doc: Any, source: str) -> RoutePrior:
        def bad(what: str) -> PriorFileError:
            return PriorFileError(f"{source}: {what}")

        if not isinstance(doc, dict) or doc.get("format") != PRIOR_FORMAT:
            raise bad(f'not a route prior (no "format": "{PRIOR_FORMAT}")')
        if doc.get("version") != PRIOR_VERSION:
            raise bad(f"version {doc.get('version')!r}; this reader reads {PRIOR_VERSION}")
        name, tracks, pseudo = doc.get("map"), doc.get("tracks"), doc.get("pseudo_count")
        if not isinstance(name, str):
            raise bad('"map" must be the map\'s name, a string')
        if not isinstance(tracks, int) or isinstance(tracks, bool) or tracks < 0:
            raise bad(f'"tracks" must be a count >= 0, got {tracks!r}')
        if not _finite_number(pseudo) or not pseudo >= 0:
            raise bad(f'"pseudo_count" must be a number >= 0, got {pseudo!r}')
        files = doc.get("files", [])
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            raise bad('"files" must be a list of file names')
        routes = doc.get("routes")
        if not isinstance(routes, list) or not routes:
            raise bad('"routes" must be a non-empty list')
        weights: dict[str, float] = {}
        lanelets: dict[str, tuple[int, ...]] = {}
        for i, route in enumerate(routes):
            where = f"routes[{i}]"
            if not isinstance(route, dict):
                raise bad(f"{where} must be an object")
            rid, ids, p = route.get("id"), route.get("lanelets", []), route.get("p")
            if not isinstance(rid, str) or rid in weights:
                raise bad(f'{where}: "id" must be a route id, once ({rid!r})')
            if not isinstance(ids, list) or not all(
                isinstance(v, int) and not isinstance(v, bool) for v in ids
            ):
                raise bad(f'{where} ({rid}): "lanelets" must be a list of lanelet ids')
            if not _finite_number(p) or not p > 0:
                raise bad(f'{where} ({rid}): "p" must be a probability > 0, got {p!r}')
            weights[rid], lanelets[rid] = float(p), tuple(ids)
        total = sum(weights.values())
        if abs(total - 1.0) > 1e-3:
            raise bad(f'the routes\' "p" sum to {total:.6f}, not 1')
        weights = {rid: p / total for rid, p in weights.items()}
        return cls(name, weights, lanelets, tracks, float(pseudo), tuple(files), source)

    @classmethod
    def load(cls, path: Path | str) -> RoutePrior:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise PriorFileError(f"{path}: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise PriorFileError(f"{path}: not a text file") from None
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise PriorFileError(f"{path}: not JSON: {exc}") from None
        return cls.from_json(doc, str(path))


def _finite_number(value: Any) -> TypeGuard[float]:
    return (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def count_route_prior(
    road_map: RoadMap, track_files: Sequence[Path | str], pseudo_count: float = 1.0
) -> RoutePrior:
    """The route frequencies of `track_files` (recordings of `road_map`), each
    track's true route as `routes evaluate` takes it (module docstring)."""
    if not pseudo_count > 0:
        raise ValueError(f"pseudo_count must be > 0 (no route ruled out), got {pseudo_count}")
    index = RouteIndex(road_map)
    observed: list[str] = []
    for path in track_files:
        source = load_source(Path(path))
        truth, _ = recording_truth(source.recording, source.routes, index)
        observed += truth.values()
    weights, counted = fit_route_prior(index.route_ids, observed, pseudo_count), len(observed)
    if counted == 0:
        raise ValueError(
            f"no vehicle track of {', '.join(str(p) for p in track_files)} follows a route "
            f"of map {road_map.name} (none assigned to one, none matched): are they its "
            "recordings?"
        )
    return RoutePrior(
        road_map.name,
        weights,
        route_signature(road_map),
        counted,
        float(pseudo_count),
        tuple(str(p) for p in track_files),
    )


def prior_for(road_map: RoadMap, priors: Sequence[RoutePrior]) -> RoutePrior | None:
    """The first of `priors` counted for `road_map`'s routes, or None."""
    return next((p for p in priors if p.mismatch(road_map) is None), None)
