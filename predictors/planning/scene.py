"""From Samples to PlanRequests: the paper's iterative predictions (Appendix A).

Before a target is planned, the neighbours present at the current frame are
predicted in reverse order of their distance to the target:

- the farthest runs at its current speed along its own reference path (so does
  any neighbour when the sample carries no neighbour paths: then in a straight
  line, from a linear fit of its last positions);
- a neighbour in a lead-lag pair, i.e. with another agent (the target included)
  in its corridor (|d| on its path < corridor_half_width_m) directly ahead or
  behind within lead_lag_gap_m, now or at 1, 2 or 3 s when every agent runs at
  constant speed (which catches a merging path), is rolled out by IDM behind
  the nearest agent in its corridor ahead;
- the rest are planned with the learned cost, all neighbours of all samples in
  one stacked solve before any IDM roll-out (they have nobody within the gap, so
  the order among them does not matter); their corridor holds nobody.

An IDM roll-out uses the predictions made so far (farther agents, cost-planned
ones) and constant speed for agents not yet predicted (nearer ones, the
target). The target's request then holds every neighbour's prediction
projected onto the target's path, restricted to the corridor and to agents
ahead: an agent is ahead when, at the first step it is in the corridor, its
arc length exceeds the target's constant-speed arc length at that step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Final, TypedDict

import numpy as np

from predictors.planning.config import PlannerConfig
from predictors.planning.features import (
    FrenetState,
    PlanRequest,
    feature_terms,
    frenet_state,
    lateral_offsets_m,
    stop_to_respect,
)
from replay.arrays import BoolArray, FloatArray
from replay.geometry import HINT_WINDOW_M, ReferencePath
from replay.path_bank import PathBank
from replay.types import AgentKey, Sample

# lead-lag is checked now and at these steps of the constant-speed futures
_LEAD_LAG_STEPS = (0, 10, 20, 30)


class _Ahead(TypedDict, total=False):
    """The corridor-ahead fields of a PlanRequest (absent: its empty defaults)."""

    ahead_s_m: FloatArray
    ahead_valid: BoolArray
    ahead_length_m: FloatArray


class NeighbourModel(str, Enum):
    """How a neighbour is predicted before its target."""

    CONSTANT_SPEED = "constant_speed"
    IDM = "idm"
    COST = "cost"


def project_tracks(path: ReferencePath, xy_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Frenet (s, d), each (M, N), of M tracks of N points (M, N, 2) on `path`: the
    first points nearest overall, later ones near the first's s plus the distance
    travelled (as ReferencePath.project_trajectory, for many tracks at once)."""
    m, n = xy_m.shape[:2]
    if m == 0:
        return np.zeros((0, n)), np.zeros((0, n))
    s_first, _ = path.project(xy_m[:, 0])
    step_m = np.hypot(*np.diff(xy_m, axis=1).transpose(2, 0, 1))
    travelled = np.concatenate([np.zeros((m, 1)), np.cumsum(step_m, axis=1)], axis=1)
    hint = s_first[:, None] + travelled
    # a bank searches each point's own window, not the span of all the hints
    # (which for tracks spread along the path is the whole path)
    bank = PathBank([path])
    s, d = bank.project(
        np.zeros(m * n, dtype=np.int64),
        xy_m.reshape(-1, 2),
        hint.ravel(),
        (HINT_WINDOW_M + 0.5 * travelled).ravel(),
    )
    return s.reshape(m, n), d.reshape(m, n)


def corridor_ahead(
    path: ReferencePath,
    s0_m: float,
    v0_mps: float,
    xy_m: FloatArray,
    length_m: FloatArray,
    config: PlannerConfig,
) -> tuple[FloatArray, BoolArray, FloatArray]:
    """The agents among M tracks xy_m (M, T + 1, 2) (lengths (M,)) in the corridor of
    an agent at s0, v0 on `path` and ahead of it (module docstring): their arc
    lengths (M', T + 1), corridor masks (M', T + 1) and lengths (M',)."""
    s, d = project_tracks(path, xy_m)
    in_corridor = np.abs(d) < config.corridor_half_width_m
    times = np.r_[0.0, config.times_s]
    first = np.argmax(in_corridor, axis=1)
    rows = np.arange(len(s))
    ahead = in_corridor.any(axis=1) & (s[rows, first] > s0_m + v0_mps * times[first])
    return s[ahead], in_corridor[ahead], length_m[ahead]


