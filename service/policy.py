"""The switching policy: which predictor each agent's prediction comes from.

An agent starts on the Kalman filter (`Source.CV`) until it has a full
history and a route, then runs on the social LSTM (`Source.E2E`). It switches
to the planner (`Source.PLAN`) when the online detector's alarm over its
outstanding e2e predictions crosses the threshold. It switches back once the
e2e predictions made *after* the switch have stayed under the threshold for
`switch_back_frames` consecutive frames (the LSTM has regained likelihood).
By default that is the horizon, 30 frames: the first prediction made after
the switch has been observed to its last step without an alarm. A shorter
wait returns agents before the detector could have fired on the new
predictions (it fires a median 2 s after a failing prediction is made), so a
failing LSTM keeps taking the agent back: on a new map (models trained on
the roundabout, replaying the merge) 10 frames made 93 switches and a hybrid
ADE of 0.702 m, 30 frames 45 switches and 0.653 m (README, Live hybrid under
shift).
Predictions made before the switch keep failing until they leave the horizon,
so they cannot hold an agent on the planner; likewise, back on e2e, only the
predictions made since the switch back can send it to the planner again.

A stream that has shown the LSTM failing on most of its agents starts its new
agents on the planner (the hybrid only). Every agent's trial is the
TRIAL_FRAMES frames from the one its history first became full (with a route),
whatever its source and policy: the trial fails if the detector fires on the
agent's e2e predictions within it (the same alarm as above: an agent on the
planner is scored on the e2e predictions made since), else it passes at its
end; an agent forgotten before its trial ends is not counted. The scene's
failure share is the mean of a Beta posterior over the trials, discounted by
half every TRIAL_HALF_LIFE trials so that it follows the stream,
    share = (PRIOR_FAILED + sum_k w_k failed_k) / (PRIOR_TRIALS + sum_k w_k),
and the scene *tips* once share > start_on_plan_share (0.5: failing is more
likely than not). While it is tipped, an agent whose history becomes full
starts on the planner instead of e2e, and no agent on the planner returns to
e2e (its own quiet 3 s weigh less than the stream's record: on the merge
below, the agents started on the planner went back and were published from
e2e until their detectors fired again, 907 e2e agent-frames against 369 with
the hold, ADE 0.588 against 0.560 m). It untips once the share is a posterior
standard deviation below the threshold, sqrt(share (1 - share) / (n + 1))
with n = PRIOR_TRIALS + the discounted trials (about 0.09 in a long stream,
0.15 after a few trials): a share that has merely dipped under 0.5 is no
evidence that the LSTM has recovered. Untipping at the threshold itself,
the merge's share dipped under 0.5 and back in three of six one-minute scenes
(in process as below, seeds 7 to 12): held agents returned to e2e and
switched again (5, 10 and 12 switches back). With the band, none did, and the
hybrid went 0.560 -> 0.538 m (seed 7), 0.563 -> 0.519 (10) and 0.495 ->
0.453 (12); the other three, and every other stream, are unchanged. The prior
(a share of 0.25, worth four trials) takes three failed trials in a row to tip
a new stream. Why: each agent's detector starts from no evidence, so every
agent of a shifted stream was first published from the failing LSTM until its
own detector fired (on the new map's merge 20 % of the agent-frames, at 0.96 m
against the plan's 0.56 m on the same frames), though the stream had shown it
long before. In process
(`Pipeline.process`, the seed-7, 8 and 9 one-minute scenes, the shipped and
the roundabout-only models, each agent-frame scored against the recording),
hybrid ADE without the rule -> with it: the merge 0.598 -> 0.560 m (15 of 23
agents started on the planner), 0.385 -> 0.352 (12) and 0.466 -> 0.434 (17);
in distribution and on the intersection (seeds 7 to 9), and on the held-out
exits (seed 7), the share ends under 0.3 and never passes 0.5 (its most,
0.497, in distribution with seed 9 after its first two trials failed), and
nothing changes; under noise (seed 7, every trial fails)
1.4843 -> 1.4842 m, with 3 switches instead of 14.

`Policy` fixes the rule: HYBRID is the above; E2E never switches (the
baseline without a fallback); PLAN puts every agent whose e2e prediction has
been scored on the planner (the baseline without the LSTM); CV keeps every
agent on the Kalman filter (the baseline without either predictor: the
hybrid's fallback blends it in, service.plan_blend).

The state is explicit (waymax's actor style): `init()` gives an empty
`SwitchingState`, `update(state, ...)` decides one frame and returns the
frame's alarms and switches; `forget(state, agents)` drops agents that left.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Final, NamedTuple, Protocol

import numpy as np

from detectors.online import OnlineDetector
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import FUTURE_FRAMES, Source
from service.tracks import rows_of as rows_of  # re-exported: the pipeline's lookups

SWITCH_BACK_FRAMES: Final = FUTURE_FRAMES  # module docstring
# the stream's failure share (module docstring)
TRIAL_FRAMES: Final = FUTURE_FRAMES
TRIAL_HALF_LIFE: Final = 20.0  # trials
PRIOR_FAILED: Final = 1.0
PRIOR_TRIALS: Final = 4.0
START_ON_PLAN_SHARE: Final = 0.5
_NO_TRIAL, _TRIED = -1, -2  # SwitchingState.trial_from before and after an agent's trial


class Outstanding(Protocol):
    """What the policy reads of the detector's outstanding predictions (P,)
    (detectors.online.OnlineState): the agent each belongs to, its statistic
    (NaN before its first observation), the frame it was made and the
    observations it has read."""

    @property
    def owner(self) -> IntArray: ...
    @property
    def statistic(self) -> FloatArray: ...
    @property
    def made_frame(self) -> IntArray: ...
    @property
    def seen(self) -> IntArray: ...


class Policy(str, Enum):
    """How the service chooses sources (module docstring)."""

    HYBRID = "hybrid"
    E2E = "e2e"
    PLAN = "plan"
    CV = "cv"


@dataclass(frozen=True)
class SwitchingConfig:
    """policy: the rule; switch_back_frames: frames the post-switch e2e
    predictions must stay under the threshold before an agent returns to e2e;
    force_plan_agents: keep this many agents (lowest ids with a full history and
    a route) on the planner whatever the detector says (latency experiments);
    start_on_plan_share: the scene's failure share above which the hybrid
    starts new agents on the planner (module docstring; 1 never does)."""

    policy: Policy = Policy.HYBRID
    switch_back_frames: int = SWITCH_BACK_FRAMES
    force_plan_agents: int = 0
    start_on_plan_share: float = START_ON_PLAN_SHARE

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy", Policy(self.policy))
        if self.switch_back_frames < 1:
            raise ValueError(f"switch_back_frames must be >= 1, got {self.switch_back_frames}")
        if self.force_plan_agents < 0:
            raise ValueError(f"force_plan_agents must be >= 0, got {self.force_plan_agents}")
        if not 0.0 <= self.start_on_plan_share <= 1.0:
            raise ValueError(
                f"start_on_plan_share must be in [0, 1], got {self.start_on_plan_share}"
            )


_SOURCES: Final = (Source.CV, Source.E2E, Source.PLAN)
_SOURCE_OBJECTS: Final = np.array(_SOURCES, dtype=object)
_CV, _E2E, _PLAN = range(3)  # the sources' codes in SwitchingState.source


class AgentPolicy(NamedTuple):
    """One agent's switching state: its source, the frame it was chosen, the
    frames its post-switch e2e predictions have stayed under the threshold, and
    how many observations after the failing prediction the detector fired."""

    source: Source = Source.CV
    since_frame: int = 0
    regained_frames: int = 0
    detector_steps: int = 0


def _no_ids() -> IntArray:
    return np.zeros(0, np.int64)


@dataclass
class StreamTrials:
    """A scene's trials (module docstring): their discounted count and failures,
    and whether the scene is tipped (its new agents start on the planner)."""

    failed: float = 0.0
    trials: float = 0.0
    tipped: bool = False

    @property
    def share(self) -> float:
        """The posterior mean failure share."""
        return (PRIOR_FAILED + self.failed) / (PRIOR_TRIALS + self.trials)

    @property
    def share_std(self) -> float:
        """The posterior's standard deviation of the failure share."""
        mean, count = self.share, PRIOR_TRIALS + self.trials
        return float(np.sqrt(mean * (1.0 - mean) / (count + 1.0)))

    def tip(self, start_on_plan_share: float) -> bool:
        """Whether the scene is tipped now: it tips once the share exceeds
        `start_on_plan_share`, and untips once the share is a posterior standard
        deviation below it (module docstring)."""
        if self.tipped:
            self.tipped = self.share >= start_on_plan_share - self.share_std
        else:
            self.tipped = self.share > start_on_plan_share
        return self.tipped

    def add(self, failed: Iterable[bool]) -> None:
        """Resolved trials, in order."""
        keep = 0.5 ** (1.0 / TRIAL_HALF_LIFE)
        for f in failed:
            self.failed = keep * self.failed + float(f)
            self.trials = keep * self.trials + 1.0


