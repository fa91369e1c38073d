"""The switching policy (service.policy) against the rule written out agent by
agent, on random scenes: agents coming and going, detector alarms, forced
planner agents, every policy (cv: every agent stays on the Kalman filter)."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest

from detectors.online import OnlineDetector
from replay.types import Source
from service.policy import (
    PRIOR_FAILED,
    PRIOR_TRIALS,
    TRIAL_FRAMES,
    TRIAL_HALF_LIFE,
    Policy,
    SwitchingConfig,
    SwitchingPolicy,
)


@dataclass
class _Agent:
    source: Source = Source.CV
    since_frame: int = 0
    regained_frames: int = 0
    detector_steps: int = 0
    trial_from: int | None = None  # the frame its trial began
    tried: bool = False


@dataclass
class _Stream:
    """The scene's trials, the formula of the module docstring."""

    outcomes: list = field(default_factory=list)  # resolved trials, in order
    started_on_plan: int = 0
    started_now: list = field(default_factory=list)  # the agents started this frame

    tipped: bool = False

    def _posterior(self) -> tuple[float, float]:
        keep = 0.5 ** (1.0 / TRIAL_HALF_LIFE)
        n = len(self.outcomes)
        weights = [keep ** (n - 1 - k) for k in range(n)]
        failed = sum(w for w, f in zip(weights, self.outcomes) if f)
        return PRIOR_FAILED + failed, PRIOR_TRIALS + sum(weights)

    def share(self) -> float:
        failed, count = self._posterior()
        return failed / count

    def tip(self, start_on_plan_share: float) -> bool:
        """Tipped above the threshold, untipped a posterior std below it."""
        failed, count = self._posterior()
        a, b = failed, count - failed  # the Beta's parameters
        std = np.sqrt(a * b / ((a + b) ** 2 * (a + b + 1)))
        if self.tipped:
            self.tipped = failed / count >= start_on_plan_share - std
        else:
            self.tipped = failed / count > start_on_plan_share
        return self.tipped


def _reference(agents, stream, config, threshold, ids, full, frame, det):
    """The module docstring's rule, one agent at a time."""
    hybrid = config.policy is Policy.HYBRID
    high = hybrid and stream.tip(config.start_on_plan_share)
    stream.started_now = []

    def fires(alarm: float) -> bool:
        if config.policy in (Policy.E2E, Policy.CV):
            return False
        if config.policy is Policy.PLAN:
            return alarm > -np.inf
        return alarm > threshold

    mine = []
    for i, agent in enumerate(ids.tolist()):
        a = agents.setdefault(agent, _Agent(since_frame=frame))
        if not full[i]:
            if a.source is not Source.CV:
                a.source, a.since_frame = Source.CV, frame
        elif a.source is Source.CV and config.policy is not Policy.CV:
            a.source, a.since_frame = (Source.PLAN if high else Source.E2E), frame
            stream.started_on_plan += high
            if high:
                stream.started_now.append(agent)
            if a.trial_from is None and not a.tried:
                a.trial_from = frame
        mine.append(a)
    alarms, counted = [], []
    scores, switches = np.full(len(ids), np.nan), []
    for i, a in enumerate(mine):
        rows = [
            p
            for p in range(len(det.owner))
            if det.owner[p] == ids[i]
            and np.isfinite(det.statistic[p])
            and det.made_frame[p] >= a.since_frame
            and full[i]
        ]
        alarm = max((det.statistic[p] for p in rows), default=-np.inf)
        alarms.append(alarm)
        counted.append(rows)
        if rows:
            scores[i] = alarm
        if full[i] and a.trial_from is not None:
            failed = alarm > threshold  # the detector's verdict under every policy
            if failed or frame - a.trial_from >= TRIAL_FRAMES:
                stream.outcomes.append(failed)
                a.trial_from, a.tried = None, True
    hold = hybrid and stream.tip(config.start_on_plan_share)
    for i, a in enumerate(mine):
        alarm, rows = alarms[i], counted[i]
        if not full[i]:
            continue
        if a.source is Source.E2E and fires(alarm):
            firing = max(rows, key=lambda p: (det.statistic[p], -p))
            a.source, a.since_frame, a.regained_frames = Source.PLAN, frame, 0
            a.detector_steps = int(det.seen[firing])
            switches.append((int(ids[i]), frame, Source.PLAN, alarm, a.detector_steps))
        elif a.source is Source.PLAN:
            regained = bool(rows) and not fires(alarm)
            a.regained_frames = a.regained_frames + 1 if regained else 0
            if a.regained_frames >= config.switch_back_frames and not hold:
                a.source, a.since_frame = Source.E2E, frame
                switches.append((int(ids[i]), frame, Source.E2E, alarm, 0))
    for agent in sorted(int(x) for x in ids[full])[: config.force_plan_agents]:
        a = agents[agent]
        if a.source is not Source.PLAN:
            a.source, a.since_frame, a.regained_frames = Source.PLAN, frame, 0
    return scores, switches


