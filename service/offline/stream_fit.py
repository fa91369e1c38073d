"""The service's detector thresholds fitted on streams: false alarms per agent-second.

A per-prediction threshold (detectors.online: a quantile of the statistic's
peak over good training predictions) does not say how often the service sends
an agent to the planner for nothing. The service's alarm is the largest
statistic over an agent's ~30 outstanding predictions, every frame, and after a
switch only the predictions made since count (service.policy). So the
threshold is chosen on whole validation streams, through the service's code:

1. Record. Each stream (a generated recording of the training maps that no
   training run used) is replayed frame by frame through `Pipeline` under the
   e2e policy. The e2e predictions and the detector's state do not depend on
   the policy: every agent with a full history and a route is predicted by the
   LSTM and its predictions join the detector whatever its source. So one pass
   records each frame's outstanding predictions (owner, statistic, frame made,
   observations read), and which agents' e2e predictions are bad (ADE against
   the recorded future over the switch threshold, as `evaluate` judges them).
2. Simulate. For a candidate threshold, `SwitchingPolicy.update` runs again
   over the recorded frames under the hybrid rule (the code the service runs),
   giving every switch to the planner. Its verdict and the bad episodes' delays
   are `service.offline.evaluate`'s (`episodes_and_switches`): a switch is
   false when the agent's judged e2e predictions of the horizon before it are
   all good.
3. Fit. The threshold is the lowest at which the false switches per
   agent-second on e2e are at most the target rate, and not below the
   detector's per-sample one. False switches fall as the threshold rises (up
   to which predictions happen to be outstanding), so a bisection over
   candidates (upper quantiles of the recorded statistics) finds it.

`fit_stream_thresholds` returns each detector's threshold with what the
simulation measured there (switches, false share, delay p50), written to the
models' manifest.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from detectors.online import OnlineDetector
from predictors.prediction import ade_m
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.stream.scene import ReplayScene
from replay.types import FRAME_PERIOD_S, Source
from service.offline.evaluate import SOURCES, AgentRows, episodes_and_switches
from service.pipeline import Pipeline, PipelineConfig
from service.policy import SWITCH_BACK_FRAMES, Policy, SwitchingConfig, SwitchingPolicy

if TYPE_CHECKING:
    from predictors.lstm.social_lstm import SocialLstm
    from predictors.planning.planner import PlanningPredictor

# One false switch per agent every 5 minutes on e2e (module docstring, step 3).
FALSE_ALARMS_PER_AGENT_S: Final = 1.0 / 300.0
_SOURCE_CODE: Final = {s: SOURCES.index(s.value) for s in Source}  # evaluate's codes


@dataclass(frozen=True, eq=False)
class RecordedOutstanding:
    """One frame's outstanding predictions, copied: what SwitchingPolicy.update
    reads of the detector's state (service.policy.Outstanding)."""

    owner: IntArray
    statistic: FloatArray
    made_frame: IntArray
    seen: IntArray


@dataclass(frozen=True, eq=False)
class RecordedFrame:
    """One frame of a stream: the agents the pipeline forgot as it observed the
    frame (dropped, or an id reused), its agents (N,), which have an e2e
    prediction (N,), the detector's outstanding predictions and each agent's
    e2e verdict (N,) (1 bad, 0 good, -1 not judged)."""

    frame: int
    forgotten: tuple[int, ...]
    ids: IntArray
    full: BoolArray
    outstanding: RecordedOutstanding
    bad: IntArray


@dataclass(frozen=True)
class StreamOutcome:
    """What the hybrid policy did over the recorded streams at one threshold."""

    threshold: float
    agent_s_on_e2e: float
    switches: int
    false_switches: int
    unjudged_switches: int
    episodes: int
    switched_episodes: int
    delay_p50_s: float | None
    # every switch to the planner: (stream index, agent id, frame), in order
    switched: tuple[tuple[int, int, int], ...] = field(default=(), repr=False)

    @property
    def false_alarms_per_agent_s(self) -> float:
        return self.false_switches / max(self.agent_s_on_e2e, 1e-9)

    def summary(self) -> str:
        doc = self.to_json()
        share = doc["false_switch_share"]
        return (
            f"threshold {self.threshold:.4g}: {self.false_alarms_per_agent_s:.2g} false "
            f"switches per agent-s on e2e ({self.false_switches} of {self.switches}"
            + ("" if share is None else f", {share:.0%} of those judged")
            + f"), {self.switched_episodes} of {self.episodes} bad episodes switched"
            + ("" if self.delay_p50_s is None else f", delay p50 {self.delay_p50_s:.1f} s")
        )

    def to_json(self) -> dict[str, Any]:
        judged = self.switches - self.unjudged_switches
        return {
            "threshold": self.threshold,
            "agent_s_on_e2e": round(self.agent_s_on_e2e, 1),
            "false_alarms_per_agent_s": self.false_alarms_per_agent_s,
            "switches": self.switches,
            "false_switch_share": self.false_switches / judged if judged else None,
            "episodes": self.episodes,
            "switched_episodes": self.switched_episodes,
            "delay_p50_s": self.delay_p50_s,
        }


