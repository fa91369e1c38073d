"""lanelet2 OSM maps: the reader on hand-written fixtures (tests/fixtures/lanelet/),
every bad map refused with the element named, the generator's three maps
written and read back, the route derivation's rules and `hybrid-predict map
inspect`.

The fixture `branch.osm` (lat/lon, UTM at origin 0, 0, as INTERACTION's maps)
and its twin `branch_xy.osm` (the same nodes as local x/y tags):

    lanelet 100  x 1000 -> 1040 along y = 1000, speed_limit element 200 (de274-30)
    lanelet 101  x 1040 -> 1080, speed_limit tag "40" (km/h); 103 on its left
    lanelet 102  a branch off 100 to the south, all-way stop 400 (stop line 40)
    lanelet 103  the lane left of 101 (dashed way 12 between), speed_limit
                 "25 mph", a stop sign 500 (de206) with its ref_line 50
    lanelet 104  a slip road that joins where 100 ends (nonurban, no limit),
                 yields to 100 by right_of_way 300 at ref_line 30
    lanelet 106  a crosswalk over 101 (not drivable, both ways)
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

import service.cli
from replay.arrays import FloatArray
from replay.geometry import arc_length_m
from replay.lanelet import read as lanelet_read
from replay.lanelet.derive import derive_routes, lanelet_sequences
from replay.lanelet.read import read_lanelet_map
from replay.lanelet.write import write_lanelet_map
from replay.maps import Lanelet, MapFileError, RoadMap, load_map, save_map
from replay.synth.maps_builtin import MAP_NAMES, build_map, drawn_map
from service.cli import main

FIXTURES = Path(__file__).parent / "fixtures" / "lanelet"
BRANCH = FIXTURES / "branch.osm"
BRANCH_XY = FIXTURES / "branch_xy.osm"
KMH = 1 / 3.6


def _deviation_m(a: FloatArray, b: FloatArray) -> float:
    """Largest distance from a vertex of either polyline to the other polyline."""

    def one_way(p: FloatArray, q: FloatArray) -> float:
        ab = np.diff(q, axis=0)
        t = np.clip(
            np.einsum("psk,sk->ps", p[:, None] - q[None, :-1], ab) / np.einsum("sk,sk->s", ab, ab),
            0.0,
            1.0,
        )
        foot = q[None, :-1] + t[..., None] * ab[None]
        return float(np.hypot(*(foot - p[:, None]).transpose(2, 0, 1)).min(axis=1).max())

    return max(one_way(a, b), one_way(b, a))


@pytest.fixture(scope="module")
def branch() -> RoadMap:
    return read_lanelet_map(BRANCH)


# ---- the reader on the fixture ----------------------------------------------------


def test_the_fixture_reads_as_lanelets_with_their_links(branch: RoadMap) -> None:
    assert branch.name == "branch"
    assert set(branch.lanelets) == {100, 101, 102, 103, 104, 106, -106}
    ll = branch.lanelets
    assert ll[100].successors == (101, 102) and ll[104].successors == (101, 102)
    assert ll[101].successors == () and ll[102].successors == ()
    assert (ll[101].left, ll[103].right) == (103, 101)  # the dashed way 12 between them
    assert ll[100].left is None and ll[100].right is None
    np.testing.assert_allclose(ll[100].centre_m[[0, -1]], [[1000, 1000], [1040, 1000]], atol=1e-5)
    np.testing.assert_allclose(
        ll[101].left_m[[0, -1]], [[1040, 1001.75], [1080, 1001.75]], atol=1e-5
    )
    assert not ll[106].drivable and not ll[-106].drivable and ll[106].subtype == "crosswalk"
    np.testing.assert_allclose(ll[-106].centre_m, ll[106].centre_m[::-1])
    assert branch.info is not None and branch.info.projection.startswith("UTM")
    assert branch.info.errors == ()


def test_routes_are_every_entry_exit_sequence_with_stops_yields_and_limits(
    branch: RoadMap,
) -> None:
    routes = branch.routes
    assert {rid: r.lanelet_ids for rid, r in routes.items()} == {
        "100->101": (100, 101),
        "100->102": (100, 102),
        "103->103": (103,),
        "104->101": (104, 101),
        "104->102": (104, 102),
    }
    r = routes["100->102"]
    # one centreline: 100's, then 102's without the shared vertex
    assert (
        len(r.xy_m) == len(branch.lanelets[100].centre_m) + len(branch.lanelets[102].centre_m) - 1
    )
    start_102 = float(arc_length_m(branch.lanelets[100].centre_m)[-1])
    (stop,) = r.stop_s_m
    assert stop == pytest.approx(start_102 + branch.lanelets[102].stop_s_m[0], abs=1e-3)
    # per-vertex limits: each lanelet's, the lower one at the shared vertex
    n100 = len(branch.lanelets[100].centre_m)
    assert np.allclose(r.speed_limit_mps[: n100 - 1], 30 * KMH)
    assert r.speed_limit_mps[n100 - 1] == pytest.approx(30 * KMH)
    assert np.allclose(r.speed_limit_mps[n100:], 50 * KMH)
    assert routes["104->101"].yield_s_m == branch.lanelets[104].yield_s_m
    assert routes["103->103"].stop_s_m == branch.lanelets[103].stop_s_m


def test_speed_limits_come_from_elements_tags_rules_or_the_argument(branch: RoadMap) -> None:
    ll = branch.lanelets
    assert ll[100].speed_limit_mps == pytest.approx(30 * KMH, abs=1e-5)  # element 200, de274-30
    assert ll[101].speed_limit_mps == pytest.approx(40 * KMH, abs=1e-5)  # tag "40" (km/h)
    assert ll[103].speed_limit_mps == pytest.approx(25 * 0.44704, abs=1e-5)  # tag "25 mph"
    assert ll[102].speed_limit_mps == pytest.approx(50 * KMH, abs=1e-5)  # German urban default
    assert ll[104].speed_limit_mps == pytest.approx(100 * KMH, abs=1e-5)  # nonurban default
    assert np.isnan(ll[106].speed_limit_mps)  # a crosswalk: vehicles may not drive there
    given = read_lanelet_map(BRANCH, speed_limit_mps=9.0).lanelets
    assert given[102].speed_limit_mps == given[104].speed_limit_mps == 9.0  # named none
    assert given[100].speed_limit_mps == pytest.approx(30 * KMH, abs=1e-5)  # named one


def test_regulatory_elements_give_stops_yields_and_the_all_way_stop(branch: RoadMap) -> None:
    assert branch.info is not None
    assert branch.info.regulatory_elements == {
        "all_way_stop": 1, "right_of_way": 1, "speed_limit": 1, "traffic_sign": 1
    }  # fmt: skip
    ll = branch.lanelets
    # right_of_way 300: 104 yields to 100 where ref_line 30 (x about 1035.1) crosses it
    (yield_s,) = ll[104].yield_s_m
    assert ll[104].yields_to == (100,)
    s104 = arc_length_m(ll[104].centre_m)
    assert np.interp(yield_s, s104, ll[104].centre_m[:, 0]) == pytest.approx(1035.1, abs=0.2)
    # all_way_stop 400: 102 stops at stop line 40 (y = 987)
    (stop_s,) = ll[102].stop_s_m
    assert ll[102].all_way_stop and not ll[100].all_way_stop
    s102 = arc_length_m(ll[102].centre_m)
    assert np.interp(stop_s, s102, ll[102].centre_m[:, 1]) == pytest.approx(987.0, abs=1e-3)
    # traffic_sign 500 (de206, a stop sign): 103 stops at its ref_line 50 (x = 1075)
    assert ll[103].stop_s_m == (35.0,) and not ll[103].all_way_stop
    assert ll[101].stop_s_m == ll[101].yield_s_m == ()


def test_a_map_with_local_xy_tags_reads_in_those_metres(branch: RoadMap) -> None:
    local = read_lanelet_map(BRANCH_XY)
    assert local.info is not None and local.info.projection.startswith("local x/y")
    assert set(local.routes) == set(branch.routes)
    for lanelet_id, ll in branch.lanelets.items():
        other = local.lanelets[lanelet_id]
        np.testing.assert_allclose(other.centre_m, ll.centre_m, atol=1e-5)
        np.testing.assert_allclose(other.left_m, ll.left_m, atol=1e-5)
        assert other.successors == ll.successors
        assert other.stop_s_m == pytest.approx(ll.stop_s_m, abs=1e-4)
    # the tags win whatever origin is asked for
    moved = read_lanelet_map(BRANCH_XY, origin_latlon=(48.0, 8.0))
    np.testing.assert_allclose(moved.lanelets[100].centre_m, local.lanelets[100].centre_m)


def test_another_origin_projects_the_nodes_around_it() -> None:
    # the fixture's lat/lon seen from an origin 0.01 degrees north: about 1.1 km south
    near = read_lanelet_map(BRANCH, origin_latlon=(0.01, 0.0))
    y = near.lanelets[100].centre_m[:, 1]
    assert -200.0 < y.mean() < -50.0


# ---- bad maps ---------------------------------------------------------------------


def _variant(tmp_path: Path, old: str, new: str, source: Path = BRANCH) -> Path:
    text = source.read_text()
    assert old in text, old
    out = tmp_path / f"bad_{source.name}"
    out.write_text(text.replace(old, new, 1))
    return out


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('<member type="way" ref="12" role="left"/>', '<member type="way" ref="99" role="left"/>',
         r"relation 101 \(lanelet\): references missing way 99"),
        ('<way id="13" visible="true" version="1">\n    <nd ref="5"/>',
         '<way id="13" visible="true" version="1">\n    <nd ref="77"/>',
         "way 13: references missing node 77"),
        ('<member type="relation" ref="300" role="regulatory_element"/>',
         '<member type="relation" ref="301" role="regulatory_element"/>',
         "relation 100 .*missing relation 301"),
        ('<member type="way" ref="16" role="right"/>', "", "lanelet 102: has 0 right ways"),
        ('<node id="7" visible="true" version="1" lat=', '<node id="7" la=',
         "node 7: no numeric lat and lon"),
        ('<node id="8" ', '<node id="7" ', "duplicate node id 7"),
        ('<tag k="speed_limit" v="40"/>', '<tag k="speed_limit" v="fast"/>',
         "lanelet 101: speed_limit 'fast' is not a speed"),
        ('<tag k="speed_limit" v="40"/>', '<tag k="speed_limit" v="0"/>',
         "lanelet 101: its speed limit is not positive"),
        ('<tag k="subtype" v="all_way_stop"/>', '<tag k="subtype" v="flying_saucer"/>',
         "400.*flying_saucer"),
    ],
    ids=["missing-way", "missing-node", "missing-element", "no-right-way", "no-latlon",
         "duplicate-id", "bad-speed-tag", "zero-speed", "unknown-element"],
)  # fmt: skip
def test_a_bad_map_is_refused_naming_the_file_and_element(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    bad = _variant(tmp_path, old, new)
    with pytest.raises(MapFileError, match=message) as caught:
        read_lanelet_map(bad)
    assert str(bad) in str(caught.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("this is no XML\n", "not XML"),
        ('<?xml version="1.0"?>\n<gpx version="1.1"><trk/></gpx>\n', "not an OSM map .*<gpx>"),
        ('<?xml version="1.0"?>\n<osm version="0.6"></osm>\n', "no lanelets"),
        ('<?xml version="1.0"?>\n<osm version="0.6">\n  <node id="1" lat="0.0" lon="0.0"/>\n'
         '</osm>\n', "no lanelets"),
    ],
    ids=["not-xml", "not-osm", "empty", "points-only"],
)  # fmt: skip
def test_a_file_that_is_no_lanelet_map_is_refused(tmp_path: Path, text: str, message: str) -> None:
    bad = tmp_path / "map.osm"
    bad.write_text(text)
    with pytest.raises(MapFileError, match=message):
        read_lanelet_map(bad)


def test_a_local_xy_map_needs_the_tags_on_every_node(tmp_path: Path) -> None:
    node_9 = '<node id="9" visible="true" version="1">\n    <tag k="x" v="1052"/>\n'
    bad = _variant(tmp_path, node_9 + '    <tag k="y" v="996"/>', node_9, BRANCH_XY)
    with pytest.raises(MapFileError, match="node 9: no numeric x and y tags"):
        read_lanelet_map(bad)


def test_a_map_far_from_the_origin_asks_for_one(tmp_path: Path) -> None:
    text = BRANCH.read_text()
    far = tmp_path / "far.osm"
    # the same nodes near 49 N, 8 E: UTM zone 31 at (0, 0) cannot project them
    far.write_text(text.replace('lat="0.00', 'lat="49.00').replace('lon="0.00', 'lon="8.00'))
    with pytest.raises(MapFileError, match="origin_latlon; --origin"):
        read_lanelet_map(far)
    assert read_lanelet_map(far, origin_latlon=(49.0, 8.0)).routes.keys() == {
        "100->101", "100->102", "103->103", "104->101", "104->102"
    }  # fmt: skip


def test_a_stop_line_that_misses_its_lanelet_is_listed_not_fatal(tmp_path: Path) -> None:
    # move stop line 40's nodes 21 and 22 (y = 987) 40 m away from lanelet 102
    bad = _variant(
        tmp_path,
        '<node id="21" visible="true" version="1" lat="0.0089',
        '<node id="21" visible="true" version="1" lat="0.0093',
    )
    text = bad.read_text().replace(
        '<node id="22" visible="true" version="1" lat="0.0089',
        '<node id="22" visible="true" version="1" lat="0.0093',
    )
    bad.write_text(text)
    road_map = read_lanelet_map(bad)
    assert road_map.lanelets[102].stop_s_m == ()
    assert road_map.info is not None
    assert any("all_way_stop 400" in e and "lanelet 102" in e for e in road_map.info.errors)


def test_the_route_cap_is_said(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lanelet_read, "MAX_ROUTES", 2)
    road_map = read_lanelet_map(BRANCH)
    assert len(road_map.routes) == 2
    assert road_map.info is not None and road_map.info.routes_capped
    assert any("stopped at 2 routes" in e for e in road_map.info.errors)


def _josm(text: str) -> str:
    """The fixture as JOSM writes files it has not uploaded: single quotes,
    action='modify', every id negative."""
    text = re.sub(r'(id|ref)="(\d+)"', r"\1='-\2'", text)
    text = text.replace(' visible="true" version="1"', " action='modify' visible='true'")
    return text.replace('"', "'")


def test_a_josm_file_with_negative_ids_reads_as_the_same_map(
    tmp_path: Path, branch: RoadMap
) -> None:
    path = tmp_path / "branch_josm.osm"
    path.write_text(_josm(BRANCH.read_text()))
    josm = read_lanelet_map(path)
    assert set(josm.lanelets) == {-i for i in branch.lanelets}
    for i, ll in branch.lanelets.items():
        twin = josm.lanelets[-i]
        np.testing.assert_allclose(twin.centre_m, ll.centre_m, atol=1e-6)
        assert twin.successors == tuple(sorted(-s for s in ll.successors))
        assert (twin.stop_s_m, twin.yield_s_m) == (ll.stop_s_m, ll.yield_s_m)
        assert twin.yields_to == tuple(sorted(-s for s in ll.yields_to))
        assert twin.speed_limit_mps == pytest.approx(ll.speed_limit_mps, nan_ok=True)
    assert len(josm.routes) == len(branch.routes)


def test_a_reversed_lanelet_never_takes_the_id_of_another(tmp_path: Path, branch: RoadMap) -> None:
    # crosswalk 106 (both ways) renamed -100: its reverse must not replace lanelet 100
    text = BRANCH.read_text().replace('<relation id="106"', '<relation id="-100"')
    path = tmp_path / "mixed_ids.osm"
    path.write_text(text)
    mixed = read_lanelet_map(path)
    assert len(mixed.lanelets) == len(branch.lanelets)
    np.testing.assert_allclose(mixed.lanelets[100].centre_m, branch.lanelets[100].centre_m)
    assert mixed.lanelets[100].drivable and not mixed.lanelets[-100].drivable
    (reverse,) = set(mixed.lanelets) - set(branch.lanelets) - {-100}
    assert abs(reverse) > 106  # past every id of the file
    np.testing.assert_allclose(mixed.lanelets[reverse].centre_m, branch.lanelets[-106].centre_m)
    assert len(mixed.routes) == len(branch.routes)


# ---- the route derivation ---------------------------------------------------------


def _lane(
    lanelet_id: int, a: tuple[float, float], b: tuple[float, float], nexts: tuple[int, ...]
) -> Lanelet:
    xy = np.array([a, b], dtype=np.float64)
    return Lanelet(lanelet_id, xy, xy + [0, 1.75], xy - [0, 1.75], nexts, speed_limit_mps=10.0)


def test_a_ring_is_never_lapped() -> None:
    # entry 1 joins ring 10 -> 11 -> 12 -> 13 -> 10 at 10's start, exit 2 leaves at 12's end
    lanelets = {
        1: _lane(1, (-10, 0), (0, 0), (10,)),
        10: _lane(10, (0, 0), (10, 0), (11,)),
        11: _lane(11, (10, 0), (10, 10), (12,)),
        12: _lane(12, (10, 10), (0, 10), (13, 2)),
        13: _lane(13, (0, 10), (0, 0), (10,)),
        2: _lane(2, (0, 10), (-10, 10), ()),
    }
    sequences, capped = lanelet_sequences(lanelets)
    assert sequences == [(1, 10, 11, 12, 2)] and not capped
    # an exit that leaves at the junction the entry joins: never that junction twice
    lanelets[13] = _lane(13, (0, 10), (0, 0), (10, 3))
    lanelets[3] = _lane(3, (0, 0), (0, -10), ())
    assert lanelet_sequences(lanelets)[0] == [(1, 10, 11, 12, 2)]
    # an exit that leaves before the entry joins: the U-turn is a route
    lanelets[13] = _lane(13, (0, 10), (0, 5), (14, 3))
    lanelets[14] = _lane(14, (0, 5), (0, 0), (10,))
    lanelets[3] = _lane(3, (0, 5), (-10, 5), ())
    routes, _ = derive_routes(lanelets)
    assert {rid: r.lanelet_ids for rid, r in routes.items()} == {
        "1->2": (1, 10, 11, 12, 2), "1->3": (1, 10, 11, 12, 13, 3)
    }  # fmt: skip


def test_sequences_joining_one_entry_to_one_exit_get_numbered_ids() -> None:
    lanelets = {
        1: _lane(1, (0, 0), (10, 0), (2, 3)),
        2: _lane(2, (10, 0), (20, 0), (4,)),
        3: _lane(3, (10, 0), (20, 5), (4,)),
        4: _lane(4, (20, 0), (30, 0), ()),
    }
    routes, _ = derive_routes(lanelets)
    assert {rid: r.lanelet_ids for rid, r in routes.items()} == {
        "1->4": (1, 2, 4), "1->4.2": (1, 3, 4)
    }  # fmt: skip
    assert derive_routes(lanelets, max_routes=1)[1]


# ---- the generator's maps ---------------------------------------------------------


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[RoadMap, Path]]:
    out = tmp_path_factory.mktemp("lanelet-maps")
    maps = {}
    for name in MAP_NAMES:
        road_map = build_map(name)
        write_lanelet_map(road_map, out / f"{name}.osm")
        maps[name] = (road_map, out / f"{name}.osm")
    return maps


@pytest.mark.parametrize("name", MAP_NAMES)
def test_a_generated_map_reads_back_as_itself(
    name: str, written: dict[str, tuple[RoadMap, Path]]
) -> None:
    built, path = written[name]
    back = load_map(path)
    assert back.name == name
    assert set(back.routes) == set(built.routes)
    assert set(back.lanelets) == set(built.lanelets)
    for route_id, route in built.routes.items():
        r = back.routes[route_id]
        assert (r.entry, r.exit, r.lanelet_ids) == (route.entry, route.exit, route.lanelet_ids)
        assert _deviation_m(r.xy_m, route.xy_m) < 1e-4, route_id
        np.testing.assert_allclose(r.speed_limit_mps, route.speed_limit_mps, atol=1e-6)
        np.testing.assert_allclose(r.stop_s_m, route.stop_s_m, atol=1e-3)
        np.testing.assert_allclose(r.yield_s_m, route.yield_s_m, atol=1e-3)
    for lanelet_id, ll in built.lanelets.items():
        other = back.lanelets[lanelet_id]
        assert other.successors == ll.successors and other.yields_to == ll.yields_to
        assert (other.entry, other.exit, other.all_way_stop) == (ll.entry, ll.exit, ll.all_way_stop)
    assert [b.boundary_id for b in back.boundaries] == [b.boundary_id for b in built.boundaries]


@pytest.mark.parametrize("name", MAP_NAMES)
def test_the_lanelet_routes_stay_within_centimetres_of_the_drawn_ones(
    name: str, written: dict[str, tuple[RoadMap, Path]]
) -> None:
    """What the lanelets cost against the routes as drawn: the centrelines within
    2 cm (the sharing tolerance), the same limits except within a metre of a
    change, the same stop lines and yield points."""
    drawn = drawn_map(name)
    back = load_map(written[name][1])
    assert list(drawn.routes) == list(written[name][0].routes)
    for route_id, route in drawn.routes.items():
        r = back.routes[route_id]
        assert _deviation_m(r.xy_m, route.xy_m) < 0.025, route_id
        assert r.length_m == pytest.approx(route.length_m, abs=0.05)
        np.testing.assert_allclose(r.stop_s_m, route.stop_s_m, atol=0.5)
        np.testing.assert_allclose(r.yield_s_m, route.yield_s_m, atol=0.5)
        s = arc_length_m(route.xy_m)
        nearest = np.argmin(
            np.hypot(*(route.xy_m[:, None] - r.xy_m[None]).transpose(2, 0, 1)), axis=1
        )
        changes = s[1:][np.diff(route.speed_limit_mps) != 0]
        far = np.all(np.abs(s[:, None] - changes[None]) > 1.0, axis=1) if len(changes) else True
        assert np.all((r.speed_limit_mps[nearest] == route.speed_limit_mps) | ~far), route_id
        assert set(np.unique(r.speed_limit_mps)) == set(np.unique(route.speed_limit_mps))


def test_the_generated_maps_carry_their_rules_as_regulatory_elements(
    written: dict[str, tuple[RoadMap, Path]],
) -> None:
    info = {name: load_map(path).info for name, (_, path) in written.items()}
    assert info["roundabout"] is not None and info["intersection"] is not None
    assert info["merge"] is not None
    assert info["roundabout"].regulatory_elements == {"right_of_way": 4}  # one per entry
    assert info["intersection"].regulatory_elements == {"all_way_stop": 1}
    assert info["merge"].regulatory_elements == {"right_of_way": 1}  # the ramp
    intersection = load_map(written["intersection"][1])
    stopping = [ll for ll in intersection.lanelets.values() if ll.stop_s_m]
    assert stopping and all(ll.all_way_stop for ll in stopping)
    assert all(len(r.stop_s_m) == 1 for r in intersection.routes.values())
    merge = load_map(written["merge"][1])
    (ramp_yield,) = [ll for ll in merge.lanelets.values() if ll.yield_s_m]
    (main,) = ramp_yield.yields_to
    assert "west_right->east_right" in [
        rid for rid, r in merge.routes.items() if main in r.lanelet_ids
    ]
    assert all(ll.speed_limit_mps in (11.0, 13.0) for ll in merge.lanelets.values())


def test_the_writer_is_deterministic_and_atomic(
    written: dict[str, tuple[RoadMap, Path]], tmp_path: Path
) -> None:
    built, path = written["merge"]
    again = tmp_path / "merge.osm"
    write_lanelet_map(built, again)
    assert again.read_bytes() == path.read_bytes()
    assert [p.name for p in tmp_path.iterdir()] == ["merge.osm"]  # no temporary left
    assert b'generator="lanelet2"' in again.read_bytes()[:200]


def test_a_stop_outside_an_all_way_stop_is_written_as_a_stop_sign(
    written: dict[str, tuple[RoadMap, Path]], tmp_path: Path
) -> None:
    built = written["merge"][0]
    left = next(ll for ll in built.lanelets.values() if ll.entry == "west_left")
    lanelets = dict(built.lanelets)
    lanelets[left.lanelet_id] = dataclasses.replace(left, stop_s_m=(100.0,))
    write_lanelet_map(dataclasses.replace(built, lanelets=lanelets), tmp_path / "stop.osm")
    back = load_map(tmp_path / "stop.osm")
    assert back.info is not None and back.info.regulatory_elements["traffic_sign"] == 1
    assert back.lanelets[left.lanelet_id].stop_s_m == pytest.approx((100.0,), abs=1e-3)
    assert not back.lanelets[left.lanelet_id].all_way_stop
    assert back.routes["west_left->east_left"].stop_s_m == pytest.approx((100.0,), abs=1e-3)


def test_a_map_with_lanelets_round_trips_through_json(
    written: dict[str, tuple[RoadMap, Path]], tmp_path: Path, branch: RoadMap
) -> None:
    for road_map in (load_map(written["roundabout"][1]), branch):
        save_map(road_map, tmp_path / "map.json")
        back = load_map(tmp_path / "map.json")
        assert back.to_json() == road_map.to_json()
        assert set(back.lanelets) == set(road_map.lanelets)
        assert next(iter(back.routes.values())).lanelet_ids
    doc = branch.to_json()
    doc["lanelets"][0]["successors"] = [12345]
    with pytest.raises(MapFileError, match="names missing lanelet 12345"):
        RoadMap.from_json(doc, "doc")
    with pytest.raises(MapFileError, match="unknown map format"):
        load_map(tmp_path / "map.yaml")


# ---- hybrid-predict map inspect ---------------------------------------------------


@pytest.fixture()
def only_map_commands(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(service.cli, "COMMAND_MODULES", ("service.commands.map",))


@pytest.mark.usefixtures("only_map_commands")
def test_inspect_counts_a_generated_map(
    written: dict[str, tuple[RoadMap, Path]], capsys: pytest.CaptureFixture[str]
) -> None:
    built, path = written["roundabout"]
    assert main(["map", "inspect", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == [
        "file", "lanelets", "routes", "regulatory_elements", "speed_limits_mps", "bounds_m",
        "errors",
    ]  # fmt: skip
    assert out["lanelets"] == len(built.lanelets) and out["routes"] == len(built.routes) == 16
    assert out["regulatory_elements"] == {"right_of_way": 4}
    assert out["speed_limits_mps"] == sorted({ll.speed_limit_mps for ll in built.lanelets.values()})
    assert out["speed_limits_mps"] == [8.0, 11.0] and out["errors"] == []
    xmin, ymin, xmax, ymax = out["bounds_m"]
    every = np.concatenate([r.xy_m for r in built.routes.values()])
    assert xmin <= every[:, 0].min() and xmax >= every[:, 0].max()
    assert ymin <= every[:, 1].min() and ymax >= every[:, 1].max()


@pytest.mark.usefixtures("only_map_commands")
def test_inspect_takes_a_speed_limit_and_an_origin(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["map", "inspect", str(BRANCH), "--speed-limit", "9"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["lanelets"] == 7 and out["routes"] == 5
    assert out["speed_limits_mps"] == [
        round(v, 4) for v in sorted({30 * KMH, 40 * KMH, 9.0, 25 * 0.44704})
    ]
    assert main(["map", "inspect", str(BRANCH), "--origin", "0.01,0"]) == 0
    assert json.loads(capsys.readouterr().out)["bounds_m"][1] < -100


@pytest.mark.usefixtures("only_map_commands")
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--origin", "north"], "--origin 'north'"),
        (["--origin", "91,0"], "--origin '91,0'"),
        (["--speed-limit", "-1"], "--speed-limit must be a road's speed limit"),
        (["--speed-limit", "1e9"], "0 < MPS <= 70 m/s"),  # a unit slip, not a road
    ],
    ids=["origin-text", "origin-range", "speed-limit", "speed-limit-huge"],
)
def test_inspect_rejects_bad_arguments(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["map", "inspect", str(BRANCH), *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.usefixtures("only_map_commands")
def test_inspect_of_a_bad_map_says_why_and_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _variant(
        tmp_path,
        '<member type="way" ref="12" role="left"/>',
        '<member type="way" ref="99" role="left"/>',
    )
    assert main(["map", "inspect", str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "hybrid-predict map: error:" in captured.err and "missing way 99" in captured.err
    assert main(["map", "inspect", str(tmp_path / "none.osm")]) == 2
    assert "cannot read it" in capsys.readouterr().err
