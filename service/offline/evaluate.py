"""Offline evaluation of decision logs (service.decision_log) against the
recordings that were replayed to the service (`hybrid-predict evaluate`).

Join. A frame record (scene, frame, wire ids) is placed in a track file's
ReplayScene (replay.stream.publisher: the same wire ids, case shifts and --loop
offsets as `hybrid-predict replay FILE`): pass p = (frame - first) // span,
the first pass's frame = frame - p * span and its agent id = id - p * L (L the
scene's id stride). The agent-frame's ground truth is `ReplayScene.truth`, the
next FUTURE_FRAMES recorded positions of that pass. An agent-frame is
- *joined* when its frame and agent are in the recording;
- *evaluated* when, moreover, its whole future is recorded (30 consecutive
  frames after it); only evaluated agent-frames enter ADE / FDE, the others are
  counted as excluded.
Log scenes are matched to track files by name (the file's stem, as `replay`
names scenes); with a single track file and a log of a single scene they are
paired whatever the names (a replay run with --scene). A log scene without a
track file is skipped with a warning; a log of which nothing joins is an
error, and so is one whose published predictions are, one step ahead, a median
MISMATCH_STEP_M or more from the recorded positions (the wrong file with
colliding ids and frames).

Per log:
- ADE / FDE of what was published, overall and by source (e2e, plan, cv), over
  the evaluated agent-frames; the share of each source among the joined ones.
- The coverage of the published 1- and 2-sigma regions per source and horizon
  bucket, over every recorded step of the joined agent-frames
  (service.offline.live_coverage; logs with the published stds).
- The e2e prediction of an agent-frame: the published mean where the source is
  e2e, else the log's e2e_mean row (absent for cv agents). It is *bad* when its
  ADE exceeds the threshold: the models' switch_threshold_m in the log header
  (the training mean + 2 std, detectors.base.switch_threshold_m) unless one is
  given. Predictions without a whole recorded future are not judged.
- Episodes, per agent (scene, wire id): an episode opens at a frame f0 where the
  agent is published from e2e and its e2e prediction is bad; later bad e2e
  predictions while on e2e extend it (last bad frame fl). It ends
  - *switched* at the agent's first switch to the planner at fs > f0 with
    fs <= fl + H (H = FUTURE_FRAMES: until then some bad prediction is still
    outstanding); delay = fs - f0 frames, x 100 ms (so at least 1 frame: the
    first observation after f0 is at f0 + 1);
  - *missed* once a logged frame of the agent passes fl + H without a switch
    (a later bad prediction on e2e then opens a new episode);
  - *missed* too when the agent's last logged frame is fl + H or later;
  - *open* when the agent's log ends before fl + H (the log ended, or frames
    were skipped; counted apart from missed).
- Switches to the planner (switch records, plus any e2e -> plan turn of the
  published source without one): *true* when at least one of the agent's judged
  e2e predictions made in [fs - H, fs - 1] (those still outstanding, on which
  the detector could have had evidence) is bad, *false* when some were judged
  and none is bad, *unjudged* when none could be judged. Under the plan policy
  every agent switches at once, so its switches are mostly "false" by design.
  An agent the policy started on the planner (the frame record's
  `started_on_plan`: the stream's record, service.policy) did not switch: its
  first plan row is no switch, and its e2e rows until then (the wait for
  that plan) open no episode.
- When a failure shows (`bad_e2e_visible`), what bounds the switch delay: over
  the bad e2e predictions, the first step (frames after the prediction was
  made) at which its error exceeds VISIBLE_ERROR_M, and, for those published
  from e2e with their stds, the first step at which the recorded position
  leaves the published 2-sigma region (FUTURE_FRAMES + 1: not within the
  horizon). No observation-driven detector can tell a bad prediction from a
  good one much before its error stands out of the good ones' spread.
- What the modes are worth (`modes`; logs with them): over the evaluated
  agent-frames that were published with modes (the other ways the agent may
  take, each with its e2e prediction), the ADE of what was published and the
  least ADE of it and its modes (the minADE over the ways).
- What waiting for a plan costs (`pending_plan`): a switched agent is
  published from its e2e prediction until its plan is in (service.pipeline).
  Per switch, its agent-frames from the switch on that are published from
  e2e, in consecutive frames, until the first plan row (switches with no plan
  row right after are left out): how many of the evaluated agent-frames,
  their ADE, and the ADE of those first plan rows, each counted once per
  pending agent-frame (the plan's ADE had it been in at once, by proxy).

A log named *.part (the service did not close it: still running or crashed) is
evaluated up to its last whole record, with a warning and "complete": false.

Several logs of one replay, compared like with like: service.offline.comparison.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from detectors.base import NEVER, first_crossing
from detectors.calibration import LEVELS, gaussian_radius, normalised_radius, region_radius
from predictors.prediction import Prediction, ade_m, displacement_m, fde_m
from replay.sources import load_sources
from replay.stream.scene import ReplayScene, scene_from_source
from replay.stream.wire import decode_array
from replay.types import FRAME_PERIOD_MS, FUTURE_FRAMES, Source
from service.decision_log import read_decision_log
from service.offline.live_coverage import coverage_by_source

REPORT_VERSION: Final = 2  # 2: rows over the common agent-frames, ADE differences
HORIZON: Final = FUTURE_FRAMES
MISMATCH_STEP_M: Final = 10.0
VISIBLE_ERROR_M: Final = 0.5  # bad_e2e_visible: the error that makes a failure plain
SOURCES: Final = tuple(s.value for s in Source)  # the published sources, by code
VERDICTS: Final = ("true", "false", "unjudged")
CONFIDENCE: Final = 0.95
DEFAULT_BOOTSTRAP: Final = 1000
KEY_DTYPE: Final = np.dtype([("track", np.int64), ("frame", np.int64), ("agent", np.int64)])


class EvaluationError(ValueError):
    """An input that cannot be evaluated; the message names the file."""


@dataclass(frozen=True, eq=False)
class TrackScene:
    """A recording as the replay publishes it (its file, or the files of one
    recording replayed as one scene), and where its frames lie."""

    paths: tuple[Path, ...]
    name: str
    scene: ReplayScene

    @property
    def label(self) -> str:
        """The files, for messages: `a.csv` or `a.csv + b.csv`."""
        return " + ".join(str(p) for p in self.paths)

    def locate(self, frame: int) -> tuple[int, int] | None:
        """(pass, frame index) of a wire frame id, or None if not in the recording."""
        offset = frame - self.scene.first_frame
        if offset < 0:
            return None
        return divmod(offset, self.scene.span)


def load_track_scene(path: Path | Sequence[Path], name: str) -> TrackScene:
    """The scene `hybrid-predict replay PATH` publishes (scene name `name`);
    several paths: the files of one recording, as `replay FILE... --scene
    NAME` publishes them (replay.sources.load_sources)."""
    from replay.interaction import TrackFileError
    from replay.maps import MapFileError

    paths = (Path(path),) if isinstance(path, (str, Path)) else tuple(Path(p) for p in path)
    label = " + ".join(str(p) for p in paths)
    try:
        scene = scene_from_source(load_sources(paths), name)
    except (TrackFileError, MapFileError) as exc:
        raise EvaluationError(str(exc)) from None
    except OSError as exc:
        raise EvaluationError(f"{label}: cannot read it ({exc.strerror or exc})") from None
    except ValueError as exc:
        text = str(exc)
        raise EvaluationError(text if text.startswith(label) else f"{label}: {text}") from None
    return TrackScene(paths, name, scene)


# ------------------------------------------------------------------ reading a log


@dataclass
class _Joined:
    """Per joined agent-frame scalars of one log (lists while reading)."""

    scene: list[int] = field(default_factory=list)
    agent: list[np.ndarray] = field(default_factory=list)
    recorded: list[np.ndarray] = field(default_factory=list)  # the first pass's agent id
    frame: list[np.ndarray] = field(default_factory=list)
    source: list[np.ndarray] = field(default_factory=list)  # index into SOURCES, 3 other
    ade: list[np.ndarray] = field(default_factory=list)  # published, NaN unless evaluated
    fde: list[np.ndarray] = field(default_factory=list)
    e2e_ade: list[np.ndarray] = field(default_factory=list)  # NaN: no e2e or not evaluated
    e2e_fde: list[np.ndarray] = field(default_factory=list)
    step1_m: list[np.ndarray] = field(default_factory=list)  # NaN where unknown
    radius: list[np.ndarray] = field(default_factory=list)  # (n, F) live_coverage, NaN: none
    # bad_e2e_visible: the first step of the e2e prediction's error over
    # VISIBLE_ERROR_M (_steps_until), NaN where not judged
    e2e_error_step: list[np.ndarray] = field(default_factory=list)
    # the least ADE of the published prediction and the agent's modes (NaN: no modes)
    nearest_ade: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        sizes = [len(a) for a in self.agent]
        out: dict[str, np.ndarray] = {
            "scene": np.repeat(np.asarray(self.scene, dtype=np.int64), sizes)
        }
        names = ("agent", "recorded", "frame", "source", "ade", "fde", "e2e_ade", "e2e_fde")
        for name in (*names, "step1_m", "e2e_error_step", "nearest_ade"):
            parts = getattr(self, name)
            out[name] = np.concatenate(parts) if parts else np.zeros(0)
        for name in ("agent", "recorded", "frame", "source"):
            out[name] = out[name].astype(np.int64)
        out["radius"] = np.concatenate(self.radius) if self.radius else np.zeros((0, FUTURE_FRAMES))
        return out


def _source_codes(sources: Sequence[str]) -> np.ndarray:
    return np.array([SOURCES.index(s) if s in SOURCES else 3 for s in sources], dtype=np.int64)


def _join_record(
    rec: dict[str, Any], where: str, track: TrackScene, scene_index: int, out: _Joined
) -> tuple[int, int]:
    """Add one frame record's joined agent-frames to `out`; (logged, joined)."""
    try:
        ids = np.asarray(rec["ids"], dtype=np.int64)
        sources = list(rec["source"])
        mean = decode_array(rec["mean"], "mean").astype(np.float64)
        e2e_ids = list(rec["e2e_ids"])
        e2e_rows = decode_array(rec["e2e_mean"], "e2e_mean").astype(np.float64)
        frame = int(rec["frame"])
    except (KeyError, TypeError, ValueError) as exc:
        raise EvaluationError(f"{where}: malformed frame record ({exc!r})") from None
    n = len(ids)
    if (
        len(sources) != n
        or mean.shape != (n, FUTURE_FRAMES, 2)
        or e2e_rows.shape != (len(e2e_ids), FUTURE_FRAMES, 2)
    ):
        raise EvaluationError(f"{where}: frame {frame}: arrays disagree with the ids")
    placed = track.locate(frame)
    if placed is None or n == 0:
        return n, 0
    loop, index = placed
    truth = track.scene.truth(loop, index)
    row_of = {a: i for i, a in enumerate(truth.ids)}
    rows = np.array([row_of.get(int(a), -1) for a in ids], dtype=np.int64)
    keep = rows >= 0
    if not keep.any():
        return n, 0
    code = _source_codes(sources)
    e2e = np.full_like(mean, np.nan)
    e2e[code == 0] = mean[code == 0]
    where_id = {int(a): i for i, a in enumerate(ids)}
    for j, agent in enumerate(e2e_ids):
        i = where_id.get(int(agent))
        if i is not None:
            e2e[i] = e2e_rows[j]
    ids, code, mean, e2e, rows = ids[keep], code[keep], mean[keep], e2e[keep], rows[keep]
    future = truth.future_xy_m[rows].astype(np.float64)
    valid = truth.future_valid[rows]
    full = valid.all(axis=1)
    nan = np.full(len(ids), np.nan)
    ade, fde = nan.copy(), nan.copy()
    e2e_ade, e2e_fde, error_step = nan.copy(), nan.copy(), nan.copy()
    if full.any():
        ade[full], fde[full] = ade_m(mean[full], future[full]), fde_m(mean[full], future[full])
        judged = full & np.isfinite(e2e[:, 0, 0])
        if judged.any():
            error = displacement_m(e2e[judged], future[judged])
            e2e_ade[judged], e2e_fde[judged] = error.mean(axis=1), error[:, -1]
            error_step[judged] = _steps_until(error, VISIBLE_ERROR_M)
    step1 = np.where(valid[:, 0], np.hypot(*(mean[:, 0] - future[:, 0]).T), np.nan)
    nearest = _nearest_mode_ade(rec, where, frame, ids, future, np.asarray(full), ade)
    radius = np.full((len(ids), FUTURE_FRAMES), np.nan)
    if "std" in rec:
        try:
            std = decode_array(rec["std"], "std").astype(np.float64)[keep]
        except (TypeError, ValueError) as exc:
            raise EvaluationError(f"{where}: malformed std ({exc!r})") from None
        if std.shape != mean.shape:
            raise EvaluationError(f"{where}: frame {frame}: std disagrees with the ids")
        try:
            published = Prediction(mean, std)
        except ValueError as exc:  # a std not > 0
            raise EvaluationError(f"{where}: frame {frame}: {exc}") from None
        tail = np.zeros(mean.shape[:2])
        if "tail" in rec:
            try:
                tail = decode_array(rec["tail"], "tail").astype(np.float64)[keep]
            except (TypeError, ValueError) as exc:
                raise EvaluationError(f"{where}: malformed tail ({exc!r})") from None
            if tail.shape != mean.shape[:2]:
                raise EvaluationError(f"{where}: frame {frame}: tail disagrees with the ids")
        # as a Gaussian's radius: the published t's regions are the Gaussian's there
        radius = np.where(
            valid, gaussian_radius(normalised_radius(published, future), tail), np.nan
        )
    out.scene.append(scene_index)
    out.agent.append(ids)
    out.recorded.append(ids - loop * track.scene.id_stride)
    out.frame.append(np.full(len(ids), frame, dtype=np.int64))
    out.source.append(code)
    out.ade.append(ade)
    out.fde.append(fde)
    out.e2e_ade.append(e2e_ade)
    out.e2e_fde.append(e2e_fde)
    out.step1_m.append(step1)
    out.radius.append(radius)
    out.e2e_error_step.append(error_step)
    out.nearest_ade.append(nearest)
    return n, int(keep.sum())


