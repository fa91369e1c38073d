"""What the learned detectors (GAN, classifier) share: their inputs in the
target's local frame, input standardisation, and their model files.

Local frame. Every coordinate is relative to the target's current position (the
last history frame), as the predictors' inputs are (predictors.lstm.batch). The axes
are chosen by `LocalFrame`:

- CENTRED: world axes (the social LSTM's default frame; absolute headings show);
- HEADING: +x is the target's current heading (Sample.current_heading_rad), so a
  history, the path ahead and a prediction look the same whichever way the road
  runs: only the shape of the motion (speed, acceleration, curvature, jitter)
  and its relation to the road remain. The detectors' default (see gan.py and
  classifier.py for why);
- PATH_ALIGNED: +x is the reference path's direction at the target
  (predictors.lstm.batch.Frame.PATH_ALIGNED); needs a path projection per sample.

The path ahead is the one predictors.lstm.batch gives the predictors: the same arc
length on the path (predictors.lstm.batch.path_s_now_m, vectorised over the samples
that share a path object) and the same points, grouped by path object here too.

Model files are predictors.lstm.model_io's weights files (write_weights_file /
read_weights_file): one torch file of plain data that
torch.load(weights_only=True) reads without executing code,

    {"format": "<format name>", "format_version": 1,
     "metadata_json": "<JSON text>", "state_dict": {name: tensor}},

written to a temporary file in the target's folder, fsynced, then renamed over
the target (a reader sees the old file or the complete new one). The metadata
of a detector's file (`save_detector`, `read_detector_file`): the detector's
name, its config, seed, threshold, training data fingerprint, training report,
the code version and the time written. Reading refuses another format or
version, configurations with unknown or missing keys and weights that do not
fit the configuration, with model_io.ModelFileError (a ValueError) naming what
is wrong.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from datetime import datetime, timezone
from enum import Enum
from pathlib import Path
from typing import Any, Final, Generic, Protocol, TextIO, TypeVar

import numpy as np
import torch

from detectors.base import DetectorInputs
from predictors.lstm.batch import path_s_now_m
from predictors.lstm.model_io import (
    ModelFileError,
    code_version,
    read_weights_file,
    write_weights_file,
)
from replay.arrays import FloatArray
from replay.types import Sample

MIN_SCALE: Final = 1e-3


class LocalFrame(str, Enum):
    """The axes of the local frame (module docstring)."""

    CENTRED = "centred"
    HEADING = "heading"
    PATH_ALIGNED = "path_aligned"


def parse_frame(value: LocalFrame | str, where: str) -> LocalFrame:
    try:
        return LocalFrame(value)
    except ValueError:
        raise ValueError(
            f"{where} must be one of {[f.value for f in LocalFrame]}, got {value!r}"
        ) from None


def stack_histories(
    samples: Sequence[Sample], where: str, history_frames: int | None = None
) -> FloatArray:
    """(B, H, 2) world histories of the samples' targets; ValueError naming what
    is wrong where the samples are empty, disagree in H, differ from
    `history_frames` or carry non-finite positions."""
    if len(samples) == 0:
        raise ValueError(f"{where}: no samples")
    lengths = sorted({s.history_xy_m.shape[0] for s in samples})
    if len(lengths) > 1:
        raise ValueError(f"{where}: samples have histories of {lengths} frames, want one length")
    if history_frames is not None and lengths[0] != history_frames:
        raise ValueError(
            f"{where}: histories have {lengths[0]} frames, the detector expects "
            f"{history_frames} (history_frames)"
        )
    if lengths[0] < 3:
        raise ValueError(f"{where}: histories need at least 3 frames, got {lengths[0]}")
    xy = np.stack([s.history_xy_m for s in samples]).astype(np.float64)
    if not np.isfinite(xy).all():
        bad = int(np.flatnonzero(~np.isfinite(xy).all(axis=(1, 2)))[0])
        raise ValueError(f"{where}: sample {bad} has a non-finite history position")
    return xy


def rotation_of(heading_rad: FloatArray) -> FloatArray:
    """(B, 2, 2) rotations whose columns are the local axes in world coordinates
    (+x along `heading_rad`): local = world @ rotation (predictors.lstm.batch's form)."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def current_headings(samples: Sequence[Sample], where: str) -> FloatArray:
    """(B,) Sample.current_heading_rad; ValueError naming a non-finite one."""
    heading = np.array([s.current_heading_rad for s in samples], dtype=np.float64)
    if not np.isfinite(heading).all():
        bad = int(np.flatnonzero(~np.isfinite(heading))[0])
        raise ValueError(f"{where}: sample {bad} has a non-finite current_heading_rad")
    return heading


def local_histories(
    samples: Sequence[Sample],
    frame: LocalFrame,
    where: str,
    history_frames: int | None = None,
) -> FloatArray:
    """(B, H, 2) each target's history in its local frame (it ends at the origin)."""
    if frame is LocalFrame.PATH_ALIGNED:  # needs the path projection
        return local_scene_parts(samples, frame, where, history_frames, path_points=1)[0]
    xy = stack_histories(samples, where, history_frames)
    centred = xy - xy[:, -1:]
    if frame is LocalFrame.CENTRED:
        return centred
    return np.einsum("bti,bij->btj", centred, rotation_of(current_headings(samples, where)))


def path_ahead_m(
    samples: Sequence[Sample], s_m: FloatArray, points: int, step_m: float
) -> tuple[FloatArray, FloatArray]:
    """(B, P, 2) world points of each path every `step_m` from s, and (B,) the
    path heading at s (predictors.lstm.batch's path points), grouped by path object."""
    ahead = np.arange(points) * step_m
    xy = np.empty((len(samples), points, 2))
    heading = np.empty(len(samples))
    groups: dict[int, list[int]] = {}
    for i, smp in enumerate(samples):
        groups.setdefault(id(smp.reference_path), []).append(i)
    for members in groups.values():
        path = samples[members[0]].reference_path
        xy[members] = path.point(s_m[members, None] + ahead)
        heading[members] = path.heading_rad(s_m[members])
    return xy, heading


def local_scene_parts(
    samples: Sequence[Sample],
    frame: LocalFrame,
    where: str,
    history_frames: int | None = None,
    path_points: int = 20,
    path_step_m: float = 2.0,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """History (B, H, 2), path ahead (B, P, 2) in the local frame, and the frame
    itself: origin (B, 2) and rotation (B, 2, 2) (local = (world - origin) @ rotation)."""
    xy = stack_histories(samples, where, history_frames)
    origin = xy[:, -1]
    s_now = path_s_now_m([s.reference_path for s in samples], xy)
    path_world, path_heading = path_ahead_m(samples, s_now, path_points, path_step_m)
    if frame is LocalFrame.CENTRED:
        heading = np.zeros(len(samples))
    elif frame is LocalFrame.HEADING:
        heading = current_headings(samples, where)
    else:
        heading = path_heading
    rotation = rotation_of(heading)
    history = np.einsum("bti,bij->btj", xy - origin[:, None], rotation)
    path = np.einsum("bti,bij->btj", path_world - origin[:, None], rotation)
    return history, path, origin, rotation


def distance_to_polyline_m(points_m: FloatArray, polyline_m: FloatArray) -> FloatArray:
    """(B, T) distance of each of the (B, T, 2) points to the (B, P, 2) polyline,
    its first and last segments extended as rays (a point beyond the end of the
    path ahead is measured to the path's continuation, not to its last vertex)."""
    a = polyline_m[:, :-1]  # (B, S, 2)
    seg = np.diff(polyline_m, axis=1)
    length = np.hypot(seg[..., 0], seg[..., 1])
    tangent = seg / np.maximum(length, 1e-9)[..., None]
    w = points_m[:, :, None, :] - a[:, None, :, :]  # (B, T, S, 2)
    tau = np.einsum("btsk,bsk->bts", w, tangent)
    lo = np.zeros_like(length)
    hi = length.copy()
    lo[:, 0], hi[:, -1] = -np.inf, np.inf
    tau = np.clip(tau, lo[:, None], hi[:, None])
    offset = w - tau[..., None] * tangent[:, None]
    return np.sqrt(np.einsum("btsk,btsk->bts", offset, offset).min(axis=2))


@dataclass(frozen=True, eq=False)
class LocalScene:
    """B samples in their local frames (module docstring), float64 metres.

    history_m (B, H, 2) ends at the origin; path_ahead_m (B, P, 2);
    prediction_m (B, F, 2) the e2e prediction's mean; prediction_spread_m
    (B, F) sqrt(sigma_x^2 + sigma_y^2) of each step (the same in every frame);
    prediction_offset_m (B, F) each predicted point's distance from the path
    ahead (how far the prediction leaves the road's reference path).
    """

    history_m: FloatArray
    path_ahead_m: FloatArray
    prediction_m: FloatArray
    prediction_spread_m: FloatArray
    prediction_offset_m: FloatArray


def local_scene(
    inputs: DetectorInputs,
    frame: LocalFrame,
    where: str,
    history_frames: int | None = None,
    future_frames: int | None = None,
    path_points: int = 20,
    path_step_m: float = 2.0,
) -> LocalScene:
    """Everything an offline detector looks at, in each target's local frame."""
    if future_frames is not None and inputs.steps != future_frames:
        raise ValueError(
            f"{where}: the e2e prediction has {inputs.steps} steps, the detector expects "
            f"{future_frames} (future_frames)"
        )
    history, path, origin, rotation = local_scene_parts(
        inputs.samples, frame, where, history_frames, path_points, path_step_m
    )
    mean = inputs.e2e.mean_xy_m
    if not np.isfinite(mean).all():
        raise ValueError(f"{where}: the e2e prediction has non-finite means")
    prediction = np.einsum("bti,bij->btj", mean - origin[:, None], rotation)
    spread = np.hypot(inputs.e2e.std_xy_m[..., 0], inputs.e2e.std_xy_m[..., 1])
    return LocalScene(history, path, prediction, spread, distance_to_polyline_m(prediction, path))


def fit_scale(x: FloatArray, floor: float = MIN_SCALE) -> tuple[FloatArray, FloatArray]:
    """Per-column mean and std (at least `floor`) of a (N, D) training matrix."""
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), floor)
    return mean, std


