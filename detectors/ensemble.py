"""Ensemble disagreement (paper, Methods): E = max(var x_F, var y_F) over the
members' most likely final positions; switch when E exceeds the threshold."""

from __future__ import annotations

from detectors.base import (
    FALSE_ALARM_TARGET,
    Decisions,
    DetectorInputs,
    at_prediction_time,
    false_alarm_threshold,
)
from replay.arrays import BoolArray, FloatArray


class EnsembleDetector:
    name = "ensemble"

    def __init__(self, false_alarm_target: float = FALSE_ALARM_TARGET) -> None:
        self.false_alarm_target = false_alarm_target
        self.threshold = float("nan")

    @staticmethod
    def score(inputs: DetectorInputs) -> FloatArray:
        if inputs.members is None:
            raise ValueError("the ensemble detector needs the members' predictions")
        return inputs.members.disagreement_m2

    def fit(self, train: DetectorInputs, switch: BoolArray) -> None:
        self.threshold = false_alarm_threshold(self.score(train), switch, self.false_alarm_target)

    def decide(self, inputs: DetectorInputs) -> Decisions:
        return at_prediction_time(self.score(inputs), self.threshold)