def _nearest_mode_ade(
    rec: dict[str, Any],
    where: str,
    frame: int,
    ids: np.ndarray,
    future: np.ndarray,
    full: np.ndarray,
    ade: np.ndarray,
) -> np.ndarray:
    """(n,) for each joined agent with modes and a whole future, the least ADE
    of its published prediction and its modes' means; NaN elsewhere (and in
    logs written before modes)."""
    nearest = np.full(len(ids), np.nan)
    if "mode_ids" not in rec:
        return nearest
    try:
        owners = np.asarray(rec["mode_ids"], dtype=np.int64)
        means = decode_array(rec["mode_mean"], "mode_mean").astype(np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise EvaluationError(f"{where}: malformed modes ({exc!r})") from None
    if means.shape != (len(owners), FUTURE_FRAMES, 2):
        raise EvaluationError(f"{where}: frame {frame}: mode_mean disagrees with mode_ids")
    row_of = {int(a): i for i, a in enumerate(ids)}
    rows = np.array([row_of.get(int(a), -1) for a in owners], dtype=np.int64)
    scored = rows >= 0
    scored[scored] &= full[rows[scored]]
    if not scored.any():
        return nearest
    rows = rows[scored]
    mode_ade = ade_m(means[scored], future[rows])
    nearest[rows] = ade[rows]
    np.minimum.at(nearest, rows, mode_ade)
    return nearest


def _steps_until(values: np.ndarray, threshold: float) -> np.ndarray:
    """(n,) the first step (1-based) at which each row of the (n, F) values
    exceeds the threshold (detectors.base.first_crossing), F + 1 where none does."""
    step = first_crossing(values, threshold)
    return np.where(step == NEVER, values.shape[1] + 1, step).astype(float)


def _match_scenes(
    log_scenes: Sequence[str], tracks: Sequence[TrackScene]
) -> tuple[dict[str, int], list[str]]:
    """Log scene -> index into `tracks` (module docstring), and the unmatched."""
    by_name = {t.name: i for i, t in enumerate(tracks)}
    if len(tracks) == 1 and len(log_scenes) == 1:
        return {log_scenes[0]: 0}, []
    matched = {s: by_name[s] for s in log_scenes if s in by_name}
    return matched, [s for s in log_scenes if s not in by_name]


# ------------------------------------------------------------------ statistics


def mean_or_none(values: np.ndarray) -> float | None:
    """The mean of the finite values, None when there is none."""
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else None


def distribution(values: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """count, p50, p90, max, mean (None when empty)."""
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"count": 0, "p50": None, "p90": None, "max": None, "mean": None}
    p50, p90 = np.percentile(a, [50, 90])
    return {
        "count": int(a.size),
        "p50": float(p50),
        "p90": float(p90),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


@dataclass
class AgentRows:
    """One agent's rows in frame order: frames, source codes (index into
    SOURCES) and its e2e verdicts."""

    frames: np.ndarray
    source: np.ndarray
    bad: np.ndarray  # 1 bad, 0 good, -1 not judged / no e2e prediction


@dataclass(frozen=True)
class Episode:
    """An agent's bad episode (module docstring): first and last bad e2e frame,
    the switch frame (None unless switched) and the outcome."""

    f0: int
    last_bad: int
    switch_frame: int | None
    outcome: str  # "switched", "missed", "open"

    @property
    def delay_frames(self) -> int | None:
        return None if self.switch_frame is None else self.switch_frame - self.f0


def pending_plan_rows(
    agent: AgentRows, switch_frames: Sequence[int]
) -> list[tuple[list[int], int]]:
    """Per switch frame, the agent's rows published from e2e from it on, in
    consecutive frames, and the row of the first plan after them (module
    docstring, pending_plan); switches with no such plan row are left out."""
    e2e, plan = SOURCES.index("e2e"), SOURCES.index("plan")
    frames, source = agent.frames, agent.source
    out = []
    for fs in switch_frames:
        k = int(np.searchsorted(frames, fs))
        pending: list[int] = []
        while k < len(frames) and frames[k] == fs + len(pending) and source[k] == e2e:
            pending.append(k)
            k += 1
        if pending and k < len(frames) and frames[k] == fs + len(pending) and source[k] == plan:
            out.append((pending, k))
    return out


def episodes_and_switches(
    agent: AgentRows,
    switch_frames: set[int],
    horizon: int = HORIZON,
    start_frames: set[int] | frozenset[int] = frozenset(),
) -> tuple[list[Episode], list[tuple[int, str]]]:
    """One agent's episodes and its switches to the planner with their verdicts
    ("true", "false", "unjudged"), in frame order (module docstring).
    start_frames: where the policy started the agent on the planner (the
    stream's record, no switch): its rows until the first plan row are its
    wait for that plan, no e2e choice, and that plan row no switch."""
    frames, source, bad = agent.frames, agent.source, agent.bad
    plan = SOURCES.index("plan")
    turned = {
        int(frames[k])
        for k in range(len(frames))
        if source[k] == plan and (k == 0 or source[k - 1] != plan)
    }
    # The service plans after publishing: a switch recorded at fs is published
    # from the planner from a later frame on. That first plan row is the same
    # switch, not another one (no plan row lies between the record and it).
    # Likewise after a start.
    plan_frames = frames[source == plan]
    waiting = np.zeros(len(frames), dtype=bool)
    for fs in start_frames:
        first_plan = plan_frames[plan_frames >= fs]
        waiting |= (frames >= fs) & (frames < (first_plan[0] if len(first_plan) else np.inf))
    records = sorted(set(switch_frames) | set(start_frames))
    for t in sorted(turned - set(records)):
        before = [fs for fs in records if fs < t]
        if before and not np.any((plan_frames >= before[-1]) & (plan_frames < t)):
            turned.discard(t)
    switches = sorted(set(switch_frames) | (turned - set(start_frames)))
    judged_frames = frames[bad >= 0]
    bad_frames = frames[bad == 1]
    verdicts: list[tuple[int, str]] = []
    for fs in switches:
        lo = np.searchsorted(judged_frames, fs - horizon)
        hi = np.searchsorted(judged_frames, fs)  # made before fs
        if hi == lo:
            verdicts.append((fs, "unjudged"))
        elif np.any((bad_frames >= fs - horizon) & (bad_frames < fs)):
            verdicts.append((fs, "true"))
        else:
            verdicts.append((fs, "false"))
    episodes: list[Episode] = []
    opened: tuple[int, int] | None = None  # (f0, last bad)
    pending = iter(switches)
    next_switch = next(pending, None)
    for k in range(len(frames)):
        f = int(frames[k])
        if opened is not None and f > opened[1] + horizon:
            episodes.append(Episode(*opened, None, "missed"))
            opened = None
        while next_switch is not None and next_switch < f:
            next_switch = next(pending, None)
        if next_switch == f:
            if opened is not None:
                episodes.append(Episode(*opened, f, "switched"))
                opened = None
            next_switch = next(pending, None)
        if source[k] == 0 and bad[k] == 1 and not waiting[k]:
            opened = (f, f) if opened is None else (opened[0], f)
    if opened is not None:  # did the detector see every observation of its bad predictions?
        seen_all = int(frames[-1]) >= opened[1] + horizon
        episodes.append(Episode(*opened, None, "missed" if seen_all else "open"))
    return episodes, verdicts


# ------------------------------------------------------------------ one log


def _records(path: Path) -> Iterator[dict[str, Any]]:
    """The log's records, read errors as EvaluationError naming the file."""
    try:
        for record in read_decision_log(path):
            if not isinstance(record, dict):
                raise EvaluationError(f"{path}: a record is not a map")
            yield record
    except OSError as exc:
        raise EvaluationError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except EvaluationError:
        raise
    except ValueError as exc:
        text = str(exc)
        raise EvaluationError(text if text.startswith(str(path)) else f"{path}: {text}") from None


@dataclass
class _Scan:
    header: dict[str, Any]
    end: dict[str, Any] | None
    frames: int
    scenes: list[str]


def _scan(path: Path) -> _Scan:
    """A first pass over the log (it is read twice rather than held in memory)."""
    if not path.exists():
        part = path.with_name(path.name + ".part")
        hint = f" ({part} does: the service has not closed it; give it to evaluate it)"
        raise EvaluationError(f"{path}: no such decision log" + (hint if part.exists() else ""))
    header: dict[str, Any] = {}
    end = None
    frames = 0
    scenes: dict[str, None] = {}
    for record in _records(path):
        kind = record.get("kind")
        if kind == "header":
            header = record
        elif kind == "frame":
            frames += 1
            scenes[str(record.get("scene"))] = None
        elif kind == "end":
            end = record
    return _Scan(header, end, frames, list(scenes))


@dataclass(frozen=True)
class ScoredFrames:
    """One log's evaluated agent-frames, one per key (sorted by key)."""

    key: np.ndarray  # KEY_DTYPE: track file index, wire frame, wire agent id
    recorded: np.ndarray  # the recorded agent id (the first pass's wire id)
    source: np.ndarray  # index into SOURCES, 3 other
    ade: np.ndarray
    fde: np.ndarray
    e2e_ade: np.ndarray  # NaN where no e2e prediction
    e2e_fde: np.ndarray
    bad: np.ndarray  # bool: the e2e prediction is judged bad

    def take(self, index: np.ndarray) -> ScoredFrames:
        return ScoredFrames(*(getattr(self, f)[index] for f in self.__dataclass_fields__))


def evaluate_log(
    path: Path, tracks: Sequence[TrackScene], bad_ade_m: float | None = None, stream: int = 1
) -> dict[str, Any]:
    """The report of one decision log (module docstring); EvaluationError when it
    cannot be evaluated."""
    return score_log(path, tracks, bad_ade_m, stream)[0]


def score_log(
    path: Path, tracks: Sequence[TrackScene], bad_ade_m: float | None = None, stream: int = 1
) -> tuple[dict[str, Any], ScoredFrames]:
    """`evaluate_log`'s report and the agent-frames it scored, for comparing
    logs over the agent-frames they share (service.offline.comparison).
    stream: which stream of each scene is scored where a recording was
    replayed into the serve run more than once (1: the first)."""
    if stream < 1:
        raise EvaluationError(f"the stream to evaluate is counted from 1, got {stream}")
    path = Path(path)
    scan = _scan(path)
    header, end = scan.header, scan.end
    warnings: list[str] = []
    complete = end is not None
    if not complete:
        warnings.append(
            f"{path}: incomplete log (the service has not closed it); "
            f"evaluating its {scan.frames} whole frame records"
        )
    if bad_ade_m is None:
        models = header.get("models")
        value = models.get("switch_threshold_m") if isinstance(models, dict) else None
        if not isinstance(value, (int, float)) or not np.isfinite(value):
            raise EvaluationError(
                f"{path}: the header has no models.switch_threshold_m; give --bad-ade-m"
            )
        threshold, threshold_from = float(value), "log header (models.switch_threshold_m)"
    else:
        threshold, threshold_from = float(bad_ade_m), "--bad-ade-m"

    if scan.frames == 0:
        raise EvaluationError(f"{path}: the log has no frame records (nothing was predicted)")
    log_scenes = scan.scenes
    matched, unmatched = _match_scenes(log_scenes, tracks)
    for s in unmatched:
        warnings.append(f"{path}: scene {s!r} has no track file; skipped")
    scene_ids = {s: i for i, s in enumerate(matched)}
    joined = _Joined()
    switch_sets: dict[tuple[int, int], set[int]] = {}
    start_sets: dict[tuple[int, int], set[int]] = {}
    detector_steps: list[float] = []
    logged = joined_n = 0
    switches_back = 0
    frames_read = 0  # a log still being written may have grown since the scan
    # a scene's frames rise within a stream; one at or before the scene's last
    # is a later stream of it (the recording replayed again into this serve
    # run): only stream `stream` is evaluated, the others counted
    last_frame: dict[str, int] = {}
    streams: dict[str, int] = {}  # scene -> its streams so far
    other_records = other_agent_frames = 0
    for rec in _records(path):
        if rec.get("kind") != "frame":
            continue
        frames_read += 1
        scene = str(rec.get("scene"))
        if scene not in matched:
            continue
        where = f"{path}: frame record of scene {scene!r}"
        frame = rec.get("frame")
        if not isinstance(frame, int):
            raise EvaluationError(f"{where}: frame {frame!r} is not an integer")
        if scene not in last_frame or frame <= last_frame[scene]:  # a stream starts
            streams[scene] = streams.get(scene, 0) + 1
        last_frame[scene] = frame
        if streams[scene] != stream:
            other_records += 1
            other_agent_frames += len(rec.get("ids") or ())
            continue
        n, j = _join_record(rec, where, tracks[matched[scene]], scene_ids[scene], joined)
        logged += n
        joined_n += j
        try:
            for agent_id, to_source, _, steps in rec.get("switches") or ():
                if to_source == "plan":
                    who_switched = (scene_ids[scene], int(agent_id))
                    switch_sets.setdefault(who_switched, set()).add(frame)
                    detector_steps.append(float(steps))
                elif to_source == "e2e":
                    switches_back += 1
            for agent_id in rec.get("started_on_plan") or ():
                start_sets.setdefault((scene_ids[scene], int(agent_id)), set()).add(frame)
        except (TypeError, ValueError) as exc:
            raise EvaluationError(
                f"{where}: malformed switches or started_on_plan ({exc})"
            ) from None
    repeated = {s: n for s, n in streams.items() if n > 1}
    if repeated:
        counts = ", ".join(f"{s} {n}" for s, n in sorted(repeated.items()))
        warnings.append(
            f"{path}: scene(s) streamed more than once into the serve run (a recording "
            f"replayed again; streams: {counts}): stream {stream} is evaluated, "
            f"{other_records} frame records ({other_agent_frames} agent-frames) of the "
            "others are not (evaluate --stream N picks another)"
        )
    if streams and max(streams.values()) < stream:
        raise EvaluationError(
            f"{path}: no scene was streamed {stream} times (streams: "
            + ", ".join(f"{s} {n}" for s, n in sorted(streams.items()))
            + ")"
        )
    files = ", ".join(tracks[i].label for i in sorted(set(matched.values())))
    if not matched:
        names = ", ".join(repr(s) for s in log_scenes) or "none"
        raise EvaluationError(
            f"{path}: none of its scenes ({names}) has a track file among --tracks "
            f"({', '.join(t.label for t in tracks)})"
        )
    if joined_n == 0:
        raise EvaluationError(
            f"{path}: no agent-frame of the log is in {files} "
            "(wrong track file, or not the file that was replayed)"
        )
    a = joined.arrays()
    step1 = a["step1_m"][np.isfinite(a["step1_m"])]
    step1_median = float(np.median(step1)) if step1.size else None
    if step1_median is not None and step1_median >= MISMATCH_STEP_M:
        raise EvaluationError(
            f"{path}: its predictions are a median {step1_median:.1f} m from the recorded "
            f"positions one frame ahead: {files} is not the file that was replayed"
        )
    if joined_n < logged:
        warnings.append(
            f"{path}: {logged - joined_n} of {logged} logged agent-frames are not in {files}"
        )

    evaluated = np.isfinite(a["ade"])
    by_source: dict[str, Any] = {}
    for code, name in enumerate(SOURCES):
        on = a["source"] == code
        by_source[name] = {
            "agent_frames": int(on.sum()),
            "share": float(on.mean()),
            "evaluated": int((on & evaluated).sum()),
            "ade_m": mean_or_none(a["ade"][on]),
            "fde_m": mean_or_none(a["fde"][on]),
        }
    other = a["source"] == 3
    if other.any():
        by_source["other"] = {"agent_frames": int(other.sum()), "share": float(other.mean())}
    judged = np.isfinite(a["e2e_ade"])
    is_bad = judged & (a["e2e_ade"] > threshold)
    # the bad predictions published from e2e with their stds (bad_e2e_visible)
    bad_radius = a["radius"][is_bad & (a["source"] == 0) & np.isfinite(a["radius"][:, 0])]

    scene_names = list(matched)
    episode_list: list[dict[str, Any]] = []
    switch_list: list[dict[str, Any]] = []
    order = np.lexsort((a["frame"], a["agent"], a["scene"]))
    key = np.stack([a["scene"][order], a["agent"][order]], axis=1)
    starts = np.flatnonzero(np.r_[True, np.any(np.diff(key, axis=0) != 0, axis=1)])
    ends = np.r_[starts[1:], len(order)]
    bad_code = np.where(judged, is_bad.astype(np.int64), -1)
    pending_ade: list[float] = []
    first_plan_ade: list[float] = []
    for start, stop in zip(starts, ends):
        rows = order[start:stop]
        scene_i, agent_id = int(key[start, 0]), int(key[start, 1])
        agent = AgentRows(a["frame"][rows], a["source"][rows], bad_code[rows])
        episodes, verdicts = episodes_and_switches(
            agent,
            switch_sets.get((scene_i, agent_id), set()),
            start_frames=start_sets.get((scene_i, agent_id), set()),
        )
        for pending, plan_row in pending_plan_rows(agent, [f for f, _ in verdicts]):
            ade = a["ade"][rows[pending]]
            ade = ade[np.isfinite(ade)]  # evaluated agent-frames, as every ADE here
            if len(ade) and np.isfinite(a["ade"][rows[plan_row]]):
                pending_ade += ade.tolist()
                first_plan_ade += [float(a["ade"][rows[plan_row]])] * len(ade)
        who: dict[str, Any] = {"scene": scene_names[scene_i], "agent": agent_id}
        episode_list += [
            who
            | {
                "first_bad_frame": ep.f0,
                "last_bad_frame": ep.last_bad,
                "switch_frame": ep.switch_frame,
                "delay_frames": ep.delay_frames,
                "outcome": ep.outcome,
            }
            for ep in episodes
        ]
        switch_list += [who | {"frame": f, "verdict": v} for f, v in verdicts]
    track_of_scene = np.array([matched[name] for name in scene_names], dtype=np.int64)
    keys = np.empty(int(evaluated.sum()), dtype=KEY_DTYPE)
    keys["track"] = track_of_scene[a["scene"][evaluated]]
    keys["frame"] = a["frame"][evaluated]
    keys["agent"] = a["agent"][evaluated]
    keys, first = np.unique(keys, return_index=True)  # (unique already: sorted)
    rows_of = np.flatnonzero(evaluated)[first]
    scored = ScoredFrames(
        keys,
        a["recorded"][rows_of],
        a["source"][rows_of],
        a["ade"][rows_of],
        a["fde"][rows_of],
        a["e2e_ade"][rows_of],
        a["e2e_fde"][rows_of],
        is_bad[rows_of],
    )
    delays = [ep["delay_frames"] for ep in episode_list if ep["outcome"] == "switched"]
    outcomes = [ep["outcome"] for ep in episode_list]
    verdict_counts = {v: sum(sw["verdict"] == v for sw in switch_list) for v in VERDICTS}
    delay_frames = distribution(delays)
    delay_ms = {
        k: (v if k == "count" or v is None else v * FRAME_PERIOD_MS)
        for k, v in delay_frames.items()
    }
    return {
        "file": str(path),
        "complete": complete,
        "policy": header.get("policy"),
        "instance": header.get("instance"),
        "detector": header.get("detector"),
        "detector_threshold": _json_float(header.get("threshold")),
        "bad_ade_m": threshold,
        "bad_ade_from": threshold_from,
        "scenes": {s: tracks[i].label for s, i in matched.items()},
        "unmatched_scenes": unmatched,
        "frame_records": frames_read,
        "counters": (end or {}).get("counters", {}),
        "agent_frames": {
            "logged": logged,
            "joined": joined_n,
            "not_in_recording": logged - joined_n,
            "evaluated": int(evaluated.sum()),
            "excluded_incomplete_future": int(joined_n - evaluated.sum()),
        },
        "ade_m": mean_or_none(a["ade"]),
        "fde_m": mean_or_none(a["fde"]),
        "by_source": by_source,
        "e2e": {
            "evaluated": int(judged.sum()),
            "ade_m": mean_or_none(a["e2e_ade"]),
            "fde_m": mean_or_none(a["e2e_fde"]),
            "bad": int(is_bad.sum()),
            "bad_share": float(is_bad.sum() / judged.sum()) if judged.any() else None,
        },
        "switches": {"to_plan": len(switch_list), "to_e2e": switches_back, **verdict_counts},
        "episodes": {
            "count": len(episode_list),
            "switched": len(delays),
            "missed": outcomes.count("missed"),
            "open_at_end": outcomes.count("open"),
        },
        "delay_frames": delay_frames,
        "delay_ms": delay_ms,
        "detector_steps": distribution(detector_steps),
        "pending_plan": {
            "agent_frames": len(pending_ade),
            "share": len(pending_ade) / int(evaluated.sum()) if evaluated.any() else None,
            "ade_m": mean_or_none(np.asarray(pending_ade)),
            "first_plan_ade_m": mean_or_none(np.asarray(first_plan_ade)),
        },
        "bad_e2e_visible": {
            "error_over_m": VISIBLE_ERROR_M,
            "steps_to_error": distribution(a["e2e_error_step"][is_bad]),
            "steps_outside_2_sigma": distribution(
                _steps_until(bad_radius, region_radius(LEVELS[1]))
            ),
        },
        "modes": {
            "agent_frames": int(np.isfinite(a["nearest_ade"]).sum()),
            "ade_m": mean_or_none(a["ade"][np.isfinite(a["nearest_ade"])]),
            "nearest_ade_m": mean_or_none(a["nearest_ade"]),
        },
        "coverage": coverage_by_source(a["radius"], a["source"], SOURCES),
        "step1_error_m_median": step1_median,
        "episode_list": episode_list,
        "switch_list": switch_list,
        "warnings": warnings,
    }, scored


def _json_float(value: Any) -> float | None:
    if not isinstance(value, (int, float)) or not np.isfinite(value):
        return None
    return float(value)
