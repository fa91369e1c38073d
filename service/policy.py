"""The switching policy: which predictor each agent's prediction comes from.

An agent starts on the Kalman filter (`Source.CV`) until it has a full
history and a route, then runs on the social LSTM (`Source.E2E`). It switches
to the planner (`Source.PLAN`) when the online detector's alarm over its
outstanding e2e predictions crosses the threshold. It switches back once the
e2e predictions made *after* the switch have stayed under the threshold for
`switch_back_frames` consecutive frames (the LSTM has regained likelihood).
Predictions made before the switch keep failing until they leave the horizon,
so they cannot hold an agent on the planner; likewise, back on e2e, only the
predictions made since the switch back can send it to the planner again.

`Policy` fixes the rule: HYBRID is the above; E2E never switches (the
baseline without a fallback); PLAN puts every agent whose e2e prediction has
been scored on the planner (the baseline without the LSTM).

The state is explicit (waymax's actor style): `init()` gives an empty
`SwitchingState`, `update(state, ...)` decides one frame and returns the
frame's alarms and switches; `forget(state, agents)` drops agents that left.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Final

import numpy as np

from detectors.online import OnlineDetector, OnlineState
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import Source

SWITCH_BACK_FRAMES: Final = 10


class Policy(str, Enum):
    """How the service chooses sources (module docstring)."""

    HYBRID = "hybrid"
    E2E = "e2e"
    PLAN = "plan"


@dataclass(frozen=True)
class SwitchingConfig:
    """policy: the rule; switch_back_frames: frames the post-switch e2e
    predictions must stay under the threshold before an agent returns to e2e;
    force_plan_agents: keep this many agents (lowest ids with a full history and
    a route) on the planner whatever the detector says (latency experiments)."""

    policy: Policy = Policy.HYBRID
    switch_back_frames: int = SWITCH_BACK_FRAMES
    force_plan_agents: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy", Policy(self.policy))
        if self.switch_back_frames < 1:
            raise ValueError(f"switch_back_frames must be >= 1, got {self.switch_back_frames}")
        if self.force_plan_agents < 0:
            raise ValueError(f"force_plan_agents must be >= 0, got {self.force_plan_agents}")


@dataclass
class AgentPolicy:
    """One agent's switching state: its source, the frame it was chosen, the
    frames its post-switch e2e predictions have stayed under the threshold, and
    how many observations after the failing prediction the detector fired."""

    source: Source = Source.CV
    since_frame: int = 0
    regained_frames: int = 0
    detector_steps: int = 0


@dataclass(eq=False)
class SwitchingState:
    """Every agent of a scene, by id."""

    agents: dict[int, AgentPolicy] = field(default_factory=dict)

    def sources(self, ids: IntArray) -> tuple[Source, ...]:
        return tuple(self.agents[a].source for a in ids.tolist())

    def since_frames(self, ids: IntArray) -> tuple[int, ...]:
        return tuple(self.agents[a].since_frame for a in ids.tolist())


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
        for agent in agents:
            state.agents.pop(agent, None)

    def fires(self, alarm: float) -> bool:
        """Whether an agent's alarm (-inf where none of its predictions counts)
        sends it to the planner under the configured policy."""
        policy = self.config.policy
        if policy is Policy.E2E:
            return False
        if policy is Policy.PLAN:
            return alarm > -np.inf
        return self.detector.fires(alarm)

    def update(
        self,
        state: SwitchingState,
        ids: IntArray,
        full: BoolArray,
        frame: int,
        detector: OnlineState,
    ) -> tuple[FloatArray, list[Switch]]:
        """Decide the frame for its N agents (ids (N,), full (N,): a full history
        and a route, so an e2e prediction) given the detector's state after the
        frame's observations and predictions: each agent's alarm (N,) (NaN where
        none of its predictions counts) and the switches made."""
        policies = []
        for i, agent in enumerate(ids.tolist()):
            policy = state.agents.setdefault(agent, AgentPolicy(since_frame=frame))
            if not full[i]:
                if policy.source is not Source.CV:
                    policy.source, policy.since_frame = Source.CV, frame
            elif policy.source is Source.CV:
                policy.source, policy.since_frame = Source.E2E, frame
            policies.append(policy)
        # Each agent's alarm: the largest statistic over its predictions made since
        # its current source was chosen (those made before a switch have had their
        # say: no flapping on old evidence).
        since = np.array([p.since_frame for p in policies], dtype=np.int64)
        row = rows_of(ids, detector.owner)
        safe = np.maximum(row, 0)
        current = (row >= 0) & np.isfinite(detector.statistic)
        current &= detector.made_frame >= since[safe]
        current &= full[safe]
        alarms = np.full(len(ids), -np.inf)
        np.maximum.at(alarms, row[current], detector.statistic[current])
        counted = np.zeros(len(ids), dtype=bool)
        counted[row[current]] = True
        switches: list[Switch] = []
        for i, policy in enumerate(policies):
            if not full[i]:
                continue
            agent, alarm = int(ids[i]), float(alarms[i])
            if policy.source is Source.E2E and self.fires(alarm):
                mine = np.flatnonzero(current & (row == i))
                firing = mine[np.argmax(detector.statistic[mine])]
                policy.source, policy.since_frame, policy.regained_frames = (
                    Source.PLAN,
                    frame,
                    0,
                )
                policy.detector_steps = int(detector.seen[firing])
                switches.append(Switch(agent, frame, Source.PLAN, alarm, policy.detector_steps))
            elif policy.source is Source.PLAN:
                regained = counted[i] and not self.fires(alarm)
                policy.regained_frames = policy.regained_frames + 1 if regained else 0
                if policy.regained_frames >= self.config.switch_back_frames:
                    policy.source, policy.since_frame = Source.E2E, frame
                    switches.append(Switch(agent, frame, Source.E2E, alarm, 0))
        if self.config.force_plan_agents:
            self._force_plan(state, ids, full, frame)
        return np.where(counted, alarms, np.nan), switches

    def _force_plan(
        self, state: SwitchingState, ids: IntArray, full: BoolArray, frame: int
    ) -> None:
        """Hold the lowest-id agents with a full history and a route on the planner."""
        eligible = sorted(int(a) for a in ids[full])
        for agent in eligible[: self.config.force_plan_agents]:
            policy = state.agents[agent]
            if policy.source is not Source.PLAN:
                policy.source, policy.since_frame, policy.regained_frames = Source.PLAN, frame, 0


def rows_of(ids: IntArray, owner: IntArray) -> IntArray:
    """(P,) the row of each owner in the (N,) distinct ids, -1 where absent."""
    if len(ids) == 0:
        return np.full(len(owner), -1, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    pos = np.minimum(np.searchsorted(ids[order], owner), len(ids) - 1)
    return np.where(ids[order][pos] == owner, order[pos], -1).astype(np.int64)
