"""How much of a fallback prediction is the plan: an online choice per scene.

An agent the detector has moved to the planner is published from

    w * plan + (1 - w) * e2e        (the mean of their mixture; its std the mixture's)

with one weight w per scene, taken from BLEND_WEIGHTS (0, 0.1, ..., 1). The
paper's switch is w = 1, the plan alone, and that is where every scene
starts. Each weight's
blends of the scene's fallback agents are scored against what the agents then
do: every new observation resolves one step of each outstanding fallback
prediction (the last FUTURE_FRAMES frames' e2e and plan of the agents then on
the planner), and adds that step's displacement error of every weight's blend
to the weight's loss. The losses are discounted (half-life HALF_LIFE_FRAMES),
and w is the weight of the least loss plus a prior that holds w = 1 until the
evidence of about PRIOR_STEPS resolved steps says otherwise, at PRIOR_MARGIN_M
per step between w = 1 and w = 0 (follow the leader over fixed combinations,
the ADE's own loss). Only the service's own predictions and observations are
used: no ground truth.

Why. The detector's switch is right where e2e fails outright (an unseen exit:
the plan alone is best) and costly where e2e falters briefly or both are
mediocre (in distribution, a new map's merge, noisy positions), where a blend
beats either. Screened offline on the plan-only decision logs of the live
shift streams (README, Live hybrid under shift) before it was built. The
grid was 0.25 apart at first; the best share lay between its points (0.9 on
a new map's merge, 0.8 - 0.85 under noise, where 0.25 apart took 1 and
0.75), and 0.1 apart gives it for a loss array of 11 instead of 5.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import FUTURE_FRAMES

BLEND_WEIGHTS: Final = np.linspace(0.0, 1.0, 11)  # the plan's share, candidates, 0.1 apart
HALF_LIFE_FRAMES: Final = 300  # the losses' discount: 30 s at 10 Hz
PRIOR_STEPS: Final = 100.0
PRIOR_MARGIN_M: Final = 0.5
_PRIOR_M: Final = PRIOR_STEPS * PRIOR_MARGIN_M * (1.0 - BLEND_WEIGHTS)
_DECAY_PER_FRAME: Final = 0.5 ** (1.0 / HALF_LIFE_FRAMES)


def _no_rows() -> FloatArray:
    return np.zeros((0, FUTURE_FRAMES, 2))


@dataclass(eq=False)
class BlendState:
    """A scene's losses per weight (discounted m) and its outstanding fallback
    predictions, one row each: the agent, the frame it was made and its e2e
    and plan means (R, F, 2)."""

    loss_m: FloatArray = field(default_factory=lambda: np.zeros(len(BLEND_WEIGHTS)))
    resolved_steps: int = 0
    last_frame: int | None = None
    ids: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    made_frame: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    e2e_xy_m: FloatArray = field(default_factory=_no_rows)
    plan_xy_m: FloatArray = field(default_factory=_no_rows)

    def weight(self) -> float:
        """The plan's share for the scene's fallback agents now."""
        return float(BLEND_WEIGHTS[int(np.argmin(self.loss_m + _PRIOR_M))])

    def observe(self, frame: int, ids: IntArray, xy_m: FloatArray) -> None:
        """The frame's observations (ids (N,), positions (N, 2)) resolve one step
        of every outstanding prediction of the agents seen; the losses are
        discounted for the frames since the last call, and predictions whose
        horizon has passed are dropped."""
        if self.last_frame is not None and frame > self.last_frame:
            self.loss_m *= _DECAY_PER_FRAME ** (frame - self.last_frame)
        self.last_frame = frame
        step = frame - self.made_frame - 1  # the observation `frame` is this step index
        live = step < FUTURE_FRAMES
        if not live.all():
            self._keep(live)
            step = step[live]
        if not len(ids) or not len(self.ids):
            return
        order = np.argsort(ids)
        sorted_ids = ids[order]
        at = np.minimum(np.searchsorted(sorted_ids, self.ids), len(ids) - 1)
        rows = np.flatnonzero((sorted_ids[at] == self.ids) & (step >= 0))
        if not len(rows):
            return
        observed = xy_m[order[at[rows]]]  # (m, 2)
        e2e = self.e2e_xy_m[rows, step[rows]]
        plan = self.plan_xy_m[rows, step[rows]]
        w = BLEND_WEIGHTS[:, None, None]
        blends = w * plan[None] + (1.0 - w) * e2e[None]  # (G, m, 2)
        error = np.hypot(*(blends - observed[None]).transpose(2, 0, 1))
        self.loss_m += error.sum(axis=1)
        self.resolved_steps += len(rows)

    def add(self, frame: int, ids: IntArray, e2e_xy_m: FloatArray, plan_xy_m: FloatArray) -> None:
        """The frame's fallback agents (ids (M,)) with their raw e2e and plan
        means (M, F, 2), to be resolved by the observations that follow."""
        if not len(ids):
            return
        self.ids = np.concatenate([self.ids, ids])
        self.made_frame = np.concatenate([self.made_frame, np.full(len(ids), frame)])
        self.e2e_xy_m = np.concatenate([self.e2e_xy_m, e2e_xy_m])
        self.plan_xy_m = np.concatenate([self.plan_xy_m, plan_xy_m])

    def _keep(self, rows: BoolArray) -> None:
        self.ids, self.made_frame = self.ids[rows], self.made_frame[rows]
        self.e2e_xy_m, self.plan_xy_m = self.e2e_xy_m[rows], self.plan_xy_m[rows]


def blend(
    weight: float, plan: FloatArray, e2e: FloatArray, plan_std: FloatArray, e2e_std: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The published mean and std of fallback rows: the moments of the mixture
    of the two Gaussians, `weight` of it the plan's, per axis. The mean is the
    blend of the means; the variance holds the sources' own and their
    disagreement, w (1 - w) (plan - e2e)^2, so the region widens where the two
    part (the online calibrator then rescales the plan source's stds)."""
    mean = weight * plan + (1.0 - weight) * e2e
    variance = (
        weight * plan_std**2
        + (1.0 - weight) * e2e_std**2
        + weight * (1.0 - weight) * (plan - e2e) ** 2
    )
    return mean, np.sqrt(variance)
