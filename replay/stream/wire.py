"""The wire schema of the streaming service: msgpack messages, one per frame per
scene, columnar per-agent arrays, validated on receipt.

The codec lives in `replay/` (the publisher encodes observations) so that
`replay` never imports `service`; the service encodes predictions with it too.

Keys (under a prefix, default `hp`; `keys(prefix, scene)`):
    <prefix>/<scene>/obs      observations, one message per frame (replay -> service)
    <prefix>/<scene>/truth    clean future positions per frame (replay --truth)
    <prefix>/<scene>/pred     predictions, one message per predicted frame (service)
    <prefix>/<scene>/map      the scene's map: a queryable, also published at start
    <prefix>/<scene>/alive    liveliness token of the scene's publisher
    <prefix>/status/<instance> status of a service instance (its own schema)
A scene name (and an instance name) is one key-expression chunk of
[A-Za-z0-9_.-]+, at most 128 characters; "status" is not a scene name.

Messages are msgpack maps. Every one has "v" (WIRE_VERSION), "kind", "scene"
(str), "frame" (int >= 0, the frame id) and "epoch" (int >= 0: the stream a
frame belongs to; a publisher draws a fresh random epoch each run, so a
receiver tells a restarted stream from an old one whatever its frame ids;
frame ids rise within an epoch; a prediction carries its observation's).
Per-agent data lies under "agents": "id" is a list of unique ints (0 <= id <
2**63) and every other entry has one element per id. An array is a map
{"dtype": "f4" | "u1", "shape": [..], "data": bin} holding the raw little-
endian bytes in C order; its shape must be the one below with N = len(id).
Floats must be finite, except where NaN is given a meaning below (never
infinite).

    obs    t_data_ms int >= 0   the data's timestamp
           t_send_ns int >= 0   publisher's time.time_ns() when sent
           agents: id, type [str] (replay.types.AgentType values),
                   xy f4 (N, 2) m, vxy f4 (N, 2) m/s, yaw f4 (N,) rad,
                   length f4 (N,) m, width f4 (N,) m (>= 0; NaN where unknown),
                   route [str | nil] (route id in the scene's map: a hint at
                   most, given only for comparison runs; nil where not given,
                   the service then infers it)
    truth  agents: id, future_xy f4 (N, 30, 2) m (0 where not valid),
                   future_valid u1 (N, 30) in {0, 1}: the next 30 frames
    pred   t_send_ns (the obs's, echoed), t_recv_ns, t_pub_ns: ints >= 0
           agents: id, source [str] in {"e2e", "plan", "cv"} (replay.types.Source),
                   mean f4 (N, 30, 2) m, std f4 (N, 30, 2) m (>= 0),
                   tail f4 (N, 30) in [0, 0.5): each step is a bivariate
                   Student-t with 1 / tail degrees of freedom and that std
                   (0: the Gaussian; detectors.calibration gives its regions),
                   score f4 (N,) the detector's alarm (NaN: no prediction of
                   the agent's current source scored yet), switched [bool] (on the
                   planner because the detector fired),
                   since_frame [int] (frame at which the current source was
                   chosen, <= frame),
                   route [str | nil] (the route the predictions follow: the
                   service's most probable route, or the observation's; nil
                   where the agent has none: off the map, a pedestrian),
                   route_p f4 (N,) its probability (1 where the observation
                   gave it, NaN where none), way_p f4 (N,) the probability of
                   the way the predictions follow (replay.routes.ways: every
                   route that runs with that one over the agent's reach; NaN
                   where the service inferred none)
           modes   the other ways agents may take, one entry per mode (M <=
                   MAX_AGENTS, by agent): agent [int] the agent's index in
                   agents (0 <= i < N), route [str] the way's route, p f4 (M,)
                   the way's probability, mean f4 (M, 30, 2) m, std f4 (M, 30,
                   2) m (>= 0), tail f4 (M, 30) in [0, 0.5): the e2e
                   prediction along that route, as the agents' own
           stages_ms (optional) {str: float >= 0}, at most 64 entries
    map    map: RoadMap.to_json() (replay.maps), read back by RoadMap.from_json;
           frame: the first frame the map applies to

Versions: 5 (this one) adds the ways to pred (way_p and modes); 4 added the
tail to pred (its steps were Gaussians); 3
added the chosen route and its probability to pred; 2 added "epoch" and gave
"no score" and "size unknown" as NaN; version 1 had no stream epoch and sent
0 for both, which hid the detector's zero and negative scores.

Unknown fields are rejected (a new field is a new version). In Python, arrays
decode to read-only float32 (bool for future_valid): the wire's precision,
about 0.1 mm at 1 km; `.astype(np.float64)` where float64 maths is wanted. The
frame classes validate on construction too, so an encoder cannot write what
the decoder would reject.

Rejections raise `WireError(reason, detail)`; `detail` names the field (and the
agent index where there is one). The reasons are API (the service counts
rejections by them), `REASONS`:
    too_large     payload over MAX_MESSAGE_BYTES (MAX_MAP_BYTES for a map), more
                  than MAX_AGENTS agents, or a string/list/bin over the unpack limits
    malformed     not exactly one msgpack object, or not a map at the top
    version       "v" missing, not an int, or not WIRE_VERSION
    schema        wrong kind, missing or unknown field, wrong type (a bool where
                  an int is due counts), wrong array dtype, an invalid map document
    shape         array shape or byte length, or list length, not what N implies
    range         a value of the right type outside its domain: negative frame or
                  time, unknown agent type or source, negative size or std,
                  future_valid not 0/1, since_frame after frame, bad scene name
    non_finite    NaN or infinite float
    duplicate_id  an agent id listed twice
Stateful checks (unknown scene, duplicate or out-of-order frame) are the
receiver's.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal, get_args

import msgpack
import numpy as np

from replay.arrays import BoolArray, Float32Array
from replay.maps import MapFileError, RoadMap
from replay.types import FUTURE_FRAMES, AgentType, Source

WIRE_VERSION: Final = 5
MAX_TAIL: Final = 0.5  # a pred's tail is below it: nu > 2, a finite std
DEFAULT_PREFIX: Final = "hp"
MAX_MESSAGE_BYTES: Final = 8 * 1024 * 1024
MAX_MAP_BYTES: Final = 64 * 1024 * 1024
MAX_AGENTS: Final = 4096
MAX_STR_LEN: Final = 1024
MAX_NAME_LEN: Final = 128
MAX_STAGES: Final = 64
MAX_ID: Final = 2**63 - 1
_MAX_MAP_ARRAY: Final = 1 << 22  # vertices of one map polyline, routes of one map

WireReason = Literal[
    "too_large", "malformed", "version", "schema", "shape", "range", "non_finite", "duplicate_id"
]
REASONS: Final[frozenset[str]] = frozenset(get_args(WireReason))

_SOURCES: Final = {s.value: s for s in Source}

SceneKind = Literal["obs", "truth", "pred", "map", "alive"]

_AGENT_TYPES: Final = {t.value: t for t in AgentType}
_NAME = re.compile(r"[A-Za-z0-9_.-]+\Z")
RESERVED_SCENE_NAMES: Final = frozenset({"status"})


class WireError(ValueError):
    """A message that does not follow the schema. `reason` is one of REASONS
    (module docstring), `detail` names the field and agent index."""

    def __init__(self, reason: WireReason, detail: str) -> None:
        if reason not in REASONS:
            raise ValueError(f"WireError: unknown reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason: WireReason = reason
        self.detail = detail

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.reason, self.detail))


# ------------------------------------------------------------------------------ keys


def check_name(name: object, what: str = "scene") -> str:
    """A scene or instance name: one key-expression chunk ([A-Za-z0-9_.-]+)."""
    if not isinstance(name, str):
        raise WireError("schema", f"{what}: not a string ({type(name).__name__})")
    if len(name) > MAX_NAME_LEN or not _NAME.match(name):
        raise WireError(
            "range",
            f"{what}: {name[:MAX_NAME_LEN]!r} is not 1-{MAX_NAME_LEN} characters of [A-Za-z0-9_.-]",
        )
    if what == "scene" and name in RESERVED_SCENE_NAMES:
        raise WireError("range", f"{what}: {name!r} is reserved")
    return name


def check_prefix(prefix: str) -> str:
    """A key prefix: one or more '/'-separated chunks of [A-Za-z0-9_.-]+ (no wildcards)."""
    if not isinstance(prefix, str) or not all(_NAME.match(c) for c in prefix.split("/")):
        raise WireError("range", f"prefix: {prefix!r} is not chunks of [A-Za-z0-9_.-] joined by /")
    return prefix


@dataclass(frozen=True)
class SceneKeys:
    """The key expressions of one scene (module docstring)."""

    obs: str
    truth: str
    pred: str
    map: str
    alive: str


def keys(prefix: str, scene: str) -> SceneKeys:
    base = f"{check_prefix(prefix)}/{check_name(scene)}"
    return SceneKeys(f"{base}/obs", f"{base}/truth", f"{base}/pred", f"{base}/map", f"{base}/alive")


def scene_wildcard(prefix: str, kind: SceneKind) -> str:
    """The key expression matching `kind` of every scene, e.g. `hp/*/obs`."""
    return f"{check_prefix(prefix)}/*/{kind}"


def scene_of(prefix: str, key_expr: str) -> str | None:
    """The scene of a key `<prefix>/<scene>/<kind>`, or None if it is not one."""
    head = check_prefix(prefix) + "/"
    if not key_expr.startswith(head):
        return None
    parts = key_expr[len(head) :].split("/")
    if len(parts) != 2 or parts[1] not in get_args(SceneKind):
        return None
    try:
        return check_name(parts[0])
    except WireError:
        return None


def status_key(prefix: str, instance: str) -> str:
    return f"{check_prefix(prefix)}/status/{check_name(instance, 'instance')}"


# --------------------------------------------------------------------- value checks


def _int(value: object, where: str, lo: int = 0, hi: int = MAX_ID) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise WireError("schema", f"{where}: want an int, got {type(value).__name__}")
    out = int(value)
    if not lo <= out <= hi:
        raise WireError("range", f"{where}: {out} is outside [{lo}, {hi}]")
    return out


def _str(value: object, where: str) -> str:
    if not isinstance(value, str):
        raise WireError("schema", f"{where}: want a string, got {type(value).__name__}")
    if len(value) > MAX_STR_LEN:
        raise WireError("too_large", f"{where}: string longer than {MAX_STR_LEN}")
    return value


def _seq(value: object, where: str, n: int | None) -> Sequence[Any]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise WireError("schema", f"{where}: want a list, got {type(value).__name__}")
    if n is None and len(value) > MAX_AGENTS:
        raise WireError("too_large", f"{where}: {len(value)} agents, more than {MAX_AGENTS}")
    if n is not None and len(value) != n:
        raise WireError("shape", f"{where}: {len(value)} entries for {n} agents")
    return value


def _ids(value: object) -> tuple[int, ...]:
    items = _seq(value, "agents.id", None)
    plain = all(type(v) is int for v in items)  # the usual message: checked at once
    if plain and (not items or 0 <= min(items) <= max(items) <= MAX_ID):
        out = tuple(items)
    else:
        out = tuple(_int(v, f"agents.id[{i}]") for i, v in enumerate(items))
    if len(set(out)) != len(out):
        seen: set[int] = set()
        for i, v in enumerate(out):
            if v in seen:
                raise WireError("duplicate_id", f"agents.id[{i}]: id {v} listed twice")
            seen.add(v)
    return out


def _float_array(
    value: object,
    where: str,
    shape: tuple[int, ...],
    nonnegative: bool = False,
    nan_ok: bool = False,
) -> Float32Array:
    """A float32 read-only copy of `value` with `shape`, all finite (or NaN,
    with `nan_ok`)."""
    if isinstance(value, (bool, str, bytes, dict)) or value is None:
        raise WireError("schema", f"{where}: want a float array, got {type(value).__name__}")
    try:
        with np.errstate(over="ignore", invalid="ignore"):  # too large for float32: inf, below
            a = np.array(value, dtype=np.float32, copy=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError("schema", f"{where}: not a float array ({exc})") from None
    if a.shape != shape:
        raise WireError("shape", f"{where}: shape {a.shape}, want {shape}")
    _check_finite(a, where, nan_ok)
    if nonnegative and np.any(a < 0):
        raise WireError("range", f"{where}[{_first(a < 0)}]: negative value")
    a.flags.writeable = False
    return a


def _first(mask: np.ndarray) -> int:
    """Agent (first-axis) index of the first True of a mask."""
    return int(np.argwhere(mask)[0][0])


def _check_finite(a: np.ndarray, where: str, nan_ok: bool = False) -> None:
    bad = np.isinf(a) if nan_ok else ~np.isfinite(a)
    if bad.any():
        what = "infinite" if nan_ok else "NaN or infinite"
        raise WireError("non_finite", f"{where}[{_first(bad)}]: {what} value")


def _bools(value: object, where: str, n: int) -> tuple[bool, ...]:
    items = _seq(value, where, n)
    for i, v in enumerate(items):
        if not isinstance(v, (bool, np.bool_)):
            raise WireError("schema", f"{where}[{i}]: want a bool, got {type(v).__name__}")
    return tuple(bool(v) for v in items)


def _check_agents(n: int) -> None:
    if n > MAX_AGENTS:
        raise WireError("too_large", f"agents.id: {n} agents, more than {MAX_AGENTS}")


def _time(value: object, where: str) -> int:
    return _int(value, where)


def _check_head_and_ids(frame: Any) -> int:
    """Validate (and normalise in place) a frame's scene, frame id, epoch and
    agent ids; the number of agents."""
    set_ = object.__setattr__
    set_(frame, "scene", check_name(frame.scene))
    set_(frame, "frame", _int(frame.frame, "frame"))
    set_(frame, "epoch", _int(frame.epoch, "epoch"))
    ids = _ids(frame.ids)
    _check_agents(len(ids))
    set_(frame, "ids", ids)
    return len(ids)


# ---------------------------------------------------------------------------- frames


@dataclass(frozen=True, eq=False)
class ObsFrame:
    """One frame of observations of a scene, N agents (module docstring, "obs").

    ids (N,) unique; agent_types (N,); xy_m, velocity_mps (N, 2); yaw_rad,
    length_m, width_m (N,) (sizes 0 where unknown); routes (N,) route id or None.
    Arrays are stored as read-only float32 whatever dtype is given."""

    scene: str
    frame: int
    t_data_ms: int
    t_send_ns: int
    ids: tuple[int, ...]
    agent_types: tuple[AgentType, ...]
    xy_m: Float32Array
    velocity_mps: Float32Array
    yaw_rad: Float32Array
    length_m: Float32Array
    width_m: Float32Array
    routes: tuple[str | None, ...]
    epoch: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        n = _check_head_and_ids(self)
        set_(self, "t_data_ms", _time(self.t_data_ms, "t_data_ms"))
        set_(self, "t_send_ns", _time(self.t_send_ns, "t_send_ns"))
        given = _seq(self.agent_types, "agents.type", n)
        types = [_AGENT_TYPES.get(t) if type(t) is str else None for t in given]
        for i, (t, known) in enumerate(zip(given, types)):  # AgentType members, or bad
            if known is None:
                value = t.value if isinstance(t, AgentType) else _str(t, f"agents.type[{i}]")
                if value not in _AGENT_TYPES:
                    raise WireError("range", f"agents.type[{i}]: unknown agent type {value!r}")
                types[i] = _AGENT_TYPES[value]
        set_(self, "agent_types", tuple(types))
        set_(self, "xy_m", _float_array(self.xy_m, "agents.xy", (n, 2)))
        set_(self, "velocity_mps", _float_array(self.velocity_mps, "agents.vxy", (n, 2)))
        set_(self, "yaw_rad", _float_array(self.yaw_rad, "agents.yaw", (n,)))
        set_(self, "length_m", _float_array(self.length_m, "agents.length", (n,), True, True))
        set_(self, "width_m", _float_array(self.width_m, "agents.width", (n,), True, True))
        routes = _seq(self.routes, "agents.route", n)
        set_(
            self,
            "routes",
            tuple(
                None if r is None else _str(r, f"agents.route[{i}]") for i, r in enumerate(routes)
            ),
        )

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, eq=False)
class TruthFrame:
    """The next FUTURE_FRAMES positions of each agent of a frame, where the
    recording has them: future_xy_m (N, 30, 2) (0 where not valid), future_valid
    (N, 30) bool."""

    scene: str
    frame: int
    ids: tuple[int, ...]
    future_xy_m: Float32Array
    future_valid: BoolArray
    epoch: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        n = _check_head_and_ids(self)
        xy = _float_array(self.future_xy_m, "agents.future_xy", (n, FUTURE_FRAMES, 2))
        set_(self, "future_xy_m", xy)
        valid = np.asarray(self.future_valid)
        if valid.dtype != np.bool_:
            raise WireError("schema", f"agents.future_valid: want bool, got {valid.dtype}")
        if valid.shape != (n, FUTURE_FRAMES):
            raise WireError(
                "shape", f"agents.future_valid: shape {valid.shape}, want {(n, FUTURE_FRAMES)}"
            )
        valid = valid.copy()
        valid.flags.writeable = False
        set_(self, "future_valid", valid)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, eq=False)
class PredModes:
    """A pred's modes (module docstring, "modes"): per mode (M,) its agent's
    row among the frame's agents, its route, its probability, mean and std
    (M, 30, 2) world metres and tail (M, 30)."""

    rows: tuple[int, ...]
    routes: tuple[str, ...]
    p: Float32Array
    mean_xy_m: Float32Array
    std_xy_m: Float32Array
    tail: Float32Array

    def check(self, n: int) -> PredModes:
        """The modes validated against a frame of n agents (WireError else)."""
        rows = _seq(self.rows, "modes.agent", None)
        m = len(rows)
        if m > MAX_AGENTS:
            raise WireError("too_large", f"modes: {m} modes, more than {MAX_AGENTS}")
        agent = tuple(_int(r, f"modes.agent[{j}]", 0, max(n - 1, 0)) for j, r in enumerate(rows))
        if n == 0 and m:
            raise WireError("range", "modes.agent[0]: no agents")
        routes = tuple(
            _str(r, f"modes.route[{j}]") for j, r in enumerate(_seq(self.routes, "modes.route", m))
        )
        p = _float_array(self.p, "modes.p", (m,))
        outside = (p <= 0) | (p > 1)
        if np.any(outside):
            raise WireError("range", f"modes.p[{_first(outside)}]: not a probability above 0")
        shape = (m, FUTURE_FRAMES, 2)
        tail = _float_array(self.tail, "modes.tail", (m, FUTURE_FRAMES), True)
        heavy = tail >= MAX_TAIL
        if np.any(heavy):
            raise WireError("range", f"modes.tail[{_first(heavy)}]: not below {MAX_TAIL}")
        return PredModes(
            agent,
            routes,
            p,
            _float_array(self.mean_xy_m, "modes.mean", shape),
            _float_array(self.std_xy_m, "modes.std", shape, True),
            tail,
        )

    def __len__(self) -> int:
        return len(self.rows)


def _no_modes() -> PredModes:
    empty = np.zeros((0, FUTURE_FRAMES, 2), np.float32)
    return PredModes(
        (), (), np.zeros(0, np.float32), empty, empty, np.zeros((0, FUTURE_FRAMES), np.float32)
    )


@dataclass(frozen=True, eq=False)
class PredFrame:
    """Predictions for one frame (module docstring, "pred"): per agent the chosen
    source, mean and std (N, 30, 2) world metres, the tail (N, 30) (empty: 0,
    Gaussian, for every agent), the detector's score (N,),
    whether it is on the planner because its detector fired (switched), the
    frame at which its current source was chosen, the route followed (None
    where none; empty: none for every agent) and its probability (N,) (NaN
    where none; empty: NaN for every agent), the probability of its way (N,)
    (the same), and the modes (None: none)."""

    scene: str
    frame: int
    t_send_ns: int
    t_recv_ns: int
    t_pub_ns: int
    ids: tuple[int, ...]
    sources: tuple[Source, ...]
    mean_xy_m: Float32Array
    std_xy_m: Float32Array
    score: Float32Array
    switched: tuple[bool, ...]
    since_frame: tuple[int, ...]
    stages_ms: Mapping[str, float] = field(default_factory=dict)
    epoch: int = 0
    routes: tuple[str | None, ...] = ()
    route_p: Float32Array = field(default_factory=lambda: np.zeros(0, np.float32))
    tail: Float32Array = field(default_factory=lambda: np.zeros(0, np.float32))
    way_p: Float32Array = field(default_factory=lambda: np.zeros(0, np.float32))
    modes: PredModes | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        n = _check_head_and_ids(self)
        set_(self, "modes", (self.modes or _no_modes()).check(n))
        for name in ("route_p", "way_p"):
            value = getattr(self, name)
            empty = isinstance(value, np.ndarray) and value.shape == (0,)
            value = _float_array(
                np.full(n, np.nan) if empty and n else value, f"agents.{name}", (n,), nan_ok=True
            )
            outside = (value < 0) | (value > 1)
            if np.any(outside):
                raise WireError("range", f"agents.{name}[{_first(outside)}]: not a probability")
            set_(self, name, value)
        frame = self.frame
        no_tail = isinstance(self.tail, np.ndarray) and self.tail.shape == (0,)
        tail = np.zeros((n, FUTURE_FRAMES), np.float32) if no_tail else self.tail
        tail = _float_array(tail, "agents.tail", (n, FUTURE_FRAMES), True)
        heavy = tail >= MAX_TAIL
        if np.any(heavy):
            raise WireError("range", f"agents.tail[{_first(heavy)}]: not below {MAX_TAIL}")
        set_(self, "tail", tail)
        routes = _seq(self.routes or (None,) * n, "agents.route", n)
        set_(
            self,
            "routes",
            tuple(
                None if r is None else _str(r, f"agents.route[{i}]") for i, r in enumerate(routes)
            ),
        )
        for name in ("t_send_ns", "t_recv_ns", "t_pub_ns"):
            set_(self, name, _time(getattr(self, name), name))
        sources = []
        for i, s in enumerate(_seq(self.sources, "agents.source", n)):
            value = s.value if isinstance(s, Source) else _str(s, f"agents.source[{i}]")
            if value not in _SOURCES:
                raise WireError("range", f"agents.source[{i}]: unknown source {s!r}")
            sources.append(_SOURCES[value])
        set_(self, "sources", tuple(sources))
        shape = (n, FUTURE_FRAMES, 2)
        set_(self, "mean_xy_m", _float_array(self.mean_xy_m, "agents.mean", shape))
        set_(self, "std_xy_m", _float_array(self.std_xy_m, "agents.std", shape, True))
        set_(self, "score", _float_array(self.score, "agents.score", (n,), nan_ok=True))
        set_(self, "switched", _bools(self.switched, "agents.switched", n))
        since = _seq(self.since_frame, "agents.since_frame", n)
        set_(
            self,
            "since_frame",
            tuple(_int(v, f"agents.since_frame[{i}]", 0, frame) for i, v in enumerate(since)),
        )
        if not isinstance(self.stages_ms, Mapping):
            raise WireError("schema", f"stages_ms: want a map, got {type(self.stages_ms).__name__}")
        if len(self.stages_ms) > MAX_STAGES:
            raise WireError("too_large", f"stages_ms: more than {MAX_STAGES} entries")
        stages = {}
        for k, v in self.stages_ms.items():
            _str(k, "stages_ms key")
            where = f"stages_ms[{k!r}]"
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.number)):
                raise WireError("schema", f"{where}: want a number, got {type(v).__name__}")
            if not math.isfinite(float(v)):
                raise WireError("non_finite", f"{where}: NaN or infinite value")
            if float(v) < 0:
                raise WireError("range", f"{where}: negative duration")
            stages[k] = float(v)
        set_(self, "stages_ms", stages)

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True, eq=False)
class MapFrame:
    """A scene's map, valid from `frame` on."""

    scene: str
    frame: int
    road_map: RoadMap
    epoch: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "scene", check_name(self.scene))
        object.__setattr__(self, "frame", _int(self.frame, "frame"))
        object.__setattr__(self, "epoch", _int(self.epoch, "epoch"))
        if not isinstance(self.road_map, RoadMap):
            raise WireError("schema", "map: not a RoadMap")


