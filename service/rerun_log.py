"""Rerun recording of the streaming service: the map, the
agents, their histories, the e2e and planner predictions with their uncertainty,
the ground truth when the replay knows it, detector scores, switch events and
per-stage latency; to an `.rrd` file, a live viewer, or both, with a blueprint.

Entity layout (world metres in the map's frame; `<scene>` and `<stage>` are
escaped entity path parts):

    scenes/<scene>                     Transform3D, static: y flipped (the map's y
                                       points up, a Rerun 2D view's y points down)
    scenes/<scene>/map/boundaries      LineStrips2D, static, shade by kind
    scenes/<scene>/map/routes          LineStrips2D, static, labels = route ids
    scenes/<scene>/agents/boxes        LineStrips2D: one closed oriented box per
                                       agent with a tick from the front to the centre
                                       (none when the yaw is unknown), labels = ids,
                                       class ids = agent type (AnnotationContext at /)
    scenes/<scene>/agents/history      LineStrips2D, observed positions
    scenes/<scene>/agents/<id>/score   Scalars, the detector score (finite ones only)
    scenes/<scene>/pred/e2e/mean       LineStrips2D, gray, one per agent with one
    scenes/<scene>/pred/e2e/std        Ellipses2D, the 1-sigma region at every fifth
                                       step (0.5 s apart; axis aligned: no rho): the
                                       published std times the 68.27 % radius of the
                                       step's Student-t (detectors.calibration)
    scenes/<scene>/pred/modes          LineStrips2D, gray, thinner: the e2e prediction
                                       along each other way an agent may take (the
                                       service's modes), its opacity the way's
                                       probability, labels = "<id> <route> p"
    scenes/<scene>/pred/plan/mean      LineStrips2D, orange
    scenes/<scene>/pred/plan/std       Ellipses2D, orange
    scenes/<scene>/truth               LineStrips2D, blue
    scenes/<scene>/events              TextLog, one row per switch event
    scenes/<scene>/plan_weight         Scalars, the plan's share of the rows published
                                       from the planner (service.plan_blend)
    scenes/<scene>/cv_weight           Scalars, the Kalman prediction's share of them
    latency/<scene>/<stage>_ms         Scalars

Timelines: `frame` (sequence, the data's frame id) and `data_time` (duration,
the data's timestamp in seconds); no log_time / log_tick. A per-frame entity
with nothing to draw in a frame after one that drew something gets a Clear, so
the viewer never shows a stale plan or truth.

Cost. Every `log` call costs tens of microseconds, so each family is one batch
(all agents in one call), ragged strips are handed to Rerun as ready Arrow
arrays, and the per-agent scalars (scores, latency), which would otherwise be
one call per agent per frame, are buffered and sent every `scalar_batch_frames`
frames as one record batch of one column per entity (null where an agent has no
score in that frame). A live viewer therefore sees scores and latency up to that
many frames late; `flush()` and `close()` send what is buffered
(service.bench.rerun measures the cost per frame).

Files. The recording is written to `.<name>.part` in the target folder and
renamed to `<name>` by `close()`, after Rerun has flushed it and written its
footer: a file under the final name is always complete. A process that dies
without `close()` (a kill, os._exit, or an exit that skips it) leaves the
`.part` file and no file under the final name: it has no footer, so
`rerun rrd verify` rejects it, but `rerun.chunk.RrdReader(path).stream()` and the
viewer read it up to its last flushed chunk. A viewer that cannot be reached
costs about 5 s at construction and 11 s at close (Rerun's gRPC timeouts) and
a warning at close; the file sink is unaffected.

Rerun 0.41 notes: `Boxes2D` has no rotation (boxes are closed line strips);
`Scalars` batches are series per instance index, not per agent, hence one
entity per agent; a `Transform3D` at the origin of a view is not applied to it,
hence the map views have origin `/scenes` and contents `/scenes/<scene>/**`.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import tempfile
import urllib.parse
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from detectors.calibration import LEVELS, region_radii
from replay.files import OutputLock
from replay.maps import RoadMap
from replay.types import AgentType, boxes_or_default_m

log = logging.getLogger(__name__)

# How long close() waits for the sinks to take everything, seconds.
FLUSH_TIMEOUT_S: Final = 10.0
VIEWER_FLUSH_S: Final = 1.5  # close with a viewer: shutdown stays under 2 s
VIEWER_PROBE_S: Final = 1.0

# -- entity paths -------------------------------------------------------------------

SCENES: Final = "scenes"
LATENCY: Final = "latency"
MAP_BOUNDARIES: Final = "map/boundaries"
MAP_ROUTES: Final = "map/routes"
AGENT_BOXES: Final = "agents/boxes"
AGENT_HISTORY: Final = "agents/history"
E2E_MEAN: Final = "pred/e2e/mean"
E2E_STD: Final = "pred/e2e/std"
MODES: Final = "pred/modes"
PLAN_MEAN: Final = "pred/plan/mean"
PLAN_STD: Final = "pred/plan/std"
TRUTH: Final = "truth"
EVENTS: Final = "events"
PLAN_WEIGHT: Final = "plan_weight"
CV_WEIGHT: Final = "cv_weight"

FRAME_TIMELINE: Final = "frame"
TIME_TIMELINE: Final = "data_time"

SOURCES: Final = ("e2e", "plan", "cv")

# -- look -----------------------------------------------------------------------------

E2E_RGBA: Final = (160, 160, 160, 255)
E2E_STD_RGBA: Final = (160, 160, 160, 90)
PLAN_RGBA: Final = (255, 140, 0, 255)
PLAN_STD_RGBA: Final = (255, 140, 0, 90)
TRUTH_RGBA: Final = (40, 110, 255, 255)
ROUTE_RGBA: Final = (70, 100, 70, 255)
BOUNDARY_RGBA: Final = {
    "solid": (220, 220, 220, 255),
    "dashed": (130, 130, 130, 255),
    "curb": (180, 150, 110, 255),
}
OTHER_BOUNDARY_RGBA: Final = (200, 200, 200, 255)

# The uncertainty ellipses are drawn at every fifth future step (0.5 s apart,
# the last step included): thirty per agent hide the map.
STD_STEPS: Final = slice(4, None, 5)

# Negative radii are UI points (constant on screen whatever the zoom).
MAP_RADIUS_UI: Final = -0.75
ROUTE_RADIUS_UI: Final = -0.5
BOX_RADIUS_UI: Final = -1.25
HISTORY_RADIUS_UI: Final = -0.75
PRED_RADIUS_UI: Final = -1.0
STD_RADIUS_UI: Final = -0.5
MODE_RADIUS_UI: Final = -0.6

# Class ids and colours (AnnotationContext at the root); avoid gray, orange and
# blue, which mean e2e, planner and truth.
CLASS_ID: Final = {t: i for i, t in enumerate(AgentType)}
CLASS_RGB: Final = {
    AgentType.CAR: (80, 200, 120),
    AgentType.TRUCK: (170, 120, 230),
    AgentType.PEDESTRIAN_BICYCLE: (230, 90, 180),
    AgentType.PEDESTRIAN: (250, 210, 60),
    AgentType.BICYCLE: (60, 210, 220),
    AgentType.OTHER: (200, 200, 80),
}
DRAW_ORDER: Final = {"map": 0.0, "route": 1.0, "history": 10.0, "truth": 20.0}
DRAW_ORDER.update({"e2e": 22.0, "plan": 24.0, "boxes": 30.0})

_STRIP_TYPE: Final = rr.components.LineStrip2DBatch._ARROW_DATATYPE
# Class id by AgentType value; anything else is OTHER.
_CLASS_BY_VALUE: Final = {t.value: CLASS_ID[t] for t in AgentType}
_TYPE_BY_VALUE: Final = {t.value: t for t in AgentType}


def _color(rgba: tuple[int, int, int, int]) -> pa.Array:
    """A colour as Rerun's Arrow array, built once (converting a colour costs as
    much as a log call)."""
    return rr.components.ColorBatch([rgba]).as_arrow_array()


_E2E_COLOR: Final = _color(E2E_RGBA)
_E2E_STD_COLOR: Final = _color(E2E_STD_RGBA)
_PLAN_COLOR: Final = _color(PLAN_RGBA)
_PLAN_STD_COLOR: Final = _color(PLAN_STD_RGBA)
_TRUTH_COLOR: Final = _color(TRUTH_RGBA)
_SCALARS_DESCRIPTOR: Final = next(iter(rr.Scalars.columns(scalars=[0.0]))).component_descriptor()


@dataclass(frozen=True, eq=False)
class FrameLog:
    """What one scene frame shows: N agents, F future steps, H history steps.

    agent_ids (N,) int; agent_types N AgentType values; xy_m (N, 2) positions;
    yaw_rad (N,) headings (NaN = unknown: an axis-aligned box without a heading
    tick); length_m, width_m (N,) box sizes (0 or NaN = unknown: a default box by
    type); history_xy_m (N, H, 2) observed positions, NaN where not observed;
    source N of "e2e" | "plan" | "cv", the predictor each agent's published
    prediction comes from; e2e_mean_xy_m / e2e_std_xy_m (N, F, 2) or None, NaN
    rows for agents without one; plan_mean_xy_m / plan_std_xy_m (N, F, 2) or None,
    NaN rows where the planner did not run; score (N,) detector score, NaN where
    none; switch_events human-readable lines; stages_ms per-stage latency of
    this frame, milliseconds; truth_xy_m (N, F, 2) or None, NaN where unknown;
    plan_weight the scene's plan share in its fallback rows, NaN for none,
    cv_weight the Kalman prediction's share (e2e's: the rest);
    e2e_tail / plan_tail (F,) the tails the layers' stds are published with
    (None: 0, Gaussian); mode_rows (M,) the agent of each mode (the other
    ways an agent may take), mode_routes M route ids, mode_p (M,) their
    probabilities, mode_mean_xy_m (M, F, 2) their e2e means (None: no modes).
    Positions world metres; time_s the data's timestamp, seconds.
    """

    scene: str
    frame: int
    time_s: float
    agent_ids: np.ndarray
    agent_types: tuple[str, ...]
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    history_xy_m: np.ndarray
    source: tuple[str, ...]
    e2e_mean_xy_m: np.ndarray | None
    e2e_std_xy_m: np.ndarray | None
    plan_mean_xy_m: np.ndarray | None
    plan_std_xy_m: np.ndarray | None
    score: np.ndarray
    switch_events: tuple[str, ...]
    stages_ms: dict[str, float]
    truth_xy_m: np.ndarray | None = None
    plan_weight: float = math.nan  # the scene's share of the plan in fallback rows
    cv_weight: float = math.nan  # and of the Kalman prediction
    e2e_tail: np.ndarray | None = None
    plan_tail: np.ndarray | None = None
    mode_rows: np.ndarray | None = None
    mode_routes: tuple[str, ...] = ()
    mode_p: np.ndarray | None = None
    mode_mean_xy_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.agent_ids)
        where = f"FrameLog(scene={self.scene!r}, frame={self.frame})"
        if self.mode_rows is not None:
            m = len(self.mode_rows)
            mean_shape = np.shape(np.asarray(self.mode_mean_xy_m))
            p_shape = np.shape(np.asarray(self.mode_p))
            if (
                p_shape != (m,)
                or len(self.mode_routes) != m
                or len(mean_shape) != 3
                or mean_shape[0] != m
                or np.any((np.asarray(self.mode_rows) < 0) | (np.asarray(self.mode_rows) >= n))
            ):
                raise ValueError(
                    f"{where}: modes want rows (M,) of the N={n} agents, M routes, p (M,) "
                    f"and means (M, F, 2); got {m} rows, {len(self.mode_routes)} routes, "
                    f"p {p_shape}, means {mean_shape}"
                )
        if np.asarray(self.agent_ids).shape != (n,):
            raise ValueError(f"{where}: agent_ids must be (N,), got {self.agent_ids.shape}")
        if not math.isfinite(self.time_s):
            raise ValueError(f"{where}: time_s must be finite, not {self.time_s!r}")
        for name in ("agent_types", "source"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"{where}: {name} has {len(getattr(self, name))} entries, want {n}"
                )
        for name, shape in (
            ("xy_m", (n, 2)),
            ("yaw_rad", (n,)),
            ("length_m", (n,)),
            ("width_m", (n,)),
            ("score", (n,)),
        ):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(
                    f"{where}: {name} has shape {np.shape(getattr(self, name))}, want {shape}"
                )
        hist = np.shape(self.history_xy_m)
        if len(hist) != 3 or hist[0] != n or hist[2] != 2:
            raise ValueError(f"{where}: history_xy_m has shape {hist}, want (N={n}, H, 2)")
        for mean, std in (
            ("e2e_mean_xy_m", "e2e_std_xy_m"),
            ("plan_mean_xy_m", "plan_std_xy_m"),
            ("truth_xy_m", None),
        ):
            names = (mean,) if std is None else (mean, std)
            shapes = [np.shape(getattr(self, a)) for a in names if getattr(self, a) is not None]
            if std is not None and (getattr(self, mean) is None) != (getattr(self, std) is None):
                raise ValueError(f"{where}: {mean} and {std} must be both given or both None")
            for a, shape in zip(names, shapes):
                if len(shape) != 3 or shape[0] != n or shape[2] != 2:
                    raise ValueError(f"{where}: {a} has shape {shape}, want (N={n}, F, 2)")
            if len(set(shapes)) > 1:
                raise ValueError(f"{where}: {mean} and {std} shapes differ: {shapes}")
        bad = sorted(set(self.source) - set(SOURCES))
        if bad:
            raise ValueError(f"{where}: unknown source {bad[0]!r}, want one of {SOURCES}")


# -- geometry and Arrow helpers ---------------------------------------------------------


def _strips(points_xy: np.ndarray, counts: np.ndarray) -> pa.Array:
    """Ragged 2D line strips as the Arrow array Rerun wants: the (M, 2) points of
    all strips in order, counts (S,) points per strip."""
    flat = pa.array(np.ascontiguousarray(points_xy, dtype=np.float32).reshape(-1))
    values = pa.FixedSizeListArray.from_arrays(flat, type=_STRIP_TYPE.value_type)
    offsets = np.zeros(len(counts) + 1, dtype=np.int32)
    np.cumsum(counts, out=offsets[1:])
    return pa.ListArray.from_arrays(pa.array(offsets), values, type=_STRIP_TYPE)


@dataclass(frozen=True)
class _Ragged:
    """Per-agent polylines with the non-finite points dropped: points (M, 2),
    counts (S,), rows (S,) the agent of each strip (strips of two or more points)."""

    points: np.ndarray
    counts: np.ndarray
    rows: np.ndarray

    @property
    def empty(self) -> bool:
        return len(self.rows) == 0


def _ragged(xy: np.ndarray, extra_ok: np.ndarray | None = None) -> tuple[_Ragged, np.ndarray]:
    """The finite points of (N, T, 2) xy as strips (agents with >= 2 such points),
    and the (N, T) mask of the points kept."""
    ok = np.isfinite(xy).all(axis=-1)
    if extra_ok is not None:
        ok &= extra_ok
    counts = ok.sum(axis=1)
    keep = counts >= 2
    ok &= keep[:, None]
    return _Ragged(xy[ok], counts[keep], np.flatnonzero(keep)), ok


def box_outlines(
    xy_m: np.ndarray,
    yaw_rad: np.ndarray,
    length_m: np.ndarray,
    width_m: np.ndarray,
    agent_types: Iterable[str],
) -> np.ndarray:
    """(N, 7, 2) outline of each agent's box: front middle, front left, rear left,
    rear right, front right, front middle, centre (the last point repeats the
    front middle when the yaw is unknown). Unknown sizes (0, NaN) take the
    type's default."""
    types = [_agent_type(t) for t in agent_types]
    length, width = boxes_or_default_m(types, length_m, width_m)
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    known_yaw = np.isfinite(yaw)
    yaw = np.where(known_yaw, yaw, 0.0)
    hl, hw = length / 2, width / 2
    zero = np.zeros_like(hl)
    tail_x = np.where(known_yaw, zero, hl)
    local_x = np.stack([hl, hl, -hl, -hl, hl, hl, tail_x], axis=1)
    local_y = np.stack([zero, hw, hw, -hw, -hw, zero, zero], axis=1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    xy = np.asarray(xy_m, dtype=np.float64)
    out_x = local_x * c - local_y * s + xy[:, :1]
    out_y = local_x * s + local_y * c + xy[:, 1:]
    return np.stack([out_x, out_y], axis=-1)


def _agent_type(value: str) -> AgentType:
    return _TYPE_BY_VALUE.get(value, AgentType.OTHER)


def _reachable(url: str) -> bool:
    """Whether something accepts a TCP connection at the URL's host and port
    within VIEWER_PROBE_S (a viewer URL: rerun+http://HOST:PORT/proxy)."""
    parsed = urllib.parse.urlsplit(url.removeprefix("rerun+"))
    host, port = parsed.hostname, parsed.port or 9876
    if host is None:
        return False
    try:
        with socket.create_connection((host, port), timeout=VIEWER_PROBE_S):
            return True
    except OSError:
        return False


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def scene_path(scene: str) -> str:
    """The entity path of a scene, `scenes/<escaped scene>`."""
    return f"{SCENES}/{rr.escape_entity_path_part(scene)}"


def _stage_path(scene: str, stage: str) -> str:
    return f"{LATENCY}/{rr.escape_entity_path_part(scene)}/{rr.escape_entity_path_part(stage)}_ms"


# -- blueprint ---------------------------------------------------------------------------


def build_blueprint(
    scene_bounds: dict[str, tuple[float, float, float, float] | None],
) -> rrb.Blueprint:
    """The default layout: one map view per scene (tabs), the detector scores and
    the latency as time series, the switch events as a text log. scene_bounds:
    scene -> (x_min, y_min, x_max, y_max) of its map in metres, or None."""
    maps: list[rrb.Spatial2DView] = []
    for scene, bounds in scene_bounds.items():
        visual = None
        if bounds is not None:
            x0, y0, x1, y1 = bounds
            # The view's space is y-flipped (see the Transform3D at scenes/<scene>).
            visual = rrb.VisualBounds2D(x_range=[x0, x1], y_range=[-y1, -y0])
        maps.append(
            rrb.Spatial2DView(
                name=scene,
                origin=f"/{SCENES}",
                contents=f"/{scene_path(scene)}/**",
                visual_bounds=visual,
            )
        )
    if not maps:
        maps.append(rrb.Spatial2DView(name="map", origin=f"/{SCENES}"))
    map_part: rrb.Container | rrb.Spatial2DView = maps[0] if len(maps) == 1 else rrb.Tabs(*maps)
    return rrb.Blueprint(
        rrb.Horizontal(
            map_part,
            rrb.Vertical(
                rrb.TimeSeriesView(name="detector scores", origin=f"/{SCENES}"),
                rrb.TimeSeriesView(name="latency (ms)", origin=f"/{LATENCY}"),
                rrb.TextLogView(name="switch events", origin=f"/{SCENES}"),
                row_shares=[2, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TIME_TIMELINE),
        collapse_panels=False,
    )


# -- the log -----------------------------------------------------------------------------


class RerunLog:
    """The service's Rerun recording, on its own RecordingStream (several may
    coexist). save_path: an `.rrd` file (its folder must exist); connect_url: a
    viewer's gRPC URL (`rerun+http://127.0.0.1:9876/proxy`); one or both.
    scalar_batch_frames: how many frames of scores and latency are sent at once."""

    def __init__(
        self,
        app_id: str = "hybrid-predict",
        save_path: Path | None = None,
        connect_url: str | None = None,
        recording_id: str | None = None,
        *,
        scalar_batch_frames: int = 10,
    ) -> None:
        if save_path is None and connect_url is None:
            raise ValueError("RerunLog: give save_path (an .rrd file), connect_url, or both")
        if scalar_batch_frames < 1:
            raise ValueError(
                f"RerunLog: scalar_batch_frames must be >= 1, not {scalar_batch_frames}"
            )
        self.save_path = None if save_path is None else Path(save_path)
        self._part_path: Path | None = None
        self._lock: OutputLock | None = None
        if self.save_path is not None:
            folder = self.save_path.parent
            if not folder.is_dir():
                raise FileNotFoundError(
                    f"Rerun recording {self.save_path}: folder {folder} does not exist"
                )
            if self.save_path.is_dir():
                raise IsADirectoryError(f"Rerun recording {self.save_path} is a folder")
            self._lock = OutputLock(self.save_path)  # held until close (replay.files)
            try:
                fd, part = tempfile.mkstemp(
                    dir=folder, prefix=f".{self.save_path.name}.", suffix=".part"
                )
                try:
                    os.fchmod(fd, 0o666 & ~_umask())  # as a plain open() would give
                finally:
                    os.close(fd)
            except BaseException:
                self._lock.release()
                raise
            self._part_path = Path(part)
        self.scalar_batch_frames = scalar_batch_frames
        self.failure: str | None = None  # why the file could not be completed (close)
        self.viewer_unreachable = connect_url is not None and not _reachable(connect_url)
        # A viewer gets a short flush at close (one that went away costs Rerun's
        # connection timeouts otherwise); a file alone is flushed to the end.
        with_viewer = connect_url is not None and not self.viewer_unreachable
        self._flush_timeout_s = VIEWER_FLUSH_S if with_viewer else FLUSH_TIMEOUT_S
        self._rec = rr.RecordingStream(app_id, recording_id=recording_id)
        self._rec.set_log_tick_enabled(False)
        self._rec.set_log_time_enabled(False)
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        try:
            if self._part_path is not None:
                sinks.append(rr.FileSink(str(self._part_path)))
            if connect_url is not None:
                try:
                    viewer = rr.GrpcSink(connect_url)
                except RuntimeError as exc:
                    raise ValueError(
                        f"Rerun viewer URL {connect_url!r}: {exc} "
                        "(e.g. rerun+http://127.0.0.1:9876/proxy)"
                    ) from None
                if self.viewer_unreachable:
                    log.warning("Rerun: no viewer answers at %s; going on without it", connect_url)
                else:
                    sinks.append(viewer)
            rr.set_sinks(*sinks, recording=self._rec)
        except BaseException:
            if self._part_path is not None:
                self._part_path.unlink(missing_ok=True)
            if self._lock is not None:
                self._lock.release()
            raise
        self._scene_bounds: dict[str, tuple[float, float, float, float] | None] = {}
        self._drawn: dict[str, set[str]] = {}  # scene -> per-frame paths drawn last frame
        self._scalars: list[tuple[int, int, dict[str, float]]] = []  # frame, time_ns, path->v
        self._closed = False
        self._rec.send_blueprint(build_blueprint({}), make_active=True, make_default=True)
        self._rec.log(
            "/",
            rr.AnnotationContext(
                [
                    rr.AnnotationInfo(id=CLASS_ID[t], label=t.value, color=CLASS_RGB[t])
                    for t in AgentType
                ]
            ),
            static=True,
        )

    # -- lifecycle

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RerunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def flush(self) -> None:
        """Hand the buffered scores and latency to Rerun now (a live viewer sees
        them at once). Does not wait for the sinks."""
        self._check_open()
        self._send_scalars()

    def close(self) -> None:
        """Send what is buffered, wait for the sinks, finish the file (footer) and
        give it its final name. Idempotent. A viewer that cannot be reached costs
        Rerun's connection timeouts (about 11 s) and a warning, never an error:
        the file is complete all the same."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_scalars()
            self._rec.flush(timeout_sec=self._flush_timeout_s)
        except RuntimeError as exc:
            # Rerun's file writer stops on a write error (a full disk) and says
            # so here; anything else is the gRPC sink (viewer gone or never there).
            if self._part_path is not None and "file" in str(exc).lower():
                self.failure = f"cannot write {self.save_path} ({exc})"
            log.warning("Rerun: %s", exc)
        finally:
            try:
                self._rec.disconnect()  # closes the file sink: footer written
                if self._part_path is not None and self.save_path is not None:
                    if self.failure is None:
                        os.replace(self._part_path, self.save_path)
                    else:  # incomplete: visible as such, never under the final name
                        kept = self.save_path.with_name(self.save_path.name + ".part")
                        os.replace(self._part_path, kept)
                        self.failure += f"; the incomplete recording is {kept}"
            finally:
                if self._lock is not None:
                    self._lock.release()

    def discard(self) -> None:
        """Close without keeping anything (a run that failed to start): the
        file is removed, not given its final name, and a file already under
        that name stays as it was."""
        if self._closed:
            return
        self._closed = True
        try:
            self._rec.disconnect()
        finally:
            if self._part_path is not None:
                self._part_path.unlink(missing_ok=True)
            if self._lock is not None:
                self._lock.release()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("RerunLog is closed")

    # -- scenes

    def _add_scene(self, scene: str, bounds: tuple[float, float, float, float] | None) -> None:
        new = scene not in self._scene_bounds
        if not new and (bounds is None or self._scene_bounds[scene] == bounds):
            return
        self._scene_bounds[scene] = bounds
        if new:
            self._drawn[scene] = set()
            self._rec.log(scene_path(scene), rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        self._rec.send_blueprint(
            build_blueprint(self._scene_bounds), make_active=True, make_default=True
        )

    def log_map(self, scene: str, road_map: RoadMap) -> None:
        """The scene's lane boundaries and route centrelines, static."""
        self._check_open()
        parts = [b.xy_m for b in road_map.boundaries] + [r.xy_m for r in road_map.routes.values()]
        bounds = None
        if parts:
            allxy = np.concatenate(parts)
            x0, y0 = (float(v) for v in allxy.min(axis=0))
            x1, y1 = (float(v) for v in allxy.max(axis=0))
            margin = 0.05 * max(x1 - x0, y1 - y0, 1.0)
            bounds = (x0 - margin, y0 - margin, x1 + margin, y1 + margin)
        self._add_scene(scene, bounds)
        base = scene_path(scene)
        if road_map.boundaries:
            self._rec.log(
                f"{base}/{MAP_BOUNDARIES}",
                rr.LineStrips2D(
                    _strips(
                        np.concatenate([b.xy_m for b in road_map.boundaries]),
                        np.array([len(b.xy_m) for b in road_map.boundaries]),
                    ),
                    colors=[
                        BOUNDARY_RGBA.get(b.kind, OTHER_BOUNDARY_RGBA) for b in road_map.boundaries
                    ],
                    radii=MAP_RADIUS_UI,
                    draw_order=DRAW_ORDER["map"],
                ),
                static=True,
            )
        routes = list(road_map.routes.values())
        if routes:
            self._rec.log(
                f"{base}/{MAP_ROUTES}",
                rr.LineStrips2D(
                    _strips(
                        np.concatenate([r.xy_m for r in routes]),
                        np.array([len(r.xy_m) for r in routes]),
                    ),
                    colors=ROUTE_RGBA,
                    radii=ROUTE_RADIUS_UI,
                    labels=[r.route_id for r in routes],
                    show_labels=False,
                    draw_order=DRAW_ORDER["route"],
                ),
                static=True,
            )

    # -- frames

    def log_frame(self, frame: FrameLog) -> None:
        """Everything one scene frame shows, at the frame's data time."""
        self._check_open()
        self._add_scene(frame.scene, None)
        rec = self._rec
        rec.set_time(FRAME_TIMELINE, sequence=int(frame.frame))
        rec.set_time(TIME_TIMELINE, duration=float(frame.time_s))
        base = scene_path(frame.scene)
        drawn: set[str] = set()
        other = CLASS_ID[AgentType.OTHER]
        class_ids = np.array(
            [_CLASS_BY_VALUE.get(t, other) for t in frame.agent_types], dtype=np.uint16
        )

        # Agents: one closed box per finite position.
        xy = np.asarray(frame.xy_m, dtype=np.float64)
        at = np.flatnonzero(np.isfinite(xy).all(axis=1))
        if len(at):
            outlines = box_outlines(
                xy[at],
                np.asarray(frame.yaw_rad)[at],
                np.asarray(frame.length_m)[at],
                np.asarray(frame.width_m)[at],
                [frame.agent_types[i] for i in at],
            )
            ids = np.asarray(frame.agent_ids)
            labels = [
                str(ids[i]) if frame.source[i] == "e2e" else f"{ids[i]} ({frame.source[i]})"
                for i in at
            ]
            rec.log(
                f"{base}/{AGENT_BOXES}",
                rr.LineStrips2D(
                    _strips(outlines.reshape(-1, 2), np.full(len(at), outlines.shape[1])),
                    radii=BOX_RADIUS_UI,
                    labels=labels,
                    class_ids=class_ids[at],
                    draw_order=DRAW_ORDER["boxes"],
                ),
            )
            drawn.add(AGENT_BOXES)

        history, _ = _ragged(np.asarray(frame.history_xy_m, dtype=np.float64))
        if not history.empty:
            rec.log(
                f"{base}/{AGENT_HISTORY}",
                rr.LineStrips2D(
                    _strips(history.points, history.counts),
                    radii=HISTORY_RADIUS_UI,
                    class_ids=class_ids[history.rows],
                    show_labels=False,  # the class label is the box's to show
                    draw_order=DRAW_ORDER["history"],
                ),
            )
            drawn.add(AGENT_HISTORY)

        for mean, std, tail, mean_path, std_path, rgba, std_rgba, order in (
            (
                frame.e2e_mean_xy_m,
                frame.e2e_std_xy_m,
                frame.e2e_tail,
                E2E_MEAN,
                E2E_STD,
                _E2E_COLOR,
                _E2E_STD_COLOR,
                "e2e",
            ),
            (
                frame.plan_mean_xy_m,
                frame.plan_std_xy_m,
                frame.plan_tail,
                PLAN_MEAN,
                PLAN_STD,
                _PLAN_COLOR,
                _PLAN_STD_COLOR,
                "plan",
            ),
            (frame.truth_xy_m, None, None, TRUTH, None, _TRUTH_COLOR, None, "truth"),
        ):
            if mean is None:
                continue
            mean = np.asarray(mean, dtype=np.float64)
            strips, _ = _ragged(mean)
            if strips.empty:
                continue
            rec.log(
                f"{base}/{mean_path}",
                rr.LineStrips2D(
                    _strips(strips.points, strips.counts),
                    colors=rgba,
                    radii=PRED_RADIUS_UI,
                    draw_order=DRAW_ORDER[order],
                ),
            )
            drawn.add(mean_path)
            if std is None or std_path is None:
                continue
            std = np.asarray(std, dtype=np.float64)
            mean, std = mean[:, STD_STEPS], std[:, STD_STEPS]
            step_tail = 0.0 if tail is None else np.asarray(tail, dtype=np.float64)[STD_STEPS]
            half = std * region_radii(LEVELS[0], step_tail)[..., None]  # the 1-sigma region
            ok = np.isfinite(mean).all(-1) & np.isfinite(half).all(-1) & (half > 0).all(-1)
            if ok.any():
                rec.log(
                    f"{base}/{std_path}",
                    rr.Ellipses2D(
                        centers=mean[ok],
                        half_sizes=half[ok],
                        colors=std_rgba,
                        line_radii=STD_RADIUS_UI,
                        draw_order=DRAW_ORDER[order],
                    ),
                )
                drawn.add(std_path)

        if frame.mode_rows is not None and frame.mode_mean_xy_m is not None:
            modes, _ = _ragged(np.asarray(frame.mode_mean_xy_m, dtype=np.float64))
            if not modes.empty:
                p = np.asarray(frame.mode_p, dtype=np.float64)[modes.rows]
                colors = np.tile(np.array(E2E_RGBA, dtype=np.uint8), (len(modes.rows), 1))
                colors[:, 3] = np.round(60 + 195 * np.clip(p, 0.0, 1.0)).astype(np.uint8)
                owner = np.asarray(frame.agent_ids)[np.asarray(frame.mode_rows)[modes.rows]]
                rec.log(
                    f"{base}/{MODES}",
                    rr.LineStrips2D(
                        _strips(modes.points, modes.counts),
                        colors=colors,
                        radii=MODE_RADIUS_UI,
                        labels=[
                            f"{a} {frame.mode_routes[j]} {q:.2f}"
                            for a, j, q in zip(owner.tolist(), modes.rows.tolist(), p.tolist())
                        ],
                        show_labels=False,
                        draw_order=DRAW_ORDER["e2e"],
                    ),
                )
                drawn.add(MODES)

        # Whatever was drawn last frame and is not now: cleared, never stale.
        for path in sorted(self._drawn[frame.scene] - drawn):
            rec.log(f"{base}/{path}", rr.Clear(recursive=False))
        self._drawn[frame.scene] = drawn

        for line in frame.switch_events:
            rec.log(f"{base}/{EVENTS}", rr.TextLog(line, level=rr.TextLogLevel.INFO))

        values: dict[str, float] = {}
        score = np.asarray(frame.score, dtype=np.float64)
        for i in np.flatnonzero(np.isfinite(score)):
            values[f"/{base}/agents/{int(frame.agent_ids[i])}/score"] = float(score[i])
        for path, share in ((PLAN_WEIGHT, frame.plan_weight), (CV_WEIGHT, frame.cv_weight)):
            if math.isfinite(share):
                values[f"/{base}/{path}"] = float(share)
        for stage, ms in frame.stages_ms.items():
            if math.isfinite(ms):
                values[f"/{_stage_path(frame.scene, stage)}"] = float(ms)
        self._scalars.append((int(frame.frame), round(float(frame.time_s) * 1e9), values))
        if len(self._scalars) >= self.scalar_batch_frames:
            self._send_scalars()

    def _send_scalars(self) -> None:
        """The buffered scalars as one record batch: one row per frame, one column
        per entity, null where an entity has no value in a frame."""
        rows, self._scalars = self._scalars, []
        paths = list(dict.fromkeys(p for _, _, values in rows for p in values))
        if not paths:
            return
        index_meta = {b"rerun:kind": b"index"}
        fields = [
            pa.field(
                FRAME_TIMELINE, pa.int64(), metadata={**index_meta, b"rerun:index_name": b"frame"}
            ),
            pa.field(
                TIME_TIMELINE,
                pa.duration("ns"),
                metadata={**index_meta, b"rerun:index_name": TIME_TIMELINE.encode()},
            ),
        ]
        arrays: list[pa.Array] = [
            pa.array([r[0] for r in rows], pa.int64()),
            pa.array([r[1] for r in rows], pa.duration("ns")),
        ]
        d = _SCALARS_DESCRIPTOR
        for path in paths:
            column = [values.get(path, math.nan) for _, _, values in rows]
            v = np.array(column, dtype=np.float64)
            ok = np.isfinite(v)
            offsets = np.zeros(len(v) + 1, dtype=np.int32)
            np.cumsum(ok, out=offsets[1:])
            arrays.append(
                pa.ListArray.from_arrays(pa.array(offsets), pa.array(v[ok]), mask=pa.array(~ok))
            )
            fields.append(
                pa.field(
                    f"{path}:{d.component}",
                    pa.list_(pa.float64()),
                    metadata={
                        b"rerun:kind": b"data",
                        b"rerun:entity_path": path.encode(),
                        b"rerun:archetype": str(d.archetype).encode(),
                        b"rerun:component": str(d.component).encode(),
                        b"rerun:component_type": str(d.component_type).encode(),
                    },
                )
            )
        batch = pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))
        rr.send_record_batch(batch, recording=self._rec, index=[FRAME_TIMELINE, TIME_TIMELINE])