def record_stream(pipeline: Pipeline, scene: ReplayScene, bad_ade_m: float) -> list[RecordedFrame]:
    """Step 1 of the module docstring for one scene (the pipeline's policy must
    be e2e: no agent leaves the LSTM, nothing is planned)."""
    if pipeline.config.switching.policy is not Policy.E2E:
        raise ValueError("record_stream: the pipeline must run the e2e policy")
    pipeline.restart(scene.name)
    pipeline.set_map(scene.name, scene.road_map)
    frames: list[RecordedFrame] = []
    for index in range(len(scene)):
        result = pipeline.process(scene.obs(0, index))
        det = pipeline.scenes[scene.name].detector
        ids = np.asarray(result.ids, dtype=np.int64)
        frames.append(
            RecordedFrame(
                result.frame,
                result.forgotten,
                ids,
                np.array([s is Source.E2E for s in result.sources], dtype=bool),
                RecordedOutstanding(
                    det.owner.copy(), det.statistic.copy(), det.made_frame.copy(), det.seen.copy()
                ),
                _verdicts(scene, index, ids, result.e2e_mean_xy_m, bad_ade_m),
            )
        )
    pipeline.drop(scene.name)
    return frames


def _verdicts(
    scene: ReplayScene, index: int, ids: IntArray, e2e_mean_xy_m: FloatArray, bad_ade_m: float
) -> IntArray:
    truth = scene.truth(0, index)
    row_of = {int(a): i for i, a in enumerate(truth.ids)}
    rows = np.array([row_of.get(int(a), -1) for a in ids], dtype=np.int64)
    out = np.full(len(ids), -1, dtype=np.int64)
    judged = rows >= 0
    judged[judged] = truth.future_valid[rows[judged]].all(axis=1)
    judged &= np.isfinite(e2e_mean_xy_m[:, 0, 0])
    if judged.any():
        future = truth.future_xy_m[rows[judged]].astype(np.float64)
        out[judged] = (ade_m(e2e_mean_xy_m[judged], future) > bad_ade_m).astype(np.int64)
    return out


def simulate(
    streams: Sequence[Sequence[RecordedFrame]],
    detector: OnlineDetector,
    threshold: float,
    switch_back_frames: int = SWITCH_BACK_FRAMES,
) -> StreamOutcome:
    """Step 2 of the module docstring: the hybrid policy at `threshold`."""
    trial = _with_threshold(detector, threshold)
    # the detector's switches alone: the stream rule (service.policy) would
    # hide a low threshold's false alarms behind agents started on the planner
    policy = SwitchingPolicy(
        trial, SwitchingConfig(Policy.HYBRID, switch_back_frames, start_on_plan_share=1.0)
    )
    on_e2e = switches = false = unjudged = episodes = switched_episodes = 0
    delays: list[int] = []
    switched: list[tuple[int, int, int]] = []
    for k, frames in enumerate(streams):
        state = policy.init()
        rows: dict[int, _Rows] = {}
        for rec in frames:
            if rec.forgotten:  # as the pipeline does, before the frame's decisions
                policy.forget(state, set(rec.forgotten))
            _, made = policy.update(state, rec.ids, rec.full, rec.frame, rec.outstanding)
            codes = [_SOURCE_CODE[s] for s in state.sources(rec.ids)]
            on_e2e += codes.count(_SOURCE_CODE[Source.E2E])
            for agent, code, bad in zip(rec.ids.tolist(), codes, rec.bad.tolist()):
                rows.setdefault(agent, _Rows()).add(rec.frame, code, bad)
            for sw in made:
                if sw.to_source is Source.PLAN:
                    rows[sw.agent_id].switch_frames.add(sw.frame)
                    switched.append((k, sw.agent_id, sw.frame))
        for agent_rows in rows.values():
            eps, verdicts = episodes_and_switches(agent_rows.arrays(), agent_rows.switch_frames)
            switches += len(verdicts)
            false += sum(v == "false" for _, v in verdicts)
            unjudged += sum(v == "unjudged" for _, v in verdicts)
            episodes += sum(e.outcome != "open" for e in eps)
            done = [e.delay_frames for e in eps if e.outcome == "switched"]
            switched_episodes += len(done)
            delays += [d for d in done if d is not None]
    delay_s = round(float(np.median(delays)) * FRAME_PERIOD_S, 3) if delays else None
    return StreamOutcome(
        threshold,
        on_e2e * FRAME_PERIOD_S,
        switches,
        false,
        unjudged,
        episodes,
        switched_episodes,
        delay_s,
        tuple(switched),
    )