def stratified_holdout(
    labels: np.ndarray, fraction: float, generator: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(fit, held-out) index arrays: `fraction` of each class held out (at least
    one of a class with two or more members), both sorted."""
    held: list[np.ndarray] = []
    for value in np.unique(labels):
        idx = np.flatnonzero(labels == value)
        n = len(idx)
        k = int(round(fraction * n))
        if n >= 2:
            k = min(max(k, 1), n - 1)
        else:
            k = 0
        held.append(generator.permutation(idx)[:k])
    out = np.sort(np.concatenate(held)) if held else np.zeros(0, dtype=np.int64)
    keep = np.setdiff1d(np.arange(len(labels)), out)
    return keep, out


class TorchThreads:
    """Set torch's intra-op thread count for a block (0 = leave it), restoring
    the previous count afterwards."""

    def __init__(self, n: int) -> None:
        self.n, self.previous = n, torch.get_num_threads()

    def __enter__(self) -> None:
        self.previous = torch.get_num_threads()
        if self.n:
            torch.set_num_threads(self.n)

    def __exit__(self, *exc: object) -> None:
        torch.set_num_threads(self.previous)


SCORE_CHUNK: Final = 8192  # samples per forward pass when scoring


def score_in_chunks(
    score: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, torch_threads: int
) -> FloatArray:
    """(B,) float64 scores of the rows of x, SCORE_CHUNK rows per call of
    `score` (a network's eval-mode forward), without autograd."""
    out = []
    with TorchThreads(torch_threads), torch.inference_mode():
        for start in range(0, len(x), SCORE_CHUNK):
            out.append(score(x[start : start + SCORE_CHUNK]).double())
    return torch.cat(out).numpy()


# ---- progress lines ---------------------------------------------------------

# Where a detector's progress lines go: a callable taking each line. The
# service's reporter implements it (service.console.Console.line); detectors
# never print themselves.
ProgressLines = Callable[[str], None]


def progress_stream(progress: bool | TextIO | ProgressLines) -> ProgressLines | None:
    """The line sink of a detector's `progress` setting: a line sink as given, a
    writer to the given text stream (stderr for True), or None (False)."""
    if progress is False:
        return None
    if callable(progress):
        return progress
    stream: TextIO = sys.stderr if progress is True else progress

    def write(text: str) -> None:
        stream.write(text + "\n")
        stream.flush()

    return write


def progress_line(sink: ProgressLines | None, text: str) -> None:
    if sink is not None:
        sink(text)


# ---- model files ------------------------------------------------------------


class _Report(Protocol):
    def as_dict(self) -> dict[str, Any]: ...


class SavedDetector(Protocol):
    """What `check_fitted`, `save_detector` and `mark_loaded` use of a learned
    detector (GanDetector, ClassifierDetector)."""

    name: str
    seed: int
    threshold: float
    fitted: bool
    data_fingerprint: str

    @property
    def config(self) -> Any: ...

    @property
    def report(self) -> _Report: ...


def check_fitted(detector: SavedDetector) -> None:
    """RuntimeError unless the detector was fitted or loaded."""
    if not detector.fitted:
        raise RuntimeError(f"{type(detector).__name__}: fit (or load) it before deciding")


def save_detector(
    detector: SavedDetector,
    path: Path | str,
    file_format: str,
    state: Mapping[str, torch.Tensor],
    data_fingerprint: str | None = None,
) -> None:
    """Write a fitted detector's weights `state` and its metadata (module
    docstring) atomically; `data_fingerprint`, if given, replaces the
    fingerprint of the samples `fit` saw."""
    check_fitted(detector)
    if data_fingerprint is not None:
        detector.data_fingerprint = data_fingerprint
    meta = {
        "detector": detector.name,
        "config": config_to_json(detector.config),
        "seed": detector.seed,
        "threshold": detector.threshold,
        "data_fingerprint": detector.data_fingerprint,
        "report": detector.report.as_dict(),
        "code_version": code_version(),
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    write_weights_file(path, file_format, meta, state)


C = TypeVar("C")


@dataclass(frozen=True, eq=False)
class DetectorFile(Generic[C]):
    """A detector file read back (`read_detector_file`): its config (checked
    against the code), seed, whole metadata and weights (not yet checked)."""

    source: str
    config: C
    seed: int
    metadata: dict[str, Any]
    state: dict[str, torch.Tensor]

    @property
    def report(self) -> dict[str, Any]:
        """The training report's JSON data ({} where the file has none)."""
        report: dict[str, Any] = self.metadata.get("report", {})
        return report


def read_detector_file(
    path: Path | str, file_format: str, config_class: type[C]
) -> DetectorFile[C]:
    """The file `save_detector` wrote; ModelFileError where it is of another
    format, lacks config, seed or threshold, or its config does not fit
    `config_class`."""
    source = str(path)
    meta, state = read_weights_file(path, file_format)
    for key in ("config", "seed", "threshold"):
        if key not in meta:
            raise ModelFileError(f"{source}: metadata lacks {key}")
    config = config_from_json(config_class, meta["config"], source)
    return DetectorFile(source, config, int(meta["seed"]), meta, state)


def mark_loaded(detector: SavedDetector, file: DetectorFile[Any]) -> None:
    """Give a detector whose weights came from `file` the file's threshold
    (ModelFileError unless finite) and data fingerprint, and call it fitted."""
    detector.threshold = finite_float(file.metadata["threshold"], file.source, "threshold")
    detector.data_fingerprint = str(file.metadata.get("data_fingerprint", ""))
    detector.fitted = True


def config_to_json(config: Any) -> dict[str, Any]:
    """A flat config dataclass as JSON-ready data (enums by value)."""
    return {
        f.name: (
            getattr(config, f.name).value
            if isinstance(getattr(config, f.name), Enum)
            else getattr(config, f.name)
        )
        for f in fields(config)
    }


def config_from_json(cls: type[C], raw: Any, source: str) -> C:
    """Rebuild a flat config dataclass strictly: every field present, none
    unknown; ModelFileError naming each difference."""
    if not isinstance(raw, dict):
        raise ModelFileError(f"{source}: config must be a JSON object, got {raw!r}")
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    problems = [
        f"unknown key config.{k} (this code has no such setting)" for k in raw if k not in names
    ]
    problems += [f"missing key config.{k}" for k in sorted(names - set(raw))]
    if problems:
        raise ModelFileError(
            f"{source}: configuration does not match the code: " + "; ".join(problems)
        )
    try:
        return cls(**raw)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{source}: invalid config: {exc}") from exc


def finite_float(value: Any, source: str, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ModelFileError(f"{source}: metadata {name} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ModelFileError(f"{source}: metadata {name} must be finite, got {out}")
    return out