@dataclass(eq=False)
class SwitchingState:
    """Every agent of a scene, one row each, by increasing id: ids (K,), source
    (K,) the code of its source (_CV, _E2E, _PLAN: the index in _SOURCES),
    since_frame, regained_frames and detector_steps (K,) as in AgentPolicy,
    trial_from (K,) the frame its trial began (_NO_TRIAL before, _TRIED after);
    trials: the scene's (module docstring); started: the ids the last update
    started on the planner."""

    ids: IntArray = field(default_factory=_no_ids)
    source: IntArray = field(default_factory=_no_ids)
    since_frame: IntArray = field(default_factory=_no_ids)
    regained_frames: IntArray = field(default_factory=_no_ids)
    detector_steps: IntArray = field(default_factory=_no_ids)
    trial_from: IntArray = field(default_factory=_no_ids)
    trials: StreamTrials = field(default_factory=StreamTrials)
    started: IntArray = field(default_factory=_no_ids)

    _agents: dict[int, AgentPolicy] | None = field(default=None, init=False, repr=False)
    # The last update's agents and their rows (sources and since_frames of the
    # same agents follow every update).
    _frame: tuple[IntArray, IntArray] | None = field(default=None, init=False, repr=False)

    @property
    def agents(self) -> Mapping[int, AgentPolicy]:
        """Each agent's state by id: a snapshot, built when first asked for
        after a change (changing it changes nothing)."""
        if self._agents is None:
            columns = (self.source, self.since_frame, self.regained_frames, self.detector_steps)
            sources, since, regained, steps = (c.tolist() for c in columns)
            self._agents = {
                a: AgentPolicy(_SOURCES[s], f, r, d)
                for a, s, f, r, d in zip(self.ids.tolist(), sources, since, regained, steps)
            }
        return self._agents

    def changed(self) -> None:
        """Drop the snapshot (after the arrays were written)."""
        self._agents = None

    def rows(self, ids: IntArray) -> IntArray:
        """(N,) the row of each of these agents; KeyError for an unknown one."""
        rows, known = self.find(np.asarray(ids, dtype=np.int64))
        if not known.all():
            raise KeyError(int(np.asarray(ids)[~known][0]))
        return rows

    def sources(self, ids: IntArray) -> tuple[Source, ...]:
        return tuple(_SOURCE_OBJECTS[self.source[self.rows(ids)]])

    def since_frames(self, ids: IntArray) -> tuple[int, ...]:
        return tuple(self.since_frame[self.rows(ids)].tolist())

    def on(self, source: Source) -> set[int]:
        """The ids of every agent whose source is `source` (in the frame or not)."""
        return set(self.ids[self.source == _SOURCES.index(source)].tolist())

    def find(self, ids: IntArray) -> tuple[IntArray, BoolArray]:
        """(N,) the row of each of these agents (clipped where absent) and
        whether it is there (N,). The last update's agents again: its rows."""
        if self._frame is not None:
            last, rows = self._frame
            if last.shape == np.shape(ids) and bool((last == ids).all()):
                return rows, np.ones(len(rows), dtype=bool)
        if len(self.ids) == 0:
            return np.zeros(len(ids), np.int64), np.zeros(len(ids), bool)
        rows = self.ids.searchsorted(ids)
        np.minimum(rows, len(self.ids) - 1, out=rows)
        return rows, self.ids[rows] == ids

    def _insert(self, ids: IntArray, frame: int) -> None:
        """New agents: on the Kalman filter since `frame`."""
        n = len(ids)
        zeros = np.zeros(n, np.int64)
        all_ids = np.concatenate([self.ids, ids])
        order = np.argsort(all_ids, kind="stable")
        self.ids = all_ids[order]
        self.source = np.concatenate([self.source, zeros + _CV])[order]
        self.since_frame = np.concatenate([self.since_frame, zeros + frame])[order]
        self.regained_frames = np.concatenate([self.regained_frames, zeros])[order]
        self.detector_steps = np.concatenate([self.detector_steps, zeros])[order]
        self.trial_from = np.concatenate([self.trial_from, zeros + _NO_TRIAL])[order]
        self._agents = self._frame = None

    def _keep(self, rows: BoolArray) -> None:
        self.ids, self.source = self.ids[rows], self.source[rows]
        self.since_frame, self.regained_frames = self.since_frame[rows], self.regained_frames[rows]
        self.detector_steps, self.trial_from = self.detector_steps[rows], self.trial_from[rows]
        self._agents = self._frame = None


