"""Online detectors: they read the observations that arrive after a prediction.

Every prediction is a Gaussian per future step (predictors.prediction), so each
new observation has a log density under the prediction made j frames earlier,
log p_j. Three detectors use these (j = 1..F):

- `BayesWindow(m)`, the paper's online Bayesian detector: once m observations
  are in, switch when log P(xi_{t:t+m} | prediction at t) = sum_{j<=m} log p_j
  falls below tau (m = 5 and m = 30 in the paper; m = F sees the whole future,
  so it is a bound, not a practical detector).
- `OnlineDetector(statistic=Statistic.BAYES_INC)`, its incremental form (the form the
  service runs): after every observation the running sum L_j is standardised
  by the mean and std of L_j over good training predictions,
  z_j = (mean_j - L_j) / std_j, and the detector fires at the first j where
  z_j > tau. A decision is available from one step after a prediction on.
- `OnlineDetector(statistic=Statistic.CUSUM)`, *ours*: Page's CUSUM on the per-step
  surprise, S_j = max(0, S_{j-1} + g_j - k) with g_j = (mean_j - log p_j) /
  std_j the step's negative log density standardised by its mean and std over
  good training predictions, and k = `cusum_allowance` the drift the statistic
  is allowed per step. CUSUM is the sequential test with the least worst-case
  detection delay at a given false-alarm rate for a shift in the mean of its
  increments (Lorden 1971); unlike a sum from the prediction on it forgets the
  early steps that matched well, so a late failure is not diluted by them, and
  the per-step standardisation makes an early step (small std, sharp density)
  count as much as a late one. (A first version used the log-likelihood ratio
  against the same Gaussian with inflated stds; on validation data it caught
  fewer failures, later: replaced.)

Incremental state is explicit (`init` / `add` / `update`): an `OnlineState`
holds the outstanding predictions of one agent (or, offline, a batch of
independent predictions, one per sample), each with its own step count and
statistic. `update` feeds one observation to every outstanding prediction; the
offline `decide` runs exactly that update F times over a batch, so the service
and the experiment tables share one implementation.

Thresholds: base.false_alarm_threshold over the maximum of the statistic
within the horizon on good training predictions (one rule for all detectors).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from detectors.base import (
    FALSE_ALARM_TARGET,
    NEVER,
    Decisions,
    DetectorInputs,
    false_alarm_threshold,
    first_crossing,
)
from predictors.prediction import Prediction
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import FUTURE_FRAMES


class Statistic(str, Enum):
    """The online detectors' statistics, spelled as their rows in the tables,
    the service's `--detector` and the keys of a models folder's detector.json."""

    BAYES_INC = "bayes_inc"
    CUSUM = "cusum"


class BayesWindow:
    """The paper's m-step online Bayesian detector (module docstring)."""

    def __init__(self, steps: int, false_alarm_target: float = FALSE_ALARM_TARGET) -> None:
        if not 1 <= steps <= FUTURE_FRAMES:
            raise ValueError(f"BayesWindow: steps must be in 1..{FUTURE_FRAMES}, got {steps}")
        self.steps = steps
        self.name = f"bayes{steps}"
        self.false_alarm_target = false_alarm_target
        self.threshold = float("nan")

    def score(self, inputs: DetectorInputs) -> FloatArray:
        """(B,) -log P(first m observations | e2e prediction)."""
        observed = inputs.observed_future_xy_m[:, : self.steps]
        return -inputs.e2e.log_density(observed).sum(axis=1)

    def fit(self, train: DetectorInputs, switch: BoolArray) -> None:
        self.threshold = false_alarm_threshold(self.score(train), switch, self.false_alarm_target)

    def decide(self, inputs: DetectorInputs) -> Decisions:
        score = self.score(inputs)
        return Decisions(score, np.where(score > self.threshold, self.steps, NEVER))


@dataclass(frozen=True)
class OnlineConfig:
    statistic: Statistic = Statistic.CUSUM
    cusum_allowance: float = 1.0
    false_alarm_target: float = FALSE_ALARM_TARGET

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "statistic", Statistic(self.statistic))
        except ValueError:
            known = [s.value for s in Statistic]
            raise ValueError(
                f"OnlineConfig.statistic must be one of {known}, got {self.statistic!r}"
            ) from None
        if not self.cusum_allowance >= 0:
            raise ValueError("OnlineConfig.cusum_allowance must be >= 0")
        if not 0 < self.false_alarm_target < 1:
            raise ValueError("OnlineConfig.false_alarm_target must be in (0, 1)")


