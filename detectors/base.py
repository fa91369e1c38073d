"""What every failure detector shares: its inputs, its decisions, its labels and
how its threshold is tuned.

A detector looks at B samples, each with one end-to-end prediction made at the
sample's current frame, and says for each whether to switch to the planner
(sigma = 1) and *when* that decision is available:

- offline detectors (ensemble, GAN, classifier) decide at prediction time,
  `fire_step` 0;
- online detectors read the observations that arrive after the prediction, one
  per frame, and fire after `fire_step` = 1..F of them (the m-step Bayesian
  detector at exactly m, sequential ones at the first step their statistic
  crosses the threshold);
- NEVER (-1) where a detector does not fire within the horizon.

Labels: a sample is a switch case when the e2e ADE exceeds
the training mean + 2 std of the training ADE.

Thresholds are tuned on training data only, one rule for every detector: the
threshold is the (1 - FALSE_ALARM_TARGET) quantile of the detector's score over
the training samples that are *not* switch cases, so every detector raises the
same share of false alarms on training data and switch delays compare at an
equal false-alarm rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final, Protocol

import numpy as np

from predictors.prediction import EnsemblePrediction, Prediction, ade_m
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import Sample

NEVER: Final = -1
FALSE_ALARM_TARGET: Final = 0.05
LABEL_STD_FACTOR: Final = 2.0


@dataclass(frozen=True, eq=False)
class DetectorInputs:
    """What a detector may look at, for B samples.

    e2e: the social LSTM's prediction of each sample's target (B, F).
    members: the ensemble's member predictions (M, B, F), where one was trained.
    observed_future_xy_m (B, F, 2): the positions observed after the prediction,
    arriving one per frame; online detectors read a prefix of them, offline
    detectors never look at them (in experiment III they carry the same sensor
    noise as the history).
    """

    samples: Sequence[Sample]
    e2e: Prediction
    observed_future_xy_m: FloatArray
    members: EnsemblePrediction | None = None

    def __post_init__(self) -> None:
        b = len(self.samples)
        if len(self.e2e) != b:
            raise ValueError(f"DetectorInputs: {len(self.e2e)} predictions for {b} samples")
        want = self.e2e.mean_xy_m.shape
        if self.observed_future_xy_m.shape != want:
            raise ValueError(
                f"DetectorInputs.observed_future_xy_m has shape "
                f"{self.observed_future_xy_m.shape}, want {want}"
            )
        if self.members is not None and len(self.members) != b:
            raise ValueError(f"DetectorInputs: {len(self.members)} member predictions for {b}")

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def steps(self) -> int:
        return self.e2e.steps

    def select(self, index: np.ndarray) -> DetectorInputs:
        members = self.members
        if members is not None:
            members = EnsemblePrediction(
                members.mean_xy_m[:, index],
                members.std_xy_m[:, index],
                None if members.rho is None else members.rho[:, index],
                members.predictor,
            )
        return DetectorInputs(
            [self.samples[i] for i in index],
            self.e2e.select(index),
            self.observed_future_xy_m[index],
            members,
        )


@dataclass(frozen=True, eq=False)
class Decisions:
    """score (B,): larger = more likely the e2e prediction is failing.
    fire_step (B,): observations after the prediction at which sigma becomes 1
    (0 = at prediction time), NEVER where it does not fire within the horizon."""

    score: FloatArray
    fire_step: IntArray

    def __post_init__(self) -> None:
        if self.score.shape != self.fire_step.shape or self.score.ndim != 1:
            raise ValueError(
                f"Decisions: score {self.score.shape} and fire_step {self.fire_step.shape} "
                "must be the same (B,)"
            )

    @property
    def fired(self) -> BoolArray:
        return self.fire_step != NEVER

    def __len__(self) -> int:
        return int(self.score.shape[0])


class Detector(Protocol):
    """Fitted on training inputs and their switch labels only."""

    name: str

    def fit(self, train: DetectorInputs, switch: BoolArray) -> None: ...

    def decide(self, inputs: DetectorInputs) -> Decisions: ...


def switch_threshold_m(train_ade_m: FloatArray) -> float:
    """The ADE above which a prediction is a switch case: training mean + 2 std."""
    ade = np.asarray(train_ade_m, dtype=np.float64)
    return float(ade.mean() + LABEL_STD_FACTOR * ade.std())


def switch_labels(inputs: DetectorInputs, threshold_m: float) -> BoolArray:
    """(B,) True where the e2e prediction's ADE against the recorded future exceeds
    `threshold_m`. Labels use the recorded (clean) future, not the observations."""
    truth = np.stack([s.future_xy_m for s in inputs.samples])
    return np.asarray(ade_m(inputs.e2e, truth) > threshold_m)


def false_alarm_threshold(
    score: FloatArray, switch: BoolArray, target: float = FALSE_ALARM_TARGET
) -> float:
    """The score above which only `target` of the good (non-switch) samples lie."""
    good = np.asarray(score, dtype=np.float64)[~np.asarray(switch, dtype=bool)]
    good = good[np.isfinite(good)]
    if good.size == 0:
        raise ValueError("false_alarm_threshold: no good training samples with a finite score")
    return float(np.quantile(good, 1.0 - target))


def first_crossing(statistic: FloatArray, threshold: float) -> IntArray:
    """(B,) first step (1-based) at which the (B, F) running statistic exceeds the
    threshold, NEVER where it does not."""
    above = np.asarray(statistic) > threshold
    return np.where(above.any(axis=1), above.argmax(axis=1) + 1, NEVER).astype(np.int64)


def at_prediction_time(score: FloatArray, threshold: float) -> Decisions:
    """Decisions of an offline detector: fire at step 0 where score > threshold."""
    score = np.asarray(score, dtype=np.float64)
    return Decisions(score, np.where(score > threshold, 0, NEVER).astype(np.int64))


def combine_first(decisions: Sequence[Decisions]) -> Decisions:
    """Fire as soon as any of the detectors fires (the paper's recommendation:
    the classifier for zero delay, an online detector as the reliable fallback).
    The score is the earliest firing step's negative, so larger = sooner."""
    if not decisions:
        raise ValueError("combine_first needs at least one detector's decisions")
    steps = np.stack([d.fire_step for d in decisions])
    horizon = int(steps.max()) + 1
    earliest = np.where(steps == NEVER, horizon, steps).min(axis=0)
    fire = np.where(earliest == horizon, NEVER, earliest).astype(np.int64)
    return Decisions(-earliest.astype(np.float64), fire)
