"""The wire schema: round trips, every rejection with its reason and field, and
decoding arbitrary input never raising anything but WireError."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from replay.maps import Boundary, RoadMap, Route
from replay.stream.wire import (
    MAX_AGENTS,
    MAX_MESSAGE_BYTES,
    REASONS,
    WIRE_VERSION,
    MapFrame,
    ObsFrame,
    PredFrame,
    PredModes,
    TruthFrame,
    WireError,
    check_name,
    check_prefix,
    decode_map,
    decode_obs,
    decode_pred,
    decode_truth,
    encode_map,
    encode_obs,
    encode_pred,
    encode_truth,
    keys,
    scene_of,
    scene_wildcard,
    status_key,
)
from replay.types import AgentType, Source

RNG = np.random.default_rng(7)


def make_obs(n: int = 3, frame: int = 12) -> ObsFrame:
    return ObsFrame(
        scene="round-0",
        frame=frame,
        t_data_ms=100 * frame,
        t_send_ns=1_700_000_000_000_000_000,
        ids=tuple(range(10, 10 + n)),
        agent_types=tuple(
            [AgentType.CAR, AgentType.TRUCK, AgentType.PEDESTRIAN][i % 3] for i in range(n)
        ),
        xy_m=RNG.normal(1000.0, 50.0, (n, 2)).astype(np.float32),
        velocity_mps=RNG.normal(0.0, 5.0, (n, 2)).astype(np.float32),
        yaw_rad=RNG.uniform(-3, 3, n).astype(np.float32),
        length_m=np.full(n, 4.5, np.float32),
        width_m=np.full(n, 1.8, np.float32),
        routes=tuple("east->north" if i % 2 else None for i in range(n)),
    )


def make_truth(n: int = 3) -> TruthFrame:
    valid = np.ones((n, 30), bool)
    valid[0, 20:] = False
    xy = RNG.normal(0, 10, (n, 30, 2)).astype(np.float32)
    xy[~valid] = 0
    return TruthFrame("round-0", 12, tuple(range(n)), xy, valid)


def make_pred(n: int = 3) -> PredFrame:
    return PredFrame(
        scene="round-0",
        frame=12,
        t_send_ns=5,
        t_recv_ns=6,
        t_pub_ns=7,
        ids=tuple(range(n)),
        sources=tuple([Source.E2E, Source.PLAN, Source.CV][i % 3] for i in range(n)),
        mean_xy_m=RNG.normal(0, 10, (n, 30, 2)).astype(np.float32),
        std_xy_m=RNG.uniform(0, 2, (n, 30, 2)).astype(np.float32),
        score=RNG.normal(0, 1, n).astype(np.float32),
        switched=tuple(i == 1 for i in range(n)),
        since_frame=tuple(min(i, 12) for i in range(n)),
        stages_ms={"lstm": 1.5, "planner": 3.25},
        routes=tuple(["east->north", None, "west->south"][i % 3] for i in range(n)),
        route_p=np.array([[0.75, np.nan, 1.0][i % 3] for i in range(n)], np.float32),
        tail=RNG.uniform(0, 0.4, (n, 30)).astype(np.float32),
        way_p=np.array([[0.75, np.nan, 1.0][i % 3] for i in range(n)], np.float32),
        modes=PredModes(
            rows=(0, 0, n - 1),
            routes=("east->west", "east->south", "west->east"),
            p=np.array([0.15, 0.1, 0.05], np.float32),
            mean_xy_m=RNG.normal(0, 10, (3, 30, 2)).astype(np.float32),
            std_xy_m=RNG.uniform(0, 2, (3, 30, 2)).astype(np.float32),
            tail=RNG.uniform(0, 0.4, (3, 30)).astype(np.float32),
        ),
    )


def make_map() -> MapFrame:
    route = Route(
        "east->north",
        "east",
        "north",
        np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]]),
        np.array([8.0, 8.0, 6.0]),
        stop_s_m=(5.0,),
    )
    border = Boundary("b0", "solid", np.array([[0.0, 2.0], [20.0, 7.0]]))
    return MapFrame("round-0", 1, RoadMap("roundabout", (border,), {route.route_id: route}))


def raw(payload: bytes) -> dict[str, Any]:
    return msgpack.unpackb(payload, raw=False)


def pack(doc: Any) -> bytes:
    return msgpack.packb(doc, use_bin_type=True)


# ------------------------------------------------------------------- round trips


def test_obs_round_trip() -> None:
    obs = make_obs()
    back = decode_obs(encode_obs(obs, t_send_ns=42))
    assert (back.scene, back.frame, back.t_data_ms, back.t_send_ns) == ("round-0", 12, 1200, 42)
    assert back.ids == obs.ids and back.agent_types == obs.agent_types
    assert back.routes == obs.routes
    for name in ("xy_m", "velocity_mps", "yaw_rad", "length_m", "width_m"):
        got = getattr(back, name)
        assert got.dtype == np.float32 and not got.flags.writeable
        np.testing.assert_array_equal(got, getattr(obs, name))


def test_obs_with_no_agents_round_trips() -> None:
    back = decode_obs(encode_obs(make_obs(n=0)))
    assert len(back) == 0 and back.xy_m.shape == (0, 2)


def test_float64_input_is_stored_as_float32() -> None:
    obs = make_obs()
    wide = ObsFrame(**{**obs.__dict__, "xy_m": obs.xy_m.astype(np.float64) + 1e-9})
    assert wide.xy_m.dtype == np.float32
    np.testing.assert_array_equal(decode_obs(encode_obs(wide)).xy_m, obs.xy_m)


def test_truth_round_trip() -> None:
    truth = make_truth()
    back = decode_truth(encode_truth(truth))
    assert back.ids == truth.ids and back.frame == 12
    assert back.future_valid.dtype == np.bool_
    np.testing.assert_array_equal(back.future_valid, truth.future_valid)
    np.testing.assert_array_equal(back.future_xy_m, truth.future_xy_m)


def test_pred_round_trip() -> None:
    pred = make_pred()
    back = decode_pred(encode_pred(pred, t_pub_ns=99))
    assert (back.t_send_ns, back.t_recv_ns, back.t_pub_ns) == (5, 6, 99)
    assert back.sources == ("e2e", "plan", "cv") and back.switched == (False, True, False)
    assert back.since_frame == (0, 1, 2) and back.stages_ms == {"lstm": 1.5, "planner": 3.25}
    for name in ("mean_xy_m", "std_xy_m", "tail", "score", "route_p", "way_p"):
        np.testing.assert_array_equal(getattr(back, name), getattr(pred, name))
    assert back.routes == ("east->north", None, "west->south")
    assert pred.modes is not None and back.modes is not None
    assert back.modes.rows == (0, 0, 2) and back.modes.routes == pred.modes.routes
    for name in ("p", "mean_xy_m", "std_xy_m", "tail"):
        np.testing.assert_array_equal(getattr(back.modes, name), getattr(pred.modes, name))


def test_a_pred_without_modes_sends_an_empty_modes_map() -> None:
    pred = PredFrame(**{**make_pred().__dict__, "modes": None, "way_p": np.zeros(0, np.float32)})
    back = decode_pred(encode_pred(pred))
    assert (
        back.modes is not None and len(back.modes) == 0 and back.modes.mean_xy_m.shape == (0, 30, 2)
    )
    assert np.isnan(back.way_p).all()


def test_a_pred_built_without_tails_publishes_gaussians() -> None:
    pred = PredFrame(**{**make_pred().__dict__, "tail": np.zeros(0, np.float32)})
    back = decode_pred(encode_pred(pred))
    np.testing.assert_array_equal(back.tail, np.zeros((3, 30), np.float32))


def test_a_pred_without_routes_says_none_with_nan_probability() -> None:
    pred = PredFrame(**{**make_pred().__dict__, "routes": (), "route_p": np.zeros(0, np.float32)})
    back = decode_pred(encode_pred(pred))
    assert back.routes == (None, None, None) and np.isnan(back.route_p).all()


def test_unknown_scores_and_sizes_travel_as_nan() -> None:
    """NaN means "no score yet" (pred) and "size unknown" (obs); a zero or a
    negative score is a score and arrives as sent."""
    pred = PredFrame(**{**make_pred().__dict__, "score": np.array([np.nan, 0.0, -1.5])})
    back = decode_pred(encode_pred(pred))
    assert np.isnan(back.score[0]) and back.score[1] == 0.0 and back.score[2] == -1.5
    unknown = np.array([np.nan, 4.5, np.nan], np.float32)
    obs = ObsFrame(**{**make_obs().__dict__, "length_m": unknown, "width_m": unknown})
    got = decode_obs(encode_obs(obs))
    np.testing.assert_array_equal(np.isnan(got.length_m), [True, False, True])
    np.testing.assert_array_equal(np.isnan(got.width_m), [True, False, True])


def test_every_message_carries_its_stream_epoch() -> None:
    obs = ObsFrame(**{**make_obs().__dict__, "epoch": 2**62})
    assert decode_obs(encode_obs(obs)).epoch == 2**62
    truth = TruthFrame(**{**make_truth().__dict__, "epoch": 5})
    assert decode_truth(encode_truth(truth)).epoch == 5
    pred = PredFrame(**{**make_pred().__dict__, "epoch": 6})
    assert decode_pred(encode_pred(pred)).epoch == 6
    road = MapFrame(**{**make_map().__dict__, "epoch": 7})
    assert decode_map(encode_map(road)).epoch == 7
    with pytest.raises(WireError, match="epoch"):
        ObsFrame(**{**make_obs().__dict__, "epoch": -1})


def test_pred_sources_decode_to_the_source_enum() -> None:
    back = decode_pred(encode_pred(make_pred()))
    assert all(isinstance(s, Source) for s in back.sources)


def test_pred_without_stages_round_trips() -> None:
    pred = PredFrame(**{**make_pred().__dict__, "stages_ms": {}})
    assert "stages_ms" not in raw(encode_pred(pred))
    assert decode_pred(encode_pred(pred)).stages_ms == {}


def test_map_round_trip_parses_with_roadmap_from_json() -> None:
    frame = make_map()
    payload = encode_map(frame)
    back = decode_map(payload)
    assert (back.scene, back.frame, back.road_map.name) == ("round-0", 1, "roundabout")
    assert RoadMap.from_json(raw(payload)["map"]).routes.keys() == {"east->north"}
    route = back.road_map.routes["east->north"]
    np.testing.assert_allclose(route.xy_m, frame.road_map.routes["east->north"].xy_m)
    assert route.stop_s_m == (5.0,) and back.road_map.boundaries[0].kind == "solid"


def test_message_heads() -> None:
    for payload, kind in (
        (encode_obs(make_obs()), "obs"),
        (encode_truth(make_truth()), "truth"),
        (encode_pred(make_pred()), "pred"),
        (encode_map(make_map()), "map"),
    ):
        doc = raw(payload)
        assert doc["v"] == WIRE_VERSION and doc["kind"] == kind
        assert isinstance(doc["scene"], str) and isinstance(doc["frame"], int)


def test_arrays_are_little_endian_bytes_with_explicit_shape() -> None:
    obs = make_obs(n=2)
    xy = raw(encode_obs(obs))["agents"]["xy"]
    assert xy["dtype"] == "f4" and xy["shape"] == [2, 2]
    np.testing.assert_array_equal(np.frombuffer(xy["data"], "<f4").reshape(2, 2), obs.xy_m)


# ----------------------------------------------------------------------- keys


def test_keys_and_names() -> None:
    k = keys("hp", "round-0")
    assert (k.obs, k.truth, k.pred, k.map) == (
        "hp/round-0/obs",
        "hp/round-0/truth",
        "hp/round-0/pred",
        "hp/round-0/map",
    )
    assert keys("lab/a.b", "x_1").obs == "lab/a.b/x_1/obs"
    assert status_key("hp", "svc-1") == "hp/status/svc-1"
    assert scene_wildcard("hp", "obs") == "hp/*/obs"
    assert scene_of("hp", "hp/round-0/pred") == "round-0"
    assert scene_of("hp", "hp/status/x") is None and scene_of("hp", "other/a/obs") is None
    for bad in ("", "a/b", "a*", "$x", "with space", "x" * 129, "status"):
        with pytest.raises(WireError) as err:
            check_name(bad)
        assert err.value.reason == "range" and "scene" in err.value.detail
    for bad_prefix in ("", "/hp", "hp/", "hp//x", "hp/*"):
        with pytest.raises(WireError):
            check_prefix(bad_prefix)


def test_reasons_are_the_documented_set() -> None:
    assert REASONS == {
        "too_large",
        "malformed",
        "version",
        "schema",
        "shape",
        "range",
        "non_finite",
        "duplicate_id",
    }
    with pytest.raises(ValueError):
        WireError("nope", "x")  # type: ignore[arg-type]


# ------------------------------------------------------------------ rejections

Mutation = Callable[[dict[str, Any]], Any]


def _set(path: str, value: Any) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        *head, last = path.split(".")
        target = doc
        for p in head:
            target = target[p]
        target[last] = value

    return mutate


def _delete(path: str) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        *head, last = path.split(".")
        target = doc
        for p in head:
            target = target[p]
        del target[last]

    return mutate


def _array_value(path: str, index: tuple[int, ...], value: float) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        field = doc["agents"][path]
        a = np.frombuffer(field["data"], "<f4").reshape(field["shape"]).copy()
        a[index] = value
        field["data"] = a.tobytes()

    return mutate


def _mode_value(path: str, index: tuple[int, ...], value: float) -> Mutation:
    def mutate(doc: dict[str, Any]) -> None:
        field = doc["modes"][path]
        a = np.frombuffer(field["data"], "<f4").reshape(field["shape"]).copy()
        a[index] = value
        field["data"] = a.tobytes()

    return mutate


def _truncate_data(path: str) -> Mutation:
    return lambda doc: doc["agents"][path].__setitem__("data", doc["agents"][path]["data"][:-4])


OBS_REJECTIONS: dict[str, tuple[Mutation, str, str]] = {
    "version 1 (sizes and scores as 0)": (_set("v", 1), "version", "v"),
    "next version": (_set("v", WIRE_VERSION + 1), "version", "v"),
    "epoch missing": (_delete("epoch"), "schema", "epoch"),
    "epoch negative": (_set("epoch", -3), "range", "epoch"),
    "version missing": (_delete("v"), "version", "v"),
    "version as str": (_set("v", "1"), "version", "v"),
    "version as bool": (_set("v", True), "version", "v"),
    "wrong kind": (_set("kind", "pred"), "schema", "kind"),
    "missing frame": (_delete("frame"), "schema", "frame"),
    "missing agents.xy": (_delete("agents.xy"), "schema", "agents.xy"),
    "unknown field": (_set("extra", 1), "schema", "extra"),
    "unknown agent field": (_set("agents.speed", 1), "schema", "agents.speed"),
    "frame as bool": (_set("frame", True), "schema", "frame"),
    "frame as float": (_set("frame", 12.0), "schema", "frame"),
    "frame as str": (_set("frame", "12"), "schema", "frame"),
    "t_send_ns as float": (_set("t_send_ns", 1.5), "schema", "t_send_ns"),
    "id as bool": (_set("agents.id", [10, True, 12]), "schema", "agents.id[1]"),
    "id as str": (_set("agents.id", [10, "11", 12]), "schema", "agents.id[1]"),
    "id list as map": (_set("agents.id", {"a": 1}), "schema", "agents.id"),
    "agents as list": (_set("agents", [1, 2]), "schema", "agents"),
    "type as int": (_set("agents.type", ["car", 3, "car"]), "schema", "agents.type[1]"),
    "route as int": (_set("agents.route", [None, 5, None]), "schema", "agents.route[1]"),
    "xy as list": (_set("agents.xy", [[0.0, 0.0]] * 3), "schema", "agents.xy"),
    "xy as f8": (_set("agents.xy.dtype", "f8"), "schema", "agents.xy.dtype"),
    "xy data as str": (_set("agents.xy.data", "abc"), "schema", "agents.xy.data"),
    "xy array extra key": (_set("agents.xy.order", "C"), "schema", "agents.xy.order"),
    "scene as int": (_set("scene", 3), "schema", "scene"),
    "xy shape (N, 3)": (_set("agents.xy.shape", [3, 3]), "shape", "agents.xy.shape"),
    "xy shape for 4 agents": (_set("agents.xy.shape", [4, 2]), "shape", "agents.xy.shape"),
    "xy data truncated": (_truncate_data("xy"), "shape", "agents.xy.data"),
    "yaw data truncated": (_truncate_data("yaw"), "shape", "agents.yaw.data"),
    "type list short": (_set("agents.type", ["car", "car"]), "shape", "agents.type"),
    "route list long": (_set("agents.route", [None] * 4), "shape", "agents.route"),
    "negative frame": (_set("frame", -1), "range", "frame"),
    "negative id": (_set("agents.id", [10, -11, 12]), "range", "agents.id[1]"),
    "negative t_data_ms": (_set("t_data_ms", -5), "range", "t_data_ms"),
    "unknown agent type": (_set("agents.type", ["car", "tank", "car"]), "range", "agents.type[1]"),
    "negative length": (_array_value("length", (2,), -1.0), "range", "agents.length[2]"),
    "scene with slash": (_set("scene", "a/b"), "range", "scene"),
    "scene status": (_set("scene", "status"), "range", "scene"),
    "NaN x": (_array_value("xy", (1, 0), np.nan), "non_finite", "agents.xy[1]"),
    "inf vx": (_array_value("vxy", (2, 1), np.inf), "non_finite", "agents.vxy[2]"),
    "NaN yaw": (_array_value("yaw", (0,), np.nan), "non_finite", "agents.yaw[0]"),
    "infinite length": (_array_value("length", (1,), np.inf), "non_finite", "agents.length[1]"),
    "duplicate id": (_set("agents.id", [10, 11, 10]), "duplicate_id", "agents.id[2]"),
}


@pytest.mark.parametrize("case", list(OBS_REJECTIONS))
def test_obs_rejection(case: str) -> None:
    mutate, reason, where = OBS_REJECTIONS[case]
    doc = raw(encode_obs(make_obs()))
    mutate(doc)
    with pytest.raises(WireError) as err:
        decode_obs(pack(doc))
    assert err.value.reason == reason, err.value
    assert where in err.value.detail, err.value


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "malformed"),
        (b"\xc1", "malformed"),
        (b"\x93\x01\x02", "malformed"),  # truncated array
        (pack([1, 2, 3]), "malformed"),
        (pack(None), "malformed"),
        (encode_obs(make_obs()) + b"\x00", "malformed"),  # two objects
        (encode_obs(make_obs())[:-3], "malformed"),
        (pack({1: 2}), "malformed"),  # int map key
        (pack({"v": WIRE_VERSION, "kind": "obs", "scene": b"\xff\xfe"}), "schema"),
        (b"\xa3\xff\xfe\xfd", "malformed"),  # invalid utf-8
        (b"\x00" * (MAX_MESSAGE_BYTES + 1), "too_large"),
        (pack({"v": WIRE_VERSION, "big": b"\x00" * (MAX_MESSAGE_BYTES - 100)}), "schema"),
        (pack({"v": WIRE_VERSION, "s": "x" * 5000}), "too_large"),
        (pack([0] * (MAX_AGENTS + 10)), "too_large"),
        (msgpack.packb(msgpack.ExtType(5, b"abc")), "malformed"),
        (pack({"v": WIRE_VERSION, "t": msgpack.Timestamp(1, 0)}), "schema"),
        (b"\x91" * 5000, "malformed"),  # nesting deeper than the unpacker's stack
    ],
)
def test_payload_rejection(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as err:
        decode_obs(payload)
    assert err.value.reason == reason, err.value


def test_payload_not_bytes_is_malformed() -> None:
    with pytest.raises(WireError) as err:
        decode_obs("text")  # type: ignore[arg-type]
    assert err.value.reason == "malformed"


def test_too_many_agents_names_the_field() -> None:
    n = MAX_AGENTS + 1
    doc = raw(encode_obs(make_obs(n=1)))
    doc["agents"]["id"] = list(range(n))
    with pytest.raises(WireError) as err:
        decode_obs(pack(doc))
    assert err.value.reason == "too_large" and "agents.id" in err.value.detail


TRUTH_REJECTIONS: dict[str, tuple[Mutation, str, str]] = {
    "valid as f4": (_set("agents.future_valid.dtype", "f4"), "schema", "agents.future_valid"),
    "future shape": (_set("agents.future_xy.shape", [3, 29, 2]), "shape", "agents.future_xy"),
    "valid 2": (
        lambda d: d["agents"]["future_valid"].__setitem__("data", b"\x02" + b"\x01" * 89),
        "range",
        "agents.future_valid[0]",
    ),
    "NaN future": (_array_value("future_xy", (2, 5, 0), np.nan), "non_finite", "future_xy[2]"),
    "missing valid": (_delete("agents.future_valid"), "schema", "agents.future_valid"),
    "duplicate id": (_set("agents.id", [0, 0, 1]), "duplicate_id", "agents.id[1]"),
}


@pytest.mark.parametrize("case", list(TRUTH_REJECTIONS))
def test_truth_rejection(case: str) -> None:
    mutate, reason, where = TRUTH_REJECTIONS[case]
    doc = raw(encode_truth(make_truth()))
    mutate(doc)
    with pytest.raises(WireError) as err:
        decode_truth(pack(doc))
    assert err.value.reason == reason and where in err.value.detail, err.value


PRED_REJECTIONS: dict[str, tuple[Mutation, str, str]] = {
    "switched as int": (_set("agents.switched", [0, 1, 0]), "schema", "agents.switched[0]"),
    "since_frame as bool": (
        _set("agents.since_frame", [0, True, 2]),
        "schema",
        "agents.since_frame[1]",
    ),
    "since after frame": (_set("agents.since_frame", [0, 13, 2]), "range", "since_frame[1]"),
    "unknown source": (_set("agents.source", ["e2e", "gan", "cv"]), "range", "agents.source[1]"),
    "negative std": (_array_value("std", (1, 3, 0), -0.5), "range", "agents.std[1]"),
    "inf score": (_array_value("score", (2,), -np.inf), "non_finite", "agents.score[2]"),
    "NaN mean": (_array_value("mean", (0, 0, 1), np.nan), "non_finite", "agents.mean[0]"),
    "stages as list": (_set("stages_ms", [1.0]), "schema", "stages_ms"),
    "stage as str": (_set("stages_ms", {"lstm": "1"}), "schema", "stages_ms['lstm']"),
    "stage NaN": (_set("stages_ms", {"lstm": float("nan")}), "non_finite", "stages_ms['lstm']"),
    "stage negative": (_set("stages_ms", {"lstm": -1.0}), "range", "stages_ms['lstm']"),
    "missing t_recv_ns": (_delete("t_recv_ns"), "schema", "t_recv_ns"),
    "switched short": (_set("agents.switched", [True]), "shape", "agents.switched"),
    "route as int": (_set("agents.route", ["a", 3, None]), "schema", "agents.route[1]"),
    "route_p above 1": (_array_value("route_p", (0,), 1.5), "range", "agents.route_p[0]"),
    "route_p negative": (_array_value("route_p", (2,), -0.1), "range", "agents.route_p[2]"),
    "route_p inf": (_array_value("route_p", (1,), np.inf), "non_finite", "agents.route_p[1]"),
    "missing route": (_delete("agents.route"), "schema", "agents.route"),
    "tail negative": (_array_value("tail", (1, 4), -0.1), "range", "agents.tail[1]"),
    "tail at 1/2": (_array_value("tail", (2, 0), 0.5), "range", "agents.tail[2]"),
    "tail NaN": (_array_value("tail", (0, 7), np.nan), "non_finite", "agents.tail[0]"),
    "missing tail": (_delete("agents.tail"), "schema", "agents.tail"),
    "way_p above 1": (_array_value("way_p", (1,), 1.5), "range", "agents.way_p[1]"),
    "missing modes": (_delete("modes"), "schema", "modes"),
    "modes as list": (_set("modes", [1]), "schema", "modes"),
    "unknown mode field": (_set("modes.weight", [1.0]), "schema", "modes.weight"),
    "mode of no agent": (_set("modes.agent", [0, 3, 2]), "range", "modes.agent[1]"),
    "mode agent as bool": (_set("modes.agent", [0, True, 2]), "schema", "modes.agent[1]"),
    "mode routes short": (_set("modes.route", ["a"]), "shape", "modes.route"),
    "mode p zero": (_mode_value("p", (2,), 0.0), "range", "modes.p[2]"),
    "mode p above 1": (_mode_value("p", (0,), 1.01), "range", "modes.p[0]"),
    "mode mean NaN": (_mode_value("mean", (1, 3, 0), np.nan), "non_finite", "modes.mean[1]"),
    "mode std negative": (_mode_value("std", (0, 0, 0), -1.0), "range", "modes.std[0]"),
    "mode tail at 1/2": (_mode_value("tail", (2, 5), 0.5), "range", "modes.tail[2]"),
    "mode mean shape": (_set("modes.mean.shape", [2, 30, 2]), "shape", "modes.mean"),
}


@pytest.mark.parametrize("case", list(PRED_REJECTIONS))
def test_pred_rejection(case: str) -> None:
    mutate, reason, where = PRED_REJECTIONS[case]
    doc = raw(encode_pred(make_pred()))
    mutate(doc)
    with pytest.raises(WireError) as err:
        decode_pred(pack(doc))
    assert err.value.reason == reason and where in err.value.detail, err.value


@pytest.mark.parametrize(
    "mutate, where",
    [
        (_set("map.routes", 5), "map"),
        (_set("map.version", 9), "map"),
        (_delete("map.name"), "name"),
        (lambda d: d["map"]["routes"][0].__setitem__("xy_m", [[0.0, float("nan")]]), "NaN"),
        (lambda d: d.__setitem__("map", [1, 2]), "map"),
    ],
)
def test_map_rejection(mutate: Mutation, where: str) -> None:
    doc = raw(encode_map(make_map()))
    mutate(doc)
    with pytest.raises(WireError) as err:
        decode_map(pack(doc))
    assert err.value.reason == "schema" and where in err.value.detail, err.value


def test_construction_validates_too() -> None:
    obs = make_obs()
    with pytest.raises(WireError) as err:
        ObsFrame(**{**obs.__dict__, "xy_m": np.zeros((3, 3))})
    assert err.value.reason == "shape"
    with pytest.raises(WireError) as err:
        ObsFrame(**{**obs.__dict__, "yaw_rad": np.array([0.0, 1e39, 0.0])})  # inf in float32
    assert err.value.reason == "non_finite" and "agents.yaw[1]" in err.value.detail
    with pytest.raises(WireError) as err:
        TruthFrame("s", 1, (1,), np.zeros((1, 30, 2), np.float32), np.ones((1, 30), np.uint8))
    assert err.value.reason == "schema"
    with pytest.raises(WireError):
        encode_obs(obs, t_send_ns=-1)


# -------------------------------------------------------------------- fuzzing


def _only_wire_errors(payload: bytes) -> None:
    try:
        obs = decode_obs(payload)
    except WireError as exc:
        assert exc.reason in REASONS
    else:
        assert isinstance(obs, ObsFrame) and obs.xy_m.shape == (len(obs), 2)


FUZZ = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])

leaves = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=64)
)
values = st.recursive(
    leaves,
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(
            st.text(max_size=8) | st.sampled_from(["v", "kind", "agents"]), inner, max_size=5
        )
    ),
    max_leaves=30,
)


@FUZZ
@given(st.binary(max_size=512))
def test_arbitrary_bytes(payload: bytes) -> None:
    _only_wire_errors(payload)


@FUZZ
@given(values)
def test_arbitrary_msgpack_objects(value: Any) -> None:
    _only_wire_errors(pack(value))


VALID_OBS = raw(encode_obs(make_obs()))
OBS_PATHS = (
    [(k,) for k in VALID_OBS if k != "agents"]
    + [("agents", k) for k in VALID_OBS["agents"]]
    + [
        ("agents", k, f)
        for k in ("xy", "vxy", "yaw", "length", "width")
        for f in ("dtype", "shape", "data")
    ]
)


@FUZZ
@given(
    st.sampled_from(OBS_PATHS),
    st.sampled_from(["drop", "replace", "truncate"]),
    values,
    st.integers(min_value=0, max_value=400),
)
def test_mutated_obs(path: tuple[str, ...], action: str, value: Any, cut: int) -> None:
    doc = copy.deepcopy(VALID_OBS)
    target = doc
    for p in path[:-1]:
        target = target[p]
    if action == "drop":
        del target[path[-1]]
        payload = pack(doc)
    elif action == "replace":
        target[path[-1]] = value
        payload = pack(doc)
    else:
        payload = pack(doc)[:cut]
    _only_wire_errors(payload)


@FUZZ
@given(st.binary(min_size=1, max_size=8), st.integers(min_value=0, max_value=10_000))
def test_bytes_spliced_into_a_valid_obs(junk: bytes, at: int) -> None:
    payload = encode_obs(make_obs())
    at %= len(payload)
    _only_wire_errors(payload[:at] + junk + payload[at + len(junk) :])