def _empty(*shape: int) -> FloatArray:
    return np.zeros((0, *shape))


@dataclass(eq=False)
class OnlineState:
    """P outstanding predictions: mean / std (P, F, 2), rho (P, F), made_frame (P,)
    the frame each was made at, seen (P,) observations read so far, sum_log_p
    (P,) sum of their log densities, statistic (P,) the detector's statistic after
    the last observation (NaN before the first), owner (P,) the agent (a caller's
    index) each belongs to, so that one state can hold a whole scene."""

    mean_xy_m: FloatArray = field(default_factory=lambda: _empty(FUTURE_FRAMES, 2))
    std_xy_m: FloatArray = field(default_factory=lambda: _empty(FUTURE_FRAMES, 2))
    rho: FloatArray = field(default_factory=lambda: _empty(FUTURE_FRAMES))
    made_frame: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    seen: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    sum_log_p: FloatArray = field(default_factory=lambda: np.zeros(0))
    statistic: FloatArray = field(default_factory=lambda: np.zeros(0))
    owner: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return int(self.made_frame.shape[0])

    def keep(self, rows: BoolArray) -> OnlineState:
        return OnlineState(
            self.mean_xy_m[rows],
            self.std_xy_m[rows],
            self.rho[rows],
            self.made_frame[rows],
            self.seen[rows],
            self.sum_log_p[rows],
            self.statistic[rows],
            self.owner[rows],
        )


