"""Scoring detectors as the paper does, and as a robot would live with them.

Per split (validation or test) and detector:
- accuracy: sigma agrees with the switch label (base.switch_labels);
- hybrid ADE / FDE: of the predictor sigma picks, e2e or plan (the paper's);
- delay-aware hybrid ADE / FDE (ours): the e2e prediction is what the robot
  has until the detector fires after k observations; from then on it has the
  planner's prediction *made at that step* (replay.samples.advance: history up
  to t + k). So a detector that fires at step 0 gets the planner's prediction
  at t, one that fires at step 5 keeps e2e for 5 steps, and bayes30, which
  needs the whole future, never helps;
- switch delay: the mean fire step over the switch cases, a case not caught
  within the horizon counting as F (the robot kept the failing prediction for
  all of it), so that detectors that catch different shares compare; also the
  mean over the caught ones only, the share caught (detection rate), and the
  false-alarm rate: the share of good samples on which it fired within the
  horizon.

The oracle row picks, per sample, whichever of the two predictions is closer
to the truth, at prediction time: the bound on any detector.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from detectors.base import NEVER, Decisions
from predictors.prediction import Predictor, displacement_m
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.samples import Observed, advance
from replay.types import Sample


@dataclass(eq=False)
class SplitOutcome:
    """One split's samples, the two predictors' means (B, F, 2), the truth and
    labels, and the planner's later predictions, made on demand and kept."""

    samples: Sequence[Sample]
    observed: Sequence[Observed]
    truth_xy_m: FloatArray
    e2e_xy_m: FloatArray
    plan_xy_m: FloatArray
    switch: BoolArray
    planner: Predictor
    _later: dict[tuple[str, int, int], FloatArray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.samples)

    def later_plans(self, rows: IntArray, steps: IntArray) -> list[FloatArray]:
        """The planner's mean (F - k, 2) made k = steps[i] frames after sample
        rows[i]'s current frame (0 < k < F), planned in one batch where missing."""
        return self.later_means(self.planner, rows, steps)

    def later_means(
        self, predictor: Predictor, rows: IntArray, steps: IntArray
    ) -> list[FloatArray]:
        """`later_plans` of any predictor (kept per predictor name): its mean
        (F - k, 2) made from sample rows[i] advanced by k = steps[i] observations."""
        name = str(predictor.name)
        wanted = [(name, i, k) for i, k in zip(rows.tolist(), steps.tolist())]
        missing = sorted({w for w in wanted if w not in self._later})
        if missing:
            advanced = [advance(self.samples[i], k, self.observed[i]) for _, i, k in missing]
            means = np.asarray(predictor.predict_samples(advanced).mean_xy_m)
            for (_, i, k), mean in zip(missing, means):
                self._later[(name, i, k)] = mean[: self.truth_xy_m.shape[1] - k]
        return [self._later[w] for w in wanted]

    def delayed_hybrid_xy_m(self, fire_step: IntArray) -> FloatArray:
        """(B, F, 2) what the robot had: e2e until the fire step, then the plan
        made at that step (module docstring)."""
        f = self.truth_xy_m.shape[1]
        out = self.e2e_xy_m.copy()
        now = fire_step == 0
        out[now] = self.plan_xy_m[now]
        later = np.flatnonzero((fire_step > 0) & (fire_step < f))
        for i, plan in zip(later, self.later_plans(later, fire_step[later])):
            out[i, fire_step[i] :] = plan
        return out


def _mean_ade_fde(pred_xy_m: FloatArray, truth_xy_m: FloatArray) -> tuple[float, float]:
    d = displacement_m(pred_xy_m, truth_xy_m)
    return float(d.mean()), float(d[:, -1].mean())


def split_metrics(decisions: Decisions, split: SplitOutcome) -> dict[str, float | None]:
    fired = decisions.fired
    picked = np.where(fired[:, None, None], split.plan_xy_m, split.e2e_xy_m)
    ade, fde = _mean_ade_fde(picked, split.truth_xy_m)
    delayed_ade, delayed_fde = _mean_ade_fde(
        split.delayed_hybrid_xy_m(decisions.fire_step), split.truth_xy_m
    )
    caught = fired & split.switch
    good = ~split.switch
    horizon = split.truth_xy_m.shape[1]
    steps = np.where(fired, np.minimum(decisions.fire_step, horizon), horizon)
    return {
        "acc": float(np.mean(fired == split.switch)),
        "ade": ade,
        "fde": fde,
        "ade_delayed": delayed_ade,
        "fde_delayed": delayed_fde,
        "delay_frames": float(steps[split.switch].mean()) if split.switch.any() else None,
        "delay_caught_frames": float(steps[caught].mean()) if caught.any() else None,
        "detection_rate": float(caught.sum() / split.switch.sum()) if split.switch.any() else None,
        "false_alarm_rate": float(fired[good].mean()) if good.any() else None,
        "switch_rate": float(fired.mean()),
    }


def detector_row(
    name: str, decisions: dict[str, Decisions], splits: dict[str, SplitOutcome]
) -> dict[str, Any]:
    """One row of results.json: every metric prefixed by its split (val_ / test_)."""
    row: dict[str, Any] = {"method": name}
    for split_name, split in splits.items():
        for key, value in split_metrics(decisions[split_name], split).items():
            row[f"{split_name}_{key}"] = value
    return row


def oracle_decisions(split: SplitOutcome) -> Decisions:
    """Fire at prediction time exactly where the planner's ADE is lower."""
    d_e2e = displacement_m(split.e2e_xy_m, split.truth_xy_m).mean(axis=1)
    d_plan = displacement_m(split.plan_xy_m, split.truth_xy_m).mean(axis=1)
    gain = d_e2e - d_plan
    return Decisions(gain, np.where(gain > 0, 0, NEVER).astype(np.int64))
