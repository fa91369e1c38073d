"""How a fallback prediction is made of the sources: an online choice per scene.

An agent the detector has moved to the planner is published from

    w_plan * plan + w_e2e * e2e + w_cv * cv     (the mean of their mixture; its std the mixture's)

its plan, its own e2e prediction and its Kalman prediction along its route
(the service's constant-velocity source), with one set of shares per scene
taken from SHARES (every (w_plan, w_e2e, w_cv) 0.1 apart that sums to 1). The
paper's switch is w_plan = 1, the plan alone, and that is where every scene
starts. Each share's blends of the scene's fallback agents are scored against
what the agents then do: every new observation resolves one step of each
outstanding fallback prediction (the last FUTURE_FRAMES frames' three means
of the agents then on the planner), and adds that step's displacement error
of every share's blend to the share's loss. The losses are discounted
(half-life HALF_LIFE_FRAMES), and the shares are those of the least loss plus
a prior that holds the plan alone until the evidence of about PRIOR_STEPS
resolved steps says otherwise, at PRIOR_MARGIN_M per step between the plan
alone and none of it, and as much again against the Kalman prediction's
share (follow the leader over fixed combinations, the ADE's own loss). The
second term keeps the filter out of a blend until it has earned its place:
with the plan's term alone, the first fallback agents of a stream in
distribution (e2e's failures, by the detector's choice) gave it up to 0.6 of
their blend for a minute. Only the service's own predictions and observations
are used: no ground truth.

Why. The detector's switch is right where e2e fails outright (an unseen exit:
the plan alone is best) and costly where e2e falters briefly or both are
mediocre (in distribution, a new map's merge, noisy positions), where a blend
beats either. Screened offline on the plan-only decision logs of the live
shift streams (README, Live hybrid under shift) before it was built, then
with shares of the plan and e2e only, 0.25 apart. The Kalman filter joined
the blend because under noisy positions it is the best of the three for the
fallback agents: the LSTM and the planner start from the raw noisy history,
the filter from its smoothed state (in process, the shipped models, the
seed-7 roundabout with replay --noise 0.5,0.1: fallback rows' ADE plan 1.94,
e2e 3.79, Kalman 1.49 m; the best fixed plan-e2e blend in hindsight 1.81,
the best of the three 1.44). It is also the baseline `serve --policy cv`
runs (`shift --cv-baseline`). The experiments' blend columns replay this
state over their test recordings (service.offline.experiment_blend).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import FUTURE_FRAMES

SHARE_STEP: Final = 0.1
_TENTHS: Final = round(1.0 / SHARE_STEP)
# (G, 3): the candidate shares of (plan, e2e, cv), the plan alone first
SHARES: Final = np.array(
    [
        (plan / _TENTHS, (_TENTHS - plan - cv) / _TENTHS, cv / _TENTHS)
        for plan in range(_TENTHS, -1, -1)
        for cv in range(_TENTHS - plan + 1)
    ]
)
PLAN, E2E, CV = range(3)  # the columns of SHARES
HALF_LIFE_FRAMES: Final = 300  # the losses' discount: 30 s at 10 Hz
PRIOR_STEPS: Final = 100.0
PRIOR_MARGIN_M: Final = 0.5
_PRIOR_M: Final = PRIOR_STEPS * PRIOR_MARGIN_M * (1.0 - SHARES[:, PLAN] + SHARES[:, CV])
_DECAY_PER_FRAME: Final = 0.5 ** (1.0 / HALF_LIFE_FRAMES)
_PAIRS: Final = np.einsum("gk,gl->gkl", SHARES, SHARES).reshape(len(SHARES), -1)  # (G, 9)


def _no_rows() -> FloatArray:
    return np.zeros((0, SHARES.shape[1], FUTURE_FRAMES, 2))


@dataclass(eq=False)
class BlendState:
    """A scene's losses per candidate share (G,) (discounted m) and its
    outstanding fallback predictions, one row each: the agent, the frame it was
    made and its plan, e2e and Kalman means (R, 3, F, 2), in SHARES' column
    order."""

    loss_m: FloatArray = field(default_factory=lambda: np.zeros(len(SHARES)))
    resolved_steps: int = 0
    last_frame: int | None = None
    ids: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    made_frame: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    means_xy_m: FloatArray = field(default_factory=_no_rows)

    def shares(self) -> FloatArray:
        """(3,) the shares of (plan, e2e, cv) for the scene's fallback agents now."""
        return SHARES[int(np.argmin(self.loss_m + _PRIOR_M))]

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
        misses = self.means_xy_m[rows, :, step[rows]] - observed[:, None]  # (m, 3, 2)
        # a blend's miss |sum_k w_k miss_k|^2 = sum_kl w_k w_l <miss_k, miss_l>: one
        # (G, 9) @ (9, m) product, no (G, m, 2) array (4x slower, 560 against 133 us at m = 372)
        gram = np.einsum("mkc,mlc->klm", misses, misses).reshape(_PAIRS.shape[1], len(rows))
        self.loss_m += np.sqrt(np.maximum(_PAIRS @ gram, 0.0)).sum(axis=1)
        self.resolved_steps += len(rows)

    def add(self, frame: int, ids: IntArray, means_xy_m: FloatArray) -> None:
        """The frame's fallback agents (ids (M,)) with their raw plan, e2e and
        Kalman means (M, 3, F, 2), to be resolved by the observations that follow."""
        if not len(ids):
            return
        self.ids = np.concatenate([self.ids, ids])
        self.made_frame = np.concatenate([self.made_frame, np.full(len(ids), frame)])
        self.means_xy_m = np.concatenate([self.means_xy_m, means_xy_m])

    def _keep(self, rows: BoolArray) -> None:
        self.ids, self.made_frame = self.ids[rows], self.made_frame[rows]
        self.means_xy_m = self.means_xy_m[rows]


def blend(
    shares: FloatArray, means_xy_m: FloatArray, stds_xy_m: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The published mean and std (N, F, 2) of fallback rows from the sources'
    means and stds (N, 3, F, 2): the moments of the mixture of their Gaussians
    at `shares` (3,), per axis. The mean is the blend of the means; the
    variance holds the sources' own and their disagreement, sum_k w_k (mu_k -
    mean)^2, so the region widens where they part (the online calibrator then
    rescales the plan source's stds)."""
    w = np.asarray(shares, dtype=np.float64)[None, :, None, None]
    mean = (w * means_xy_m).sum(axis=1)
    variance = (w * (stds_xy_m**2 + (means_xy_m - mean[:, None]) ** 2)).sum(axis=1)
    return mean, np.sqrt(variance)