@dataclass
class _Agent:
    """A neighbour while its scene is being predicted (mutable working state)."""

    index: int
    path: ReferencePath | None
    state: FrenetState | None
    length_m: float
    distance_m: float
    xy_m: FloatArray  # (T + 1, 2): constant speed until predicted
    model: NeighbourModel = NeighbourModel.CONSTANT_SPEED


def _along_path_xy(
    path: ReferencePath, state: FrenetState, x_m: FloatArray, config: PlannerConfig
) -> FloatArray:
    """(T + 1, 2) world positions now and at x_m (T,) travelled along the path."""
    s = state.s0_m + np.r_[0.0, x_m]
    d = np.r_[state.d0_m, lateral_offsets_m(state.d0_m, config)]
    return path.point(s, d)


def _straight_line_xy(
    history_xy_m: FloatArray, valid: BoolArray, config: PlannerConfig
) -> FloatArray:
    """(T + 1, 2) constant velocity in a straight line, from a linear fit of the last
    valid positions (standing still with a single one)."""
    idx = np.flatnonzero(valid)[-5:]
    now = history_xy_m[idx[-1]]
    if len(idx) < 2:
        return np.tile(now, (config.horizon_steps + 1, 1))
    t = (idx - idx[-1]) * config.dt_s
    velocity = np.array([np.polyfit(t, history_xy_m[idx, c], 1)[0] for c in range(2)])
    return now + np.r_[0.0, config.times_s][:, None] * velocity


class _Scene:
    """One sample's target and neighbours."""

    def __init__(self, sample: Sample, config: PlannerConfig) -> None:
        self.sample, self.config = sample, config
        path = sample.reference_path
        self.state = frenet_state(path, sample.history_xy_m, None, config)
        self.cv_xy = _along_path_xy(path, self.state, self.state.v0_mps * config.times_s, config)
        present = np.flatnonzero(sample.neighbour_history_valid[:, -1])
        self.agents: list[_Agent] = []
        for j in present:
            valid = sample.neighbour_history_valid[j]
            xy = sample.neighbour_history_xy_m[j]
            dist = float(np.hypot(*(xy[-1] - sample.current_xy_m)))
            length = float(sample.neighbour_length_m[j])
            if not sample.neighbour_paths:
                cv = _straight_line_xy(xy, valid, config)
                self.agents.append(_Agent(int(j), None, None, length, dist, cv))
                continue
            npath = sample.neighbour_paths[j]
            st = frenet_state(npath, xy, valid, config)
            cv = _along_path_xy(npath, st, st.v0_mps * config.times_s, config)
            self.agents.append(_Agent(int(j), npath, st, length, dist, cv))
        self.agents.sort(key=lambda a: -a.distance_m)  # farthest first
        self._classify()

    def _others(self, agent: _Agent | None) -> tuple[FloatArray, FloatArray]:
        """(M, T + 1, 2) current predictions of the neighbours but `agent` and, when
        `agent` is a neighbour, of the target by constant speed; their lengths (M,)."""
        tracks = [a.xy_m for a in self.agents if a is not agent]
        lengths = [a.length_m for a in self.agents if a is not agent]
        if agent is not None:
            tracks.append(self.cv_xy)
            lengths.append(self.sample.length_m)
        shape = (0, self.config.horizon_steps + 1, 2)
        return (np.stack(tracks) if tracks else np.zeros(shape)), np.array(lengths)

    def _classify(self) -> None:
        cfg = self.config
        steps = [t for t in _LEAD_LAG_STEPS if t <= cfg.horizon_steps]
        times = np.r_[0.0, cfg.times_s][steps]
        for rank, agent in enumerate(self.agents):
            if rank == 0 or agent.path is None or agent.state is None:
                continue  # the farthest, or no path: constant speed
            others, _ = self._others(agent)
            s, d = project_tracks(agent.path, others[:, steps])
            gap = s - (agent.state.s0_m + agent.state.v0_mps * times)
            paired = (np.abs(d) < cfg.corridor_half_width_m) & (np.abs(gap) < cfg.lead_lag_gap_m)
            agent.model = NeighbourModel.IDM if paired.any() else NeighbourModel.COST

    def free_requests(self) -> list[tuple[_Agent, PlanRequest]]:
        """Requests of the cost-planned neighbours (nobody in their corridor)."""
        out = []
        for a in self.agents:
            if a.model is NeighbourModel.COST and a.path is not None and a.state is not None:
                out.append((a, request_on_path(a.path, a.state, a.length_m, None, self.config)))
        return out

    def set_prediction(self, agent: _Agent, x_m: FloatArray) -> None:
        assert agent.path is not None and agent.state is not None
        agent.xy_m = _along_path_xy(agent.path, agent.state, x_m, self.config)

    def roll_out_idm(self) -> None:
        """IDM neighbours, farthest first (module docstring)."""
        for a in self.agents:
            if a.model is not NeighbourModel.IDM or a.path is None or a.state is None:
                continue
            others = self._others(a)
            request = request_on_path(a.path, a.state, a.length_m, others, self.config)
            self.set_prediction(a, feature_terms([request], self.config).idm_s_m[0])

    def target_request(self) -> PlanRequest:
        path = self.sample.reference_path
        others = self._others(None)
        return request_on_path(path, self.state, self.sample.length_m, others, self.config)