@dataclass(frozen=True, eq=False)
class Switch:
    """An agent changing source at a frame; detector_steps: how many observations
    after the failing prediction the detector fired (0 for a switch back)."""

    agent_id: int
    frame: int
    to_source: Source
    score: float
    detector_steps: int


class SwitchingPolicy:
    """The rule of the module docstring over one scene's agents."""

    def __init__(self, detector: OnlineDetector, config: SwitchingConfig = SwitchingConfig()):
        self.detector = detector
        self.config = config

    def init(self) -> SwitchingState:
        return SwitchingState()

    def forget(self, state: SwitchingState, agents: set[int]) -> None:
        if agents and len(state.ids):
            state._keep(~np.isin(state.ids, np.fromiter(agents, np.int64, len(agents))))

    def fires(self, alarm: float) -> bool:
        """Whether an agent's alarm (-inf where none of its predictions counts)
        sends it to the planner under the configured policy."""
        return bool(self.fires_all(np.array([alarm]))[0])

    def fires_all(self, alarms: FloatArray) -> BoolArray:
        """`fires` of each of these alarms."""
        policy = self.config.policy
        if policy in (Policy.E2E, Policy.CV):
            return np.zeros(alarms.shape, bool)
        if policy is Policy.PLAN:
            return alarms > -np.inf
        return alarms > self.detector.threshold

    def update(
        self,
        state: SwitchingState,
        ids: IntArray,
        full: BoolArray,
        frame: int,
        detector: Outstanding,
    ) -> tuple[FloatArray, list[Switch]]:
        """Decide the frame for its N agents (ids (N,), full (N,): a full history
        and a route, so an e2e prediction) given the detector's state after the
        frame's observations and predictions: each agent's alarm (N,) (NaN where
        none of its predictions counts) and the switches made."""
        ids = np.asarray(ids, dtype=np.int64)
        full = np.asarray(full, dtype=bool)
        at, known = state.find(ids)
        if not known.all():
            state._insert(ids[~known], frame)
            at, _ = state.find(ids)
        source, since = state.source[at], state.since_frame[at]
        trial_from = state.trial_from[at]
        # Without a full history and a route: the Kalman filter; with one, off it
        # (under the hybrid to the planner while the stream's share is high).
        to_cv = ~full & (source != _CV)
        to_e2e = full & (source == _CV) & (self.config.policy is not Policy.CV)
        source[to_cv], source[to_e2e] = _CV, _E2E
        state.started = _no_ids()
        hybrid = self.config.policy is Policy.HYBRID
        if hybrid and state.trials.tip(self.config.start_on_plan_share) and to_e2e.any():
            source[to_e2e] = _PLAN
            state.started = ids[to_e2e]
        since[to_cv | to_e2e] = frame
        trial_from[to_e2e & (trial_from == _NO_TRIAL)] = frame
        # Each agent's alarm: the largest statistic over its predictions made since
        # its current source was chosen (those made before a switch have had their
        # say: no flapping on old evidence). Per row of the state: `mine`, each
        # prediction's owner's row.
        full_row = np.zeros(len(state.ids), bool)
        full_row[at] = full
        state.since_frame[at] = since
        owner, statistic = detector.owner, detector.statistic
        mine, present = state.find(owner)
        current = present.copy()  # (predictions of agents the state no longer holds: none)
        held = mine[present]
        current[present] = full_row[held] & (
            detector.made_frame[present] >= state.since_frame[held]
        )
        current &= np.isfinite(statistic)
        counted_rows = mine[current]
        alarm_row = np.full(len(state.ids), -np.inf)
        np.maximum.at(alarm_row, counted_rows, statistic[current])
        counted_row = np.zeros(len(state.ids), bool)
        counted_row[counted_rows] = True
        alarms, counted = alarm_row[at], counted_row[at]
        fires = self.fires_all(alarms)
        on_trial = full & (trial_from >= 0)
        failed = on_trial & (alarms > self.detector.threshold)  # whatever the policy
        resolved = failed | (on_trial & (frame - trial_from >= TRIAL_FRAMES))
        if resolved.any():
            state.trials.add(failed[resolved].tolist())
            trial_from[resolved] = _TRIED
        to_plan = full & (source == _E2E) & fires
        on_plan = full & (source == _PLAN)
        regained = state.regained_frames[at]
        regained[on_plan] = np.where(counted & ~fires, regained + 1, 0)[on_plan]
        back = on_plan & (regained >= self.config.switch_back_frames)
        if hybrid and state.trials.tip(self.config.start_on_plan_share):
            back[:] = False  # the hold
        steps = state.detector_steps[at]
        switches: list[Switch] = []
        for i in np.flatnonzero(to_plan | back).tolist():
            agent, alarm = int(ids[i]), float(alarms[i])
            if to_plan[i]:
                candidates = np.flatnonzero(current & (mine == at[i]))
                firing = candidates[np.argmax(statistic[candidates])]  # the first of the largest
                steps[i] = int(detector.seen[firing])
                switches.append(Switch(agent, frame, Source.PLAN, alarm, int(steps[i])))
            else:
                switches.append(Switch(agent, frame, Source.E2E, alarm, 0))
        source[to_plan], regained[to_plan] = _PLAN, 0
        source[back] = _E2E
        since[to_plan | back] = frame
        if self.config.force_plan_agents:
            # Hold the lowest-id agents with a full history and a route on the planner.
            eligible = np.flatnonzero(full)
            held = eligible[np.argsort(ids[eligible])[: self.config.force_plan_agents]]
            held = held[source[held] != _PLAN]
            source[held], since[held], regained[held] = _PLAN, frame, 0
        state.source[at], state.since_frame[at] = source, since
        state.regained_frames[at], state.detector_steps[at] = regained, steps
        state.trial_from[at] = trial_from
        state.changed()
        state._frame = (ids.copy(), at)
        return np.where(counted, alarms, np.nan), switches