# ---------------------------------------------------------------------------- encode

_DTYPES: Final[dict[str, np.dtype[Any]]] = {"f4": np.dtype("<f4"), "u1": np.dtype("u1")}


def encode_array(a: np.ndarray, dtype: Literal["f4", "u1"] = "f4") -> dict[str, Any]:
    """The wire's array map (module docstring) of `a` as `dtype`; the decision
    log stores its arrays the same way."""
    data = np.ascontiguousarray(a, dtype=_DTYPES[dtype])
    return {"dtype": dtype, "shape": list(data.shape), "data": data.tobytes()}


def _pack(doc: dict[str, Any], limit: int) -> bytes:
    out: bytes = msgpack.packb(doc, use_bin_type=True)
    if len(out) > limit:
        raise WireError("too_large", f"{doc['kind']}: {len(out)} bytes, more than {limit}")
    return out


def _head(kind: str, scene: str, frame: int, epoch: int) -> dict[str, Any]:
    return {"v": WIRE_VERSION, "kind": kind, "scene": scene, "frame": frame, "epoch": epoch}


def encode_obs(obs: ObsFrame, t_send_ns: int | None = None) -> bytes:
    """The obs message; `t_send_ns` (if given) replaces the frame's send time, so
    that the stamp can be taken just before sending."""
    doc = _head("obs", obs.scene, obs.frame, obs.epoch)
    doc["t_data_ms"] = obs.t_data_ms
    doc["t_send_ns"] = obs.t_send_ns if t_send_ns is None else _time(t_send_ns, "t_send_ns")
    doc["agents"] = {
        "id": list(obs.ids),
        "type": [t.value for t in obs.agent_types],
        "xy": encode_array(obs.xy_m, "f4"),
        "vxy": encode_array(obs.velocity_mps, "f4"),
        "yaw": encode_array(obs.yaw_rad, "f4"),
        "length": encode_array(obs.length_m, "f4"),
        "width": encode_array(obs.width_m, "f4"),
        "route": list(obs.routes),
    }
    return _pack(doc, MAX_MESSAGE_BYTES)