@dataclass
class _Rows:
    frames: list[int] = field(default_factory=list)
    source: list[int] = field(default_factory=list)
    bad: list[int] = field(default_factory=list)
    switch_frames: set[int] = field(default_factory=set)

    def add(self, frame: int, source: int, bad: int) -> None:
        self.frames.append(frame)
        self.source.append(source)
        self.bad.append(bad)

    def arrays(self) -> AgentRows:
        return AgentRows(np.array(self.frames), np.array(self.source), np.array(self.bad))


def _with_threshold(detector: OnlineDetector, threshold: float) -> OnlineDetector:
    trial = copy.copy(detector)
    trial.threshold = threshold
    return trial


def fit_threshold(
    streams: Sequence[Sequence[RecordedFrame]],
    detector: OnlineDetector,
    rate_per_agent_s: float = FALSE_ALARMS_PER_AGENT_S,
    switch_back_frames: int = SWITCH_BACK_FRAMES,
) -> StreamOutcome:
    """Step 3 of the module docstring: the outcome at the lowest candidate
    threshold whose false switches per agent-second on e2e are at most the
    rate. The candidates are upper quantiles of every recorded statistic, four
    per halving of the share above them (scale-free: the statistics differ in
    scale), up to the largest (nothing fires above it), and none below the
    detector's own (per-sample) threshold: a stream with too few false alarms
    to count never pulls the threshold down to where half the alarms fire."""
    if not rate_per_agent_s > 0:
        raise ValueError(f"fit_threshold: the rate must be > 0, got {rate_per_agent_s}")
    values = np.concatenate([rec.outstanding.statistic for s in streams for rec in s])
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError("fit_threshold: the streams hold no outstanding prediction")
    above = 0.5 ** (np.arange(1, 4 * np.log2(values.size) + 1) / 4)
    candidates = np.unique(np.r_[np.quantile(values, 1.0 - above), values.max()])
    if np.isfinite(detector.threshold):
        candidates = np.unique(
            np.r_[detector.threshold, candidates[candidates > detector.threshold]]
        )
    lo, hi = -1, len(candidates) - 1  # the rate is met at hi (assumed: nothing fires)
    best = simulate(streams, detector, float(candidates[hi]), switch_back_frames)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        outcome = simulate(streams, detector, float(candidates[mid]), switch_back_frames)
        if outcome.false_alarms_per_agent_s <= rate_per_agent_s:
            hi, best = mid, outcome
        else:
            lo = mid
    return best


def fit_stream_thresholds(
    lstm: SocialLstm,
    planner: PlanningPredictor,
    detectors: Mapping[str, OnlineDetector],
    scenes: Sequence[ReplayScene],
    bad_ade_m: float,
    rate_per_agent_s: float = FALSE_ALARMS_PER_AGENT_S,
) -> dict[str, StreamOutcome]:
    """Per detector (by name): record the scenes through a pipeline of these
    models under the e2e policy, and fit its threshold. The detectors are not
    changed: set each `threshold` from the result."""
    out = {}
    for name, detector in detectors.items():
        pipeline = Pipeline(lstm, planner, detector, PipelineConfig(SwitchingConfig(Policy.E2E)))
        streams = [record_stream(pipeline, scene, bad_ade_m) for scene in scenes]
        out[name] = fit_threshold(streams, detector, rate_per_agent_s)
    return out