@pytest.mark.parametrize(
    "config",
    [
        SwitchingConfig(switch_back_frames=3),
        SwitchingConfig(switch_back_frames=3, start_on_plan_share=1.0),
        SwitchingConfig(switch_back_frames=3, start_on_plan_share=0.3),
        SwitchingConfig(switch_back_frames=2, force_plan_agents=2),
        SwitchingConfig(policy=Policy.PLAN),
        SwitchingConfig(policy=Policy.E2E),
        SwitchingConfig(policy=Policy.CV),
    ],
    ids=["hybrid", "no-stream-rule", "low-share", "forced", "plan", "e2e", "cv"],
)
def test_policy_follows_the_rule_agent_by_agent(config: SwitchingConfig) -> None:
    rng = np.random.default_rng(11)
    detector = OnlineDetector()
    detector.threshold = 2.0
    policy = SwitchingPolicy(detector, config)
    state, agents, stream = policy.init(), {}, _Stream()
    shares, started_on_plan, in_band, dipped, ever_tipped = [], 0, 0, 0, False
    made, owner, stat, seen = [], [], [], []
    for frame in range(120):
        ids = rng.permutation(np.arange(100, 130))[: rng.integers(8, 20)]
        full = rng.random(len(ids)) > 0.2
        gone = {int(a) for a in rng.choice(np.arange(100, 130), 2)} if frame % 17 == 0 else set()
        policy.forget(state, gone)
        for a in gone:
            agents.pop(a, None)
        keep = [p for p in range(len(owner)) if owner[p] not in gone and made[p] > frame - 30]
        made, owner = [made[p] for p in keep], [owner[p] for p in keep]
        stat, seen = [stat[p] for p in keep], [seen[p] for p in keep]
        for a in ids[full].tolist():  # a prediction, with a statistic (NaN: not read yet)
            made.append(frame - int(rng.integers(0, 4)))
            owner.append(a)
            stat.append(np.nan if rng.random() < 0.2 else float(rng.exponential(1.0)))
            seen.append(int(rng.integers(1, 30)))
        det = SimpleNamespace(
            owner=np.array(owner, np.int64),
            made_frame=np.array(made, np.int64),
            statistic=np.array(stat),
            seen=np.array(seen, np.int64),
        )
        scores, switches = policy.update(state, ids, full, frame, det)  # type: ignore[arg-type]
        want_scores, want_switches = _reference(
            agents, stream, config, detector.threshold, ids, full, frame, det
        )
        np.testing.assert_array_equal(scores, want_scores)
        got = [(s.agent_id, s.frame, s.to_source, s.score, s.detector_steps) for s in switches]
        assert got == want_switches
        got_sources = state.sources(ids)
        assert all(s is agents[a].source for s, a in zip(got_sources, ids.tolist()))
        assert len(got_sources) == len(ids)
        assert state.since_frames(ids) == tuple(agents[a].since_frame for a in ids.tolist())
        assert set(state.agents) == set(agents)
        started_on_plan += len(state.started)
        assert started_on_plan == stream.started_on_plan
        assert state.started.tolist() == stream.started_now
        assert state.trials.share == pytest.approx(stream.share(), rel=1e-12)
        for a, want in agents.items():
            view = state.agents[a]
            assert (view.source, view.since_frame, view.regained_frames) == (
                want.source,
                want.since_frame,
                want.regained_frames,
            )
            assert view.detector_steps == want.detector_steps
        assert state.trials.tipped == stream.tipped
        shares.append(stream.share())
        under = stream.share() <= config.start_on_plan_share
        in_band += stream.tipped and under
        ever_tipped |= stream.tipped
        dipped += ever_tipped and under
    if config.policy is Policy.HYBRID:  # the random scenes pass the share both ways
        tipped = min(shares) <= config.start_on_plan_share < max(shares)
        assert (stream.started_on_plan > 0) == tipped
        # where the share came back under the threshold, it did so in the band first
        assert (in_band > 0) == (dipped > 0)
    assert 999 not in state.agents and "x" not in state.agents
    with pytest.raises(KeyError):
        state.sources(np.array([999]))


