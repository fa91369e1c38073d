"""The classifier detector (paper, "Classifying Poor Predictions"): a network
that reads (history, reference path ahead, e2e prediction) and says whether the
prediction is bad, trained with a softmax (2-class cross-entropy) loss on the
auto-labels (bad = e2e ADE > training mean + 2 std, base.switch_labels).

Inputs, all in the target's local frame with +x along its current heading
(features.LocalFrame.HEADING, the default; `frame` selects another): the tell-
tale signs of a bad prediction the paper names (it leaves the road, it does not
stop where the road says so) are relations between the prediction, the road
and the motion so far, the same whichever way the road runs; the rotated frame
lets a small network learn them once instead of once per direction, and carries
them to roads and exits the training data never showed (experiments I and II).
Per sample, concatenated and standardised per feature on the training data:

- the history: H-1 positions before the origin and H-1 velocities;
- the reference path ahead: `path_points` points every `path_step_m` from the
  target's projection (predictors.lstm.batch's path points);
- the e2e prediction's mean, F points;
- each predicted point's distance from the path ahead (features.LocalScene:
  "how far does the prediction leave the road");
- with `use_std`, log of each step's predicted spread sqrt(sx^2 + sy^2).

Network: an MLP (`layers` hidden layers of `hidden_size`, ReLU) -> 2 logits
(good, bad); the score is logit(bad) - logit(good), the log-odds of "bad".

Training: Adam on minibatches in a seeded order; class imbalance (a few % bad)
is met by *weighting the classes* in the cross-entropy, each class's weight
inversely proportional to its frequency in the fitting part (so both classes
carry equal total weight), rather than oversampling: the same expected
gradient, without repeating the few bad samples many times within an epoch
and without changing the epoch's length. Early stopping on the
weighted loss of a held-out `holdout_fraction` of the TRAINING split,
stratified by label; the model keeps the best held-out epoch's weights.
Deterministic on CPU for a fixed seed and thread count.

Threshold: base.false_alarm_threshold over the scores of the whole training
split (fitting and held-out part).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from detectors.base import Decisions, DetectorInputs, at_prediction_time, false_alarm_threshold
from detectors.features import (
    LocalFrame,
    TorchThreads,
    check_fitted,
    fit_scale,
    local_scene,
    mark_loaded,
    parse_frame,
    progress_line,
    progress_stream,
    read_detector_file,
    save_detector,
    score_in_chunks,
    stratified_holdout,
)
from predictors.lstm.model_io import check_state_dict
from replay.arrays import BoolArray, FloatArray
from replay.samples import sample_fingerprint
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES, HISTORY_FRAMES

FILE_FORMAT: Final = "hybrid-predict/classifier-detector"
POSITION_FLOOR_M: Final = 0.05
VELOCITY_FLOOR_MPS: Final = 0.1
LOG_SPREAD_FLOOR: Final = 0.01


@dataclass(frozen=True)
class ClassifierConfig:
    """Inputs, architecture and training of the classifier (module docstring).

    torch_threads: torch's intra-op threads while training and scoring
    (restored afterwards), 0 to leave torch's setting.
    """

    frame: LocalFrame = LocalFrame.HEADING
    history_frames: int = HISTORY_FRAMES
    future_frames: int = FUTURE_FRAMES
    path_points: int = 32
    path_step_m: float = 2.0
    use_std: bool = True
    hidden_size: int = 128
    layers: int = 2
    max_epochs: int = 60
    patience_epochs: int = 8
    batch_size: int = 128
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    holdout_fraction: float = 0.2
    min_improvement: float = 1e-4
    torch_threads: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", parse_frame(self.frame, "ClassifierConfig.frame"))
        if self.history_frames < 3:
            raise ValueError(
                f"ClassifierConfig.history_frames must be >= 3, got {self.history_frames}"
            )
        for name in (
            "future_frames",
            "path_points",
            "hidden_size",
            "layers",
            "max_epochs",
            "patience_epochs",
            "batch_size",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"ClassifierConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.path_points < 2:
            raise ValueError(f"ClassifierConfig.path_points must be >= 2, got {self.path_points}")
        for name in ("path_step_m", "learning_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ClassifierConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.min_improvement < 0:
            raise ValueError("ClassifierConfig.weight_decay and min_improvement must be >= 0")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(
                f"ClassifierConfig.holdout_fraction must lie in (0, 1), got {self.holdout_fraction}"
            )
        if self.torch_threads < 0:
            raise ValueError(
                f"ClassifierConfig.torch_threads must be >= 0, got {self.torch_threads}"
            )

    @property
    def feature_size(self) -> int:
        h, f = self.history_frames - 1, self.future_frames
        return 4 * h + 2 * self.path_points + 3 * f + (f if self.use_std else 0)


def feature_floors(config: ClassifierConfig) -> FloatArray:
    """(D,) the smallest std each feature is scaled by (module constants)."""
    h, f = config.history_frames - 1, config.future_frames
    parts = [
        np.full(2 * h, POSITION_FLOOR_M),
        np.full(2 * h, VELOCITY_FLOOR_MPS),
        np.full(2 * config.path_points, POSITION_FLOOR_M),
        np.full(2 * f, POSITION_FLOOR_M),
        np.full(f, POSITION_FLOOR_M),
    ]
    if config.use_std:
        parts.append(np.full(f, LOG_SPREAD_FLOOR))
    return np.concatenate(parts)


def classifier_features(inputs: DetectorInputs, config: ClassifierConfig) -> FloatArray:
    """(B, D) unstandardised features of the module docstring, float64."""
    scene = local_scene(
        inputs,
        config.frame,
        "ClassifierDetector",
        config.history_frames,
        config.future_frames,
        config.path_points,
        config.path_step_m,
    )
    b = len(inputs)
    history = scene.history_m
    velocity = (history[:, 1:] - history[:, :-1]) / FRAME_PERIOD_S
    parts = [
        history[:, :-1].reshape(b, -1),
        velocity.reshape(b, -1),
        scene.path_ahead_m.reshape(b, -1),
        scene.prediction_m.reshape(b, -1),
        scene.prediction_offset_m,
    ]
    if config.use_std:
        parts.append(np.log(scene.prediction_spread_m))
    return np.concatenate(parts, axis=1)


class ClassifierNet(nn.Module):
    """(B, D) unstandardised features -> (B, 2) logits (good, bad)."""

    feature_mean: torch.Tensor
    feature_std: torch.Tensor

    def __init__(self, config: ClassifierConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        size = config.feature_size
        for _ in range(config.layers):
            layers += [nn.Linear(size, config.hidden_size), nn.ReLU()]
            size = config.hidden_size
        layers.append(nn.Linear(size, 2))
        self.net = nn.Sequential(*layers)
        self.register_buffer("feature_mean", torch.zeros(config.feature_size))
        self.register_buffer("feature_std", torch.ones(config.feature_size))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net((features - self.feature_mean) / self.feature_std)


@dataclass(frozen=True)
class ClassifierEpoch:
    """One epoch: weighted cross-entropy on the fitting part and on the held-out
    part of the training split, wall time."""

    epoch: int
    train_loss: float
    holdout_loss: float
    seconds: float


@dataclass
class ClassifierReport:
    """What fitting did (JSON-ready via as_dict)."""

    seed: int = 0
    train_samples: int = 0
    bad_samples: int = 0
    holdout_samples: int = 0
    class_weight: tuple[float, float] = (1.0, 1.0)
    epochs: list[ClassifierEpoch] = field(default_factory=list)
    best_epoch: int = 0
    seconds: float = 0.0
    threshold: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "train_samples": self.train_samples,
            "bad_samples": self.bad_samples,
            "holdout_samples": self.holdout_samples,
            "class_weight": list(self.class_weight),
            "epochs": [e.__dict__ for e in self.epochs],
            "best_epoch": self.best_epoch,
            "seconds": self.seconds,
            "threshold": self.threshold,
        }


class ClassifierDetector:
    """log-odds of "the e2e prediction is bad" as the score (module docstring)."""

    name = "classifier"

    def __init__(
        self,
        config: ClassifierConfig | None = None,
        seed: int = 0,
        progress: bool | TextIO = False,
    ) -> None:
        self.config = config or ClassifierConfig()
        self.seed = seed
        self.progress = progress
        self.net = ClassifierNet(self.config)
        self.threshold = math.nan
        self.report = ClassifierReport(seed=seed)
        self.fitted = False
        self.data_fingerprint = ""

    def features(self, inputs: DetectorInputs) -> torch.Tensor:
        """(B, D) float32 unstandardised features of the inputs."""
        return torch.from_numpy(classifier_features(inputs, self.config).astype(np.float32))

    # ---- fit --------------------------------------------------------------

    def fit(self, train: DetectorInputs, switch: BoolArray) -> None:
        """Train on the training split's auto-labels `switch` (early-stopped on a
        held-out part of it), then set the threshold from all training scores."""
        label = np.asarray(switch)
        if label.shape != (len(train),) or label.dtype != np.bool_:
            raise ValueError(
                f"ClassifierDetector.fit: switch must be a ({len(train)},) bool array, "
                f"got {label.dtype} {label.shape}"
            )
        n_bad = int(label.sum())
        if n_bad < 2 or len(label) - n_bad < 2:
            raise ValueError(
                f"ClassifierDetector.fit needs at least 2 bad and 2 good training samples, "
                f"got {n_bad} bad of {len(label)}"
            )
        x = self.features(train)
        start = time.perf_counter()
        with TorchThreads(self.config.torch_threads), torch.random.fork_rng(devices=[]):
            self._train(x, label)
        self.threshold = false_alarm_threshold(self._score(x), label)
        self.data_fingerprint = sample_fingerprint(train.samples)
        self.fitted = True
        self.report.seconds = time.perf_counter() - start
        self.report.threshold = self.threshold
        progress_line(
            progress_stream(self.progress),
            f"classifier fitted on {len(x)} samples ({n_bad} bad) in "
            f"{self.report.seconds:.1f} s, best epoch {self.report.best_epoch + 1}, "
            f"threshold {self.threshold:.3f}",
        )

    def _train(self, x: torch.Tensor, label: np.ndarray) -> None:
        cfg = self.config
        rng = np.random.default_rng(self.seed)
        fit_idx, held_idx = stratified_holdout(label, cfg.holdout_fraction, rng)
        y = torch.from_numpy(label.astype(np.int64))
        x_fit, y_fit, x_held, y_held = x[fit_idx], y[fit_idx], x[held_idx], y[held_idx]
        torch.manual_seed(self.seed)
        self.net = net = ClassifierNet(cfg)
        mean, std = fit_scale(x_fit.double().numpy())
        net.feature_mean.copy_(torch.from_numpy(mean))
        net.feature_std.copy_(torch.from_numpy(np.maximum(std, feature_floors(cfg))))
        counts = torch.bincount(y_fit, minlength=2).double()
        weight = (len(y_fit) / (2.0 * counts)).float()  # balanced class weights
        optimiser = torch.optim.Adam(
            net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay
        )
        generator = torch.Generator().manual_seed(self.seed)
        stream = progress_stream(self.progress)
        report = self.report
        report.train_samples, report.bad_samples = len(label), int(label.sum())
        report.holdout_samples = len(held_idx)
        report.class_weight = (float(weight[0]), float(weight[1]))
        report.epochs = []
        best_loss, best_epoch, stale = math.inf, 0, 0
        best_state = {k: v.clone() for k, v in net.state_dict().items()}
        n = len(x_fit)
        for epoch in range(cfg.max_epochs):
            t0 = time.perf_counter()
            net.train()
            order = torch.randperm(n, generator=generator)
            total = 0.0
            for j in range(0, n, cfg.batch_size):
                part = order[j : j + cfg.batch_size]
                logits = net(x_fit[part])
                loss = functional.cross_entropy(logits, y_fit[part], weight=weight, reduction="sum")
                optimiser.zero_grad(set_to_none=True)
                (loss / float(weight[y_fit[part]].sum())).backward()
                optimiser.step()
                total += float(loss.detach())
            train_loss = total / float(weight[y_fit].sum())
            net.eval()
            with torch.inference_mode():
                held_loss = float(functional.cross_entropy(net(x_held), y_held, weight=weight))
            m = ClassifierEpoch(epoch, train_loss, held_loss, time.perf_counter() - t0)
            report.epochs.append(m)
            improved = held_loss < best_loss - cfg.min_improvement
            if improved:
                best_loss, best_epoch, stale = held_loss, epoch, 0
                best_state = {k: v.clone() for k, v in net.state_dict().items()}
            else:
                stale += 1
            progress_line(
                stream,
                f"classifier epoch {epoch + 1}/{cfg.max_epochs} train loss {m.train_loss:.4f} "
                f"held-out loss {m.holdout_loss:.4f} ({m.seconds:.1f} s){' *' if improved else ''}",
            )
            if stale >= cfg.patience_epochs:
                break
        net.load_state_dict(best_state)
        net.eval()
        report.best_epoch = best_epoch

    # ---- decide -----------------------------------------------------------

    def _score(self, x: torch.Tensor) -> FloatArray:
        self.net.eval()

        def log_odds(rows: torch.Tensor) -> torch.Tensor:
            logits = self.net(rows)
            return logits[:, 1] - logits[:, 0]

        return score_in_chunks(log_odds, x, self.config.torch_threads)

    def score(self, inputs: DetectorInputs) -> FloatArray:
        """(B,) log-odds that each e2e prediction is bad."""
        check_fitted(self)
        return self._score(self.features(inputs))

    def decide(self, inputs: DetectorInputs) -> Decisions:
        return at_prediction_time(self.score(inputs), self.threshold)

    # ---- files ------------------------------------------------------------

    def save(self, path: Path | str, data_fingerprint: str | None = None) -> None:
        """Weights and metadata (config, threshold, training report, the training
        data's fingerprint: `data_fingerprint` if given, else that of the
        samples `fit` saw) atomically (features.save_detector)."""
        save_detector(self, path, FILE_FORMAT, self.net.state_dict(), data_fingerprint)

    @classmethod
    def load(cls, path: Path | str) -> ClassifierDetector:
        """A fitted detector from a file written by `save` (ModelFileError if the
        file does not fit this code)."""
        file = read_detector_file(path, FILE_FORMAT, ClassifierConfig)
        det = cls(file.config, seed=file.seed)
        check_state_dict(file.source, file.state, det.net.state_dict())
        det.net.load_state_dict(file.state)
        det.net.eval()
        mark_loaded(det, file)
        report = file.report
        det.report = ClassifierReport(
            seed=det.seed,
            train_samples=int(report.get("train_samples", 0)),
            bad_samples=int(report.get("bad_samples", 0)),
            holdout_samples=int(report.get("holdout_samples", 0)),
            class_weight=tuple(report.get("class_weight", (1.0, 1.0))),
            epochs=[ClassifierEpoch(**e) for e in report.get("epochs", [])],
            best_epoch=int(report.get("best_epoch", 0)),
            seconds=float(report.get("seconds", 0.0)),
            threshold=det.threshold,
        )
        return det