class OnlineDetector:
    """Incremental Bayesian or CUSUM detector (module docstring)."""

    def __init__(self, config: OnlineConfig = OnlineConfig()) -> None:
        self.config = config
        self.name = config.statistic.value
        self.threshold = float("nan")
        # per-step mean / std over good training predictions of the running sum
        # of log densities (bayes) or of the step's log density (cusum)
        self.sum_mean = np.zeros(FUTURE_FRAMES)
        self.sum_std = np.ones(FUTURE_FRAMES)

    # -- incremental interface (the service) -------------------------------------

    def init(self) -> OnlineState:
        return OnlineState()

    def add(
        self,
        state: OnlineState,
        prediction: Prediction,
        frame: int | IntArray,
        owner: int | IntArray = 0,
    ) -> OnlineState:
        """Start watching the prediction(s) made at `frame` (one frame per row),
        of the agent(s) `owner`."""
        if prediction.steps != FUTURE_FRAMES:
            raise ValueError(f"online detector: predictions must have {FUTURE_FRAMES} steps")
        n = len(prediction)
        made = np.broadcast_to(np.asarray(frame, dtype=np.int64), (n,))
        owners = np.broadcast_to(np.asarray(owner, dtype=np.int64), (n,))
        return OnlineState(
            np.concatenate([state.mean_xy_m, prediction.mean_xy_m]),
            np.concatenate([state.std_xy_m, prediction.std_xy_m]),
            np.concatenate([state.rho, prediction.correlation]),
            np.concatenate([state.made_frame, made]),
            np.concatenate([state.seen, np.zeros(n, np.int64)]),
            np.concatenate([state.sum_log_p, np.zeros(n)]),
            np.concatenate([state.statistic, np.full(n, np.nan)]),
            np.concatenate([state.owner, owners]),
        )

    def update(
        self,
        state: OnlineState,
        observed_xy_m: FloatArray,
        frame: int | IntArray,
        present: BoolArray | None = None,
    ) -> OnlineState:
        """Feed the observation at `frame` ((2,) for all rows, or (P, 2) one per row)
        to every outstanding prediction made before it and at most F frames
        before, except rows whose agent is not `present` (P,) this frame (they
        wait, ageing); predictions older than the horizon are dropped."""
        step = np.asarray(frame, dtype=np.int64) - state.made_frame  # 1-based
        live = step <= FUTURE_FRAMES
        observed = np.broadcast_to(np.asarray(observed_xy_m, dtype=np.float64), (len(state), 2))
        seen_now = np.ones(len(state), bool) if present is None else np.asarray(present, bool)
        state, step, observed = state.keep(live), step[live], observed[live]
        rows = np.flatnonzero((step >= 1) & seen_now[live])
        if rows.size == 0:
            return state
        j = step[rows] - 1
        at_step = Prediction(
            state.mean_xy_m[rows, j][:, None],
            state.std_xy_m[rows, j][:, None],
            state.rho[rows, j][:, None],
        )
        log_p = at_step.log_density(observed[rows][:, None])[:, 0]
        state.seen[rows] += 1
        state.sum_log_p[rows] += log_p
        if self.config.statistic is Statistic.BAYES_INC:
            state.statistic[rows] = (self.sum_mean[j] - state.sum_log_p[rows]) / self.sum_std[j]
        else:
            surprise = (self.sum_mean[j] - log_p) / self.sum_std[j]
            previous = np.nan_to_num(state.statistic[rows], nan=0.0)
            step = surprise - self.config.cusum_allowance
            state.statistic[rows] = np.maximum(0.0, previous + step)
        return state

    def alarm(self, state: OnlineState, made_after: int | None = None) -> float:
        """The largest current statistic over the outstanding predictions (made
        after frame `made_after`, if given); -inf when there is none."""
        stat = state.statistic
        if made_after is not None:
            stat = stat[state.made_frame > made_after]
        stat = stat[np.isfinite(stat)]
        return float(stat.max()) if stat.size else float("-inf")

    def fires(self, alarm: float) -> bool:
        return alarm > self.threshold

    def to_json(self) -> dict[str, object]:
        """The fitted detector as JSON (config, threshold, standardisation)."""
        return {
            "statistic": self.config.statistic.value,
            "cusum_allowance": self.config.cusum_allowance,
            "false_alarm_target": self.config.false_alarm_target,
            "threshold": self.threshold,
            "sum_mean": self.sum_mean.tolist(),
            "sum_std": self.sum_std.tolist(),
        }

    @classmethod
    def from_json(cls, doc: object, source: str = "<detector>") -> OnlineDetector:
        if not isinstance(doc, dict):
            raise ValueError(f"{source}: an online detector document must be a JSON object")
        try:
            detector = cls(
                OnlineConfig(
                    Statistic(doc["statistic"]),
                    float(doc["cusum_allowance"]),
                    float(doc["false_alarm_target"]),
                )
            )
            detector.threshold = float(doc["threshold"])
            detector.sum_mean = np.asarray(doc["sum_mean"], dtype=np.float64)
            detector.sum_std = np.asarray(doc["sum_std"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{source}: not an online detector document ({exc!r})") from exc
        if detector.sum_mean.shape != (FUTURE_FRAMES,) or detector.sum_std.shape != (
            FUTURE_FRAMES,
        ):
            raise ValueError(f"{source}: sum_mean and sum_std must have {FUTURE_FRAMES} values")
        if not np.isfinite(detector.threshold):
            raise ValueError(f"{source}: threshold must be finite (fit the detector first)")
        return detector

    # -- offline interface (the experiment tables) --------------------------------

    def running_statistic(self, inputs: DetectorInputs) -> FloatArray:
        """(B, F) the statistic after each of the F observations, by the same
        update the service runs (each sample one outstanding prediction)."""
        state = self.add(self.init(), inputs.e2e, 0)
        out = np.empty((len(inputs), inputs.steps))
        for j in range(inputs.steps):
            state = self.update(state, inputs.observed_future_xy_m[:, j], j + 1)
            out[:, j] = state.statistic
        return out

    def fit(self, train: DetectorInputs, switch: BoolArray) -> None:
        good = ~np.asarray(switch, dtype=bool)
        log_p = train.e2e.log_density(train.observed_future_xy_m)[good]
        cumulative = self.config.statistic is Statistic.BAYES_INC
        per_step = np.cumsum(log_p, axis=1) if cumulative else log_p
        self.sum_mean = per_step.mean(axis=0)
        self.sum_std = np.maximum(per_step.std(axis=0), 1e-6)
        peak = self.running_statistic(train).max(axis=1)
        self.threshold = false_alarm_threshold(peak, switch, self.config.false_alarm_target)

    def decide(self, inputs: DetectorInputs) -> Decisions:
        stat = self.running_statistic(inputs)
        return Decisions(stat.max(axis=1), first_crossing(stat, self.threshold))