def _outstanding(alarms: dict[int, float], frame: int) -> SimpleNamespace:
    """One prediction per agent, made this frame, with the given statistic."""
    ids = list(alarms)
    return SimpleNamespace(
        owner=np.array(ids, np.int64),
        made_frame=np.full(len(ids), frame, np.int64),
        statistic=np.array([alarms[a] for a in ids], float),
        seen=np.ones(len(ids), np.int64),
    )


def test_a_stream_whose_lstm_fails_starts_new_agents_on_the_planner() -> None:
    detector = OnlineDetector()
    detector.threshold = 1.0
    policy = SwitchingPolicy(detector, SwitchingConfig(switch_back_frames=2))
    state = policy.init()
    frame = started_on_plan = 0

    def run(ids: list[int], alarm: float, frames: int) -> None:
        nonlocal frame, started_on_plan
        for _ in range(frames):
            frame += 1
            arr = np.array(ids, np.int64)
            policy.update(
                state,
                arr,
                np.ones(len(ids), bool),
                frame,
                _outstanding(dict.fromkeys(ids, alarm), frame),
            )  # type: ignore[arg-type]
            started_on_plan += len(state.started)

    # three agents whose e2e fails at once: three failed trials tip the share
    run([1, 2, 3], 5.0, 1)
    assert state.sources(np.array([1, 2, 3])) == (Source.PLAN,) * 3
    assert state.trials.share > 0.5 and started_on_plan == 0
    # a new agent starts on the planner, and no one goes back while the share is high,
    # though their e2e predictions stay quiet for longer than switch_back_frames
    run([1, 2, 3, 4], 0.0, 5)
    assert state.sources(np.array([1, 2, 3, 4])) == (Source.PLAN,) * 4
    assert started_on_plan == 1
    # agents whose trials pass bring the share down; the scene stays tipped until
    # the share is a posterior std below 0.5, then the held ones return
    started_in_band = False
    for agent in range(10, 16):
        share_before, started_before = state.trials.share, started_on_plan
        run([agent], 0.0, TRIAL_FRAMES + 1)
        started_in_band |= started_on_plan > started_before and share_before < 0.5
    assert started_in_band
    assert not state.trials.tipped
    assert state.trials.share < 0.5 - state.trials.share_std
    assert state.sources(np.array([14, 15])) == (Source.E2E,) * 2
    held = [1, 2, 3, 4, 10, 11]
    assert state.sources(np.array(held)) == (Source.PLAN,) * len(held)
    run(held, 0.0, 2)
    assert state.sources(np.array(held)) == (Source.E2E,) * len(held)