def encode_truth(truth: TruthFrame) -> bytes:
    doc = _head("truth", truth.scene, truth.frame, truth.epoch)
    doc["agents"] = {
        "id": list(truth.ids),
        "future_xy": encode_array(truth.future_xy_m, "f4"),
        "future_valid": encode_array(truth.future_valid, "u1"),
    }
    return _pack(doc, MAX_MESSAGE_BYTES)


def encode_pred(pred: PredFrame, t_pub_ns: int | None = None) -> bytes:
    """The pred message; `t_pub_ns` (if given) replaces the frame's publish time."""
    doc = _head("pred", pred.scene, pred.frame, pred.epoch)
    doc["t_send_ns"] = pred.t_send_ns
    doc["t_recv_ns"] = pred.t_recv_ns
    doc["t_pub_ns"] = pred.t_pub_ns if t_pub_ns is None else _time(t_pub_ns, "t_pub_ns")
    doc["agents"] = {
        "id": list(pred.ids),
        "source": [s.value for s in pred.sources],
        "mean": encode_array(pred.mean_xy_m, "f4"),
        "std": encode_array(pred.std_xy_m, "f4"),
        "tail": encode_array(pred.tail, "f4"),
        "score": encode_array(pred.score, "f4"),
        "switched": list(pred.switched),
        "since_frame": list(pred.since_frame),
        "route": list(pred.routes),
        "route_p": encode_array(pred.route_p, "f4"),
        "way_p": encode_array(pred.way_p, "f4"),
    }
    modes = pred.modes or _no_modes()
    doc["modes"] = {
        "agent": list(modes.rows),
        "route": list(modes.routes),
        "p": encode_array(modes.p, "f4"),
        "mean": encode_array(modes.mean_xy_m, "f4"),
        "std": encode_array(modes.std_xy_m, "f4"),
        "tail": encode_array(modes.tail, "f4"),
    }
    if pred.stages_ms:
        doc["stages_ms"] = dict(pred.stages_ms)
    return _pack(doc, MAX_MESSAGE_BYTES)