def request_on_path(
    path: ReferencePath,
    state: FrenetState,
    length_m: float,
    others: tuple[FloatArray, FloatArray] | None,
    config: PlannerConfig,
) -> PlanRequest:
    """The PlanRequest of an agent in `state` on `path`: the stop line it must
    still respect and, where `others` (M tracks (M, T + 1, 2) and their lengths
    (M,)) are given, those of them in its corridor ahead."""
    kw: _Ahead = {}
    if others is not None:
        s, valid, lengths = corridor_ahead(path, state.s0_m, state.v0_mps, *others, config)
        kw = _Ahead(ahead_s_m=s, ahead_valid=valid, ahead_length_m=lengths)
    return PlanRequest(
        path=path,
        s0_m=state.s0_m,
        d0_m=state.d0_m,
        v0_mps=state.v0_mps,
        a0_mps2=state.a0_mps2,
        length_m=length_m,
        stop_s_m=stop_to_respect(path, state, config),
        **kw,
    )


def neighbour_models(sample: Sample, config: PlannerConfig) -> dict[AgentKey, NeighbourModel]:
    """How each neighbour present now is predicted before the target (module
    docstring), in the sample's neighbour order."""
    agents = sorted(_Scene(sample, config).agents, key=lambda a: a.index)
    return {sample.neighbour_keys[a.index]: a.model for a in agents}


def target_requests(
    samples: Sequence[Sample],
    config: PlannerConfig,
    plan_x: Callable[[list[PlanRequest]], FloatArray],
) -> list[PlanRequest]:
    """One PlanRequest per sample's target, its neighbours predicted first (module
    docstring). `plan_x` plans requests with the learned cost and returns the
    arc lengths travelled (n, T)."""
    scenes = [_Scene(sample, config) for sample in samples]
    jobs = [(scene, agent, req) for scene in scenes for agent, req in scene.free_requests()]
    if jobs:
        x = plan_x([req for _, _, req in jobs])
        for (scene, agent, _), row in zip(jobs, x):
            scene.set_prediction(agent, row)
    for scene in scenes:
        scene.roll_out_idm()
    return [scene.target_request() for scene in scenes]


# Neighbours farther than this plus 3 s at the planned agent's speed cannot matter.
TRACK_REACH_M: Final = 30.0


def track_requests(
    paths: Sequence[ReferencePath],
    history_xy_m: FloatArray,
    history_valid: BoolArray,
    length_m: FloatArray,
    scene_xy_m: FloatArray,
    scene_length_m: FloatArray,
    scene_rows: Sequence[int],
    config: PlannerConfig,
) -> list[PlanRequest]:
    """One PlanRequest per tracked agent to plan (P of them), from what a live
    service has instead of Samples: each agent's path, history (P, H, 2) with
    validity (P, H) and length (P,); and every agent of the scene now and as
    predicted (N, T + 1, 2) with lengths (N,), where agent p is row
    scene_rows[p]. Each agent's corridor holds the scene's other agents within
    TRACK_REACH_M plus 3 s at its speed."""
    requests = []
    for p, path in enumerate(paths):
        own = scene_rows[p]
        state = frenet_state(path, history_xy_m[p], history_valid[p], config)
        reach_m = TRACK_REACH_M + 3.0 * state.v0_mps
        gaps_m = np.hypot(*(scene_xy_m - scene_xy_m[own, 0]).transpose(2, 0, 1)).min(axis=1)
        near = (gaps_m <= reach_m) & (np.arange(len(scene_xy_m)) != own)
        others = (scene_xy_m[near], scene_length_m[near])
        requests.append(request_on_path(path, state, float(length_m[p]), others, config))
    return requests