def encode_map(map_frame: MapFrame) -> bytes:
    doc = _head("map", map_frame.scene, map_frame.frame, map_frame.epoch)
    doc["map"] = map_frame.road_map.to_json()
    return _pack(doc, MAX_MAP_BYTES)


# ---------------------------------------------------------------------------- decode


class _ExtRejected(Exception):
    pass


def _no_ext(code: int, data: bytes) -> Any:
    raise _ExtRejected(f"msgpack extension type {code}")


def _unpack(payload: object, limit: int, max_array: int) -> dict[str, Any]:
    """One msgpack map from at most `limit` bytes, size checked before unpacking."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("malformed", f"payload: want bytes, got {type(payload).__name__}")
    size = memoryview(payload).nbytes
    if size > limit:
        raise WireError("too_large", f"payload: {size} bytes, more than {limit}")
    try:
        doc = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            ext_hook=_no_ext,
            max_bin_len=limit,
            max_str_len=MAX_STR_LEN,
            max_array_len=max_array,
            max_map_len=max(MAX_STAGES, 32),
            max_ext_len=16,
        )
    except Exception as exc:  # msgpack raises ValueError subclasses, TypeError, its own
        text = str(exc)
        reason: WireReason = "too_large" if "exceeds max_" in text else "malformed"
        raise WireError(reason, f"payload: {type(exc).__name__}: {text[:200]}") from None
    if not isinstance(doc, dict):
        raise WireError("malformed", f"payload: top level is {type(doc).__name__}, not a map")
    return doc


def _fields(
    doc: Mapping[str, Any],
    where: str,
    required: frozenset[str],
    optional: frozenset[str] = frozenset(),
) -> None:
    for key in doc:
        if key not in required and key not in optional:
            raise WireError("schema", f"{where}{key}: unknown field")
    for key in sorted(required):
        if key not in doc:
            raise WireError("schema", f"{where}{key}: missing field")


_HEAD: Final = frozenset({"v", "kind", "scene", "frame", "epoch"})


def _message(
    payload: object,
    kind: str,
    required: frozenset[str],
    optional: frozenset[str] = frozenset(),
    limit: int = MAX_MESSAGE_BYTES,
    max_array: int = MAX_AGENTS + 1,  # one more, so that the schema names the field
) -> dict[str, Any]:
    doc = _unpack(payload, limit, max_array)
    if "v" not in doc:
        raise WireError("version", "v: missing field")
    v = doc["v"]
    if isinstance(v, bool) or not isinstance(v, int) or v != WIRE_VERSION:
        raise WireError("version", f"v: {v!r} is not {WIRE_VERSION}")
    if "kind" in doc and doc["kind"] != kind:
        raise WireError("schema", f"kind: {doc['kind']!r}, want {kind!r}")
    _fields(doc, "", _HEAD | required, optional)
    return doc


def _agents(doc: Mapping[str, Any], required: frozenset[str]) -> tuple[dict[str, Any], int]:
    agents = doc["agents"]
    if not isinstance(agents, dict):
        raise WireError("schema", f"agents: want a map, got {type(agents).__name__}")
    _fields(agents, "agents.", required | {"id"})
    ids = agents["id"]
    if not isinstance(ids, list):
        raise WireError("schema", f"agents.id: want a list, got {type(ids).__name__}")
    return agents, len(ids)


def _wire_array(
    agents: Mapping[str, Any], name: str, dtype: Literal["f4", "u1"], shape: tuple[int, ...]
) -> np.ndarray:
    return decode_array(agents[name], f"agents.{name}", dtype, shape)


def decode_array(
    value: object,
    where: str,
    dtype: Literal["f4", "u1"] = "f4",
    shape: tuple[int, ...] | None = None,
) -> np.ndarray:
    """The read-only array an array map holds (`shape` checked where given),
    or WireError naming `where`."""
    if not isinstance(value, dict):
        raise WireError("schema", f"{where}: want an array map, got {type(value).__name__}")
    _fields(value, f"{where}.", frozenset({"dtype", "shape", "data"}))
    if value["dtype"] != dtype:
        raise WireError("schema", f"{where}.dtype: {value['dtype']!r}, want {dtype!r}")
    dims = value["shape"]
    if not isinstance(dims, list) or not all(
        isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims
    ):
        raise WireError("schema", f"{where}.shape: want a list of ints >= 0")
    if shape is not None and tuple(dims) != shape:
        raise WireError("shape", f"{where}.shape: {dims}, want {list(shape)}")
    data = value["data"]
    if not isinstance(data, bytes):
        raise WireError("schema", f"{where}.data: want bin, got {type(data).__name__}")
    want = math.prod(dims) * _DTYPES[dtype].itemsize
    if len(data) != want:
        raise WireError("shape", f"{where}.data: {len(data)} bytes, want {want}")
    return np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(dims)


_OBS_AGENTS: Final = frozenset({"type", "xy", "vxy", "yaw", "length", "width", "route"})


def decode_obs(payload: bytes | bytearray | memoryview) -> ObsFrame:
    """An obs message (module docstring), or WireError."""
    doc = _message(payload, "obs", frozenset({"t_data_ms", "t_send_ns", "agents"}))
    agents, n = _agents(doc, _OBS_AGENTS)
    _check_agents(n)
    return ObsFrame(
        scene=doc["scene"],
        frame=doc["frame"],
        t_data_ms=doc["t_data_ms"],
        t_send_ns=doc["t_send_ns"],
        ids=_ids(agents["id"]),
        agent_types=_seq(agents["type"], "agents.type", n),  # type: ignore[arg-type]
        xy_m=_wire_array(agents, "xy", "f4", (n, 2)),
        velocity_mps=_wire_array(agents, "vxy", "f4", (n, 2)),
        yaw_rad=_wire_array(agents, "yaw", "f4", (n,)),
        length_m=_wire_array(agents, "length", "f4", (n,)),
        width_m=_wire_array(agents, "width", "f4", (n,)),
        routes=_seq(agents["route"], "agents.route", n),  # type: ignore[arg-type]
        epoch=doc["epoch"],
    )


def decode_truth(payload: bytes | bytearray | memoryview) -> TruthFrame:
    """A truth message (module docstring), or WireError."""
    doc = _message(payload, "truth", frozenset({"agents"}))
    agents, n = _agents(doc, frozenset({"future_xy", "future_valid"}))
    _check_agents(n)
    valid = _wire_array(agents, "future_valid", "u1", (n, FUTURE_FRAMES))
    if np.any(valid > 1):
        raise WireError("range", f"agents.future_valid[{_first(valid > 1)}]: not 0 or 1")
    return TruthFrame(
        scene=doc["scene"],
        frame=doc["frame"],
        ids=_ids(agents["id"]),
        future_xy_m=_wire_array(agents, "future_xy", "f4", (n, FUTURE_FRAMES, 2)),
        future_valid=valid.astype(bool),
        epoch=doc["epoch"],
    )


_PRED_AGENTS: Final = frozenset(
    {
        "source",
        "mean",
        "std",
        "tail",
        "score",
        "switched",
        "since_frame",
        "route",
        "route_p",
        "way_p",
    }
)
_PRED_MODES: Final = frozenset({"agent", "route", "p", "mean", "std", "tail"})


def _modes(doc: Mapping[str, Any]) -> PredModes:
    modes = doc["modes"]
    if not isinstance(modes, dict):
        raise WireError("schema", f"modes: want a map, got {type(modes).__name__}")
    _fields(modes, "modes.", _PRED_MODES)
    agent = modes["agent"]
    if not isinstance(agent, list):
        raise WireError("schema", f"modes.agent: want a list, got {type(agent).__name__}")
    m = len(agent)
    if m > MAX_AGENTS:
        raise WireError("too_large", f"modes: {m} modes, more than {MAX_AGENTS}")
    shape = (m, FUTURE_FRAMES, 2)
    return PredModes(
        tuple(agent),
        tuple(_seq(modes["route"], "modes.route", m)),
        decode_array(modes["p"], "modes.p", "f4", (m,)),
        decode_array(modes["mean"], "modes.mean", "f4", shape),
        decode_array(modes["std"], "modes.std", "f4", shape),
        decode_array(modes["tail"], "modes.tail", "f4", (m, FUTURE_FRAMES)),
    )


def decode_pred(payload: bytes | bytearray | memoryview) -> PredFrame:
    """A pred message (module docstring), or WireError."""
    doc = _message(
        payload,
        "pred",
        frozenset({"t_send_ns", "t_recv_ns", "t_pub_ns", "agents", "modes"}),
        frozenset({"stages_ms"}),
    )
    agents, n = _agents(doc, _PRED_AGENTS)
    _check_agents(n)
    stages = doc.get("stages_ms", {})
    if not isinstance(stages, dict):
        raise WireError("schema", f"stages_ms: want a map, got {type(stages).__name__}")
    return PredFrame(
        scene=doc["scene"],
        frame=doc["frame"],
        t_send_ns=doc["t_send_ns"],
        t_recv_ns=doc["t_recv_ns"],
        t_pub_ns=doc["t_pub_ns"],
        ids=_ids(agents["id"]),
        sources=_seq(agents["source"], "agents.source", n),  # type: ignore[arg-type]
        mean_xy_m=_wire_array(agents, "mean", "f4", (n, FUTURE_FRAMES, 2)),
        std_xy_m=_wire_array(agents, "std", "f4", (n, FUTURE_FRAMES, 2)),
        tail=_wire_array(agents, "tail", "f4", (n, FUTURE_FRAMES)),
        score=_wire_array(agents, "score", "f4", (n,)),
        switched=_seq(agents["switched"], "agents.switched", n),  # type: ignore[arg-type]
        since_frame=_seq(agents["since_frame"], "agents.since_frame", n),  # type: ignore[arg-type]
        stages_ms=stages,
        epoch=doc["epoch"],
        routes=tuple(_seq(agents["route"], "agents.route", n)),
        route_p=_wire_array(agents, "route_p", "f4", (n,)),
        way_p=_wire_array(agents, "way_p", "f4", (n,)),
        modes=_modes(doc),
    )


def decode_map(payload: bytes | bytearray | memoryview) -> MapFrame:
    """A map message (module docstring), or WireError; the map is parsed."""
    doc = _message(
        payload, "map", frozenset({"map"}), limit=MAX_MAP_BYTES, max_array=_MAX_MAP_ARRAY
    )
    scene = check_name(doc["scene"])
    try:
        road_map = RoadMap.from_json(doc["map"], f"map of {scene}")
    except MapFileError as exc:
        raise WireError("schema", f"map: {exc}") from None
    except (TypeError, ValueError, AttributeError, KeyError) as exc:
        raise WireError(
            "schema", f"map: not a map document ({type(exc).__name__}: {exc})"
        ) from None
    return MapFrame(scene, doc["frame"], road_map, doc["epoch"])
