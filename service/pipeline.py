"""One frame of one scene through the service (DESIGN.md section 5), no I/O:

    track store -> online detector update with the new observation -> one
    batched LSTM pass (Kalman cv prediction for agents without a full history
    or a route) -> switching policy -> the prediction message (agents on the
    planner from their latest plan) -> [published] -> planner (one stacked cvxpy
    solve) for the agents that have just switched and the stalest plans.

Planning after publication keeps every solve off the frame's latency: an agent
that switches is published from its e2e prediction in the switching frame and
from the planner from the next frame on (100 ms later at 10 Hz).

Switching policy: an agent starts on e2e (cv until it has a full history).
It switches to the planner when the online detector's alarm over its
outstanding e2e predictions crosses the threshold. It switches back once the
e2e predictions made *after* the switch have stayed under the threshold for
`switch_back_frames` consecutive frames (the LSTM has regained likelihood);
predictions made before the switch keep failing until they leave the horizon,
so they cannot hold an agent on the planner; likewise, back on e2e, only the
predictions made since the switch back can send it to the planner again.

The planner's neighbours are the other agents' e2e predictions of this very
frame (the paper predicts them iteratively with simpler models offline; the
service has better ones at hand for free), projected into each planned
agent's corridor.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from detectors.online import OnlineDetector, OnlineState
from predictors.lstm.batch import batch_from_scene
from predictors.lstm.social_lstm import SocialLstm
from predictors.planning.features import PlanRequest, frenet_state, stop_to_respect
from predictors.planning.planner import PlanningPredictor
from predictors.planning.scene import corridor_ahead
from predictors.prediction import Prediction
from replay.arrays import FloatArray
from replay.geometry import ReferencePath
from replay.maps import RoadMap
from replay.path_bank import PathBank
from replay.stream.wire import ObsFrame, PredFrame
from replay.types import FUTURE_FRAMES
from service.tracks import SceneTracks, TrackConfig, TrackStore

SWITCH_BACK_FRAMES: Final = 10
REPLAN_EVERY_FRAMES: Final = 5
MAX_REPLANS_PER_FRAME: Final = 2
PLAN_REACH_M: Final = 30.0  # plus 3 s at the agent's speed: neighbours beyond cannot matter


class _Stages:
    """Wall time of consecutive stages, in ms."""

    def __init__(self) -> None:
        self.stages_ms: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.stages_ms[name] = (now - self._last) * 1e3
        self._last = now


@dataclass(frozen=True)
class PolicyConfig:
    """switch_back_frames: frames the post-switch e2e predictions must stay under
    the threshold before an agent returns to e2e. replan_every_frames: an agent
    on the planner is re-planned at its switch and then every this many frames;
    in between its last plan is published advanced in time (its first steps
    dropped, the end extended at its final velocity), which bounds the solver's
    share of a frame (planners re-plan at a few hertz for the same reason). An
    agent that has just switched is always planned; refreshes of older plans are
    limited to max_replans_per_frame per frame, the stalest first, so that a
    backlog (frames skipped under load) cannot make every frame re-plan everyone.
    force_plan_agents: keep this many agents (lowest ids with a full history and
    a route) on the planner whatever the detector says (latency experiments)."""

    switch_back_frames: int = SWITCH_BACK_FRAMES
    replan_every_frames: int = REPLAN_EVERY_FRAMES
    max_replans_per_frame: int = MAX_REPLANS_PER_FRAME
    force_plan_agents: int = 0
    track: TrackConfig = field(default_factory=TrackConfig)

    def __post_init__(self) -> None:
        if self.switch_back_frames < 1 or self.replan_every_frames < 1:
            raise ValueError("switch_back_frames and replan_every_frames must be >= 1")
        if self.max_replans_per_frame < 0 or self.force_plan_agents < 0:
            raise ValueError("max_replans_per_frame and force_plan_agents must be >= 0")


@dataclass
class AgentPolicy:
    """One agent's switching state."""

    source: str = "cv"
    since_frame: int = 0
    regained_frames: int = 0
    detector_steps: int = 0  # observations after the prediction that fired


@dataclass(frozen=True, eq=False)
class PendingPlans:
    """What a predicted frame leaves for the planner: the frame, slots of its
    agents, the rows due for a plan, and the frame's ids, paths, positions and
    predictions (the planned agents' neighbours)."""

    frame: int
    rows: np.ndarray
    due: np.ndarray
    ids: np.ndarray
    paths: list[ReferencePath | None]
    xy_m: FloatArray
    e2e_mean_xy_m: FloatArray
    cv: Prediction


@dataclass(eq=False)
class SceneState:
    scene: str
    paths: dict[str, ReferencePath] = field(default_factory=dict)
    bank: PathBank | None = None  # the map's paths, for the batched projections
    road_map: RoadMap | None = None
    tracks: SceneTracks = field(default_factory=SceneTracks)
    detector: OnlineState = field(default_factory=OnlineState)
    policies: dict[int, AgentPolicy] = field(default_factory=dict)
    plans: dict[int, tuple[int, FloatArray, FloatArray]] = field(default_factory=dict)
    path_s_m: dict[int, tuple[str, float]] = field(default_factory=dict)  # id -> (route, s)
    pending: PendingPlans | None = None
    last_frame: int = -1


@dataclass(frozen=True, eq=False)
class Switch:
    """An agent changing source at a frame; detector_steps: how many observations
    after the failing prediction the detector fired (0 for a switch back)."""

    agent_id: int
    frame: int
    to_source: str
    score: float
    detector_steps: int


@dataclass(frozen=True, eq=False)
class Observation:
    """A frame observed: slots (N,) of its agents in the scene's tracks, the
    stage clock and the counters so far."""

    slots: np.ndarray
    clock: _Stages
    counters: Counter[str]


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What one frame produced: the prediction message (t_pub_ns still 0), the
    e2e and planner predictions by agent row (NaN rows where none), the scene's
    tracks after the frame, switches and per-stage times."""

    pred: PredFrame
    e2e_mean_xy_m: FloatArray
    e2e_std_xy_m: FloatArray
    plan_mean_xy_m: FloatArray
    plan_std_xy_m: FloatArray
    tracks: SceneTracks
    rows: np.ndarray  # (N,) slot of each predicted agent in `tracks`
    switches: tuple[Switch, ...]
    stages_ms: dict[str, float]
    counters: Counter[str]


class Pipeline:
    """The per-frame processing of every scene an instance serves."""

    def __init__(
        self,
        lstm: SocialLstm,
        planner: PlanningPredictor,
        detector: OnlineDetector,
        config: PolicyConfig = PolicyConfig(),
    ) -> None:
        self.lstm = lstm
        self.planner = planner
        self.detector = detector
        self.config = config
        self.track_store = TrackStore(config.track)
        self.scenes: dict[str, SceneState] = {}

    def warm_up(self) -> None:
        """One LSTM pass and one solve of each compiled QP on a made-up straight
        road, so that torch's first pass and cvxpy's first compiles (about a
        second) happen before the first frame, not in it."""
        road = np.stack([np.linspace(0.0, 200.0, 41), np.zeros(41)], axis=1)
        path = ReferencePath.from_polyline("warm-up", road, 10.0)
        h = self.lstm.config.history_frames
        n = max(self.planner.config.slots, 2)
        history = np.zeros((n, h, 2))
        history[..., 0] = 10.0 * np.arange(n)[:, None] + np.arange(h) * 0.8
        batch, _ = batch_from_scene(
            history, np.ones((n, h), bool), [path] * n, self.lstm.config.inputs
        )
        self.lstm.predict(batch)
        request = PlanRequest(path=path, s0_m=20.0, d0_m=0.0, v0_mps=8.0)
        self.planner.plan([request])
        self.planner.plan([request] * n)

    def set_map(self, scene: str, road_map: RoadMap) -> None:
        state = self.scenes.setdefault(scene, SceneState(scene))
        state.road_map = road_map
        state.paths = road_map.reference_paths()
        state.bank = PathBank(list(state.paths.values())) if state.paths else None

    def process(self, obs: ObsFrame, t_recv_ns: int) -> FrameResult:
        """Observe, predict and then plan one frame (its frame id later than the
        scene's last: the caller checks order and that the scene is known). The
        daemon runs the three steps itself, publishing between predict and plan."""
        result = self.predict(obs, self.observe(obs), t_recv_ns)
        result.counters.update(self.plan_pending(obs.scene))
        return result

    def observe(self, obs: ObsFrame) -> Observation:
        """Tracks and detector updated with the frame's observations (every frame,
        also those that are skipped under overload)."""
        clock = _Stages()
        counters: Counter[str] = Counter()
        scene = self.scenes.setdefault(obs.scene, SceneState(obs.scene))
        ids = np.asarray(obs.ids, dtype=np.int64)
        xy = obs.xy_m.astype(np.float64)
        scene.tracks, update = self.track_store.update(
            scene.tracks,
            obs.frame,
            ids,
            obs.agent_types,
            xy,
            obs.routes,
            obs.length_m.astype(np.float64),
            obs.width_m.astype(np.float64),
        )
        counters["agents_reused"] += len(update.reused)
        gone = set(update.dropped) | set(update.reused)
        for agent in gone:
            scene.policies.pop(agent, None)
            scene.plans.pop(agent, None)
            scene.path_s_m.pop(agent, None)
        if gone:
            scene.detector = scene.detector.keep(~np.isin(scene.detector.owner, list(gone)))
        for agent, new in zip(ids.tolist(), update.new.tolist()):
            if new:
                scene.policies[agent] = AgentPolicy(since_frame=obs.frame)
        clock.lap("tracks")

        # Detector: the new observation of every agent, to its outstanding predictions.
        det = scene.detector
        row_of = _rows_of(ids, det.owner)
        present = row_of >= 0
        observed = xy[np.maximum(row_of, 0)] if len(det) else np.zeros((0, 2))
        scene.detector = self.detector.update(det, observed, obs.frame, present)
        scene.last_frame = obs.frame
        clock.lap("detector")
        return Observation(update.slots, clock, counters)

    def predict(self, obs: ObsFrame, observation: Observation, t_recv_ns: int) -> FrameResult:
        """Predict every agent of the frame just observed (module docstring)."""
        scene = self.scenes[obs.scene]
        clock, counters = observation.clock, observation.counters
        ids = np.asarray(obs.ids, dtype=np.int64)
        xy = obs.xy_m.astype(np.float64)
        det = scene.detector

        # One batched LSTM pass over every agent with a full history and a path.
        tracks = scene.tracks
        rows = observation.slots
        paths = [scene.paths.get(r) if r is not None else None for r in tracks.routes]
        n = len(ids)
        e2e_mean = np.full((n, FUTURE_FRAMES, 2), np.nan)
        e2e_std = np.full((n, FUTURE_FRAMES, 2), np.nan)
        full = tracks.history_valid[rows].all(axis=1) & np.array(
            [paths[k] is not None for k in rows], dtype=bool
        )
        targets = rows[full]
        if len(targets):
            # Last frame's arc length on the same route as a hint: the projection
            # then searches a window around it, not the whole path.
            hints = np.full(len(tracks), np.nan)
            for k, agent, route in zip(rows.tolist(), ids.tolist(), obs.routes):
                known = scene.path_s_m.get(agent)
                if known is not None and known[0] == route:
                    hints[k] = known[1]
            batch, _ = batch_from_scene(
                tracks.history_xy_m,
                tracks.history_valid,
                paths,
                self.lstm.config.inputs,
                targets,
                hints,
                scene.bank,
            )
            for agent, k, s_m in zip(ids[full].tolist(), targets.tolist(), batch.path_s_m):
                scene.path_s_m[agent] = (str(tracks.routes[k]), float(s_m))
            pred = self.lstm.predict(batch)
            e2e_mean[full], e2e_std[full] = pred.mean_xy_m, pred.std_xy_m
            det = self.detector.add(det, pred, obs.frame, ids[full])
        clock.lap("lstm")
        cv = self.track_store.kalman.predict(tracks.kalman.select(rows))
        scene.detector = det

        score, switches = self._switch(scene, ids, full, obs.frame)
        if self.config.force_plan_agents:
            self._force_plan(scene, ids, full, obs.frame)
        clock.lap("policy")

        # The latest plans, advanced to now. New and stale plans are solved after
        # this frame is published (plan_pending): no solve ever delays a frame, and
        # an agent that has just switched is published from the planner one frame
        # later (its e2e prediction until then).
        sources = [scene.policies[a].source for a in ids.tolist()]
        plan_mean = np.full((n, FUTURE_FRAMES, 2), np.nan)
        plan_std = np.full((n, FUTURE_FRAMES, 2), np.nan)
        on_plan = np.zeros(n, dtype=bool)
        fresh, refresh = [], []
        for i, source in enumerate(sources):
            if source != "plan":
                continue
            agent = int(ids[i])
            cached = scene.plans.get(agent)
            if cached is None or cached[0] < scene.policies[agent].since_frame:
                fresh.append(i)
                continue
            age = obs.frame - cached[0]
            if age >= self.config.replan_every_frames:
                refresh.append((age, i))
            plan_mean[i] = _advanced(cached[1], age)
            plan_std[i] = _advanced(cached[2], age, hold=True)
            on_plan[i] = True
        refresh.sort(reverse=True)
        due = fresh + [i for _, i in refresh[: self.config.max_replans_per_frame]]
        scene.pending = (
            PendingPlans(obs.frame, rows, np.array(due), ids, paths, xy, e2e_mean, cv)
            if due
            else None
        )
        for agent in [a for a in scene.plans if scene.policies.get(a, _E2E).source != "plan"]:
            del scene.plans[agent]
        published = tuple(
            "plan" if on_plan[i] else ("e2e" if s == "plan" else s) for i, s in enumerate(sources)
        )
        mean = np.where(on_plan[:, None, None], plan_mean, e2e_mean)
        std = np.where(on_plan[:, None, None], plan_std, e2e_std)
        use_cv = np.array([s == "cv" for s in published], dtype=bool)
        mean[use_cv], std[use_cv] = cv.mean_xy_m[use_cv], cv.std_xy_m[use_cv]
        clock.lap("plans")
        pred_frame = PredFrame(
            scene=obs.scene,
            frame=obs.frame,
            t_send_ns=obs.t_send_ns,
            t_recv_ns=t_recv_ns,
            t_pub_ns=0,
            ids=obs.ids,
            sources=published,  # type: ignore[arg-type]
            mean_xy_m=mean,
            std_xy_m=std,
            score=np.nan_to_num(score, nan=0.0, neginf=0.0),
            switched=tuple(bool(v) for v in on_plan),
            since_frame=tuple(scene.policies[a].since_frame for a in ids.tolist()),
            stages_ms=clock.stages_ms,
        )
        return FrameResult(
            pred_frame,
            e2e_mean,
            e2e_std,
            plan_mean,
            plan_std,
            tracks,
            rows,
            tuple(switches),
            clock.stages_ms,
            counters,
        )

    def _switch(
        self, scene: SceneState, ids: np.ndarray, full: np.ndarray, frame: int
    ) -> tuple[FloatArray, list[Switch]]:
        """The switching policy (module docstring) for the frame's agents: each
        one's alarm (its score, NaN where none) and the switches it made."""
        det = scene.detector
        switches: list[Switch] = []
        policies = []
        for i, agent in enumerate(ids.tolist()):
            policy = scene.policies.setdefault(agent, AgentPolicy(since_frame=frame))
            if not full[i]:
                if policy.source != "cv":
                    policy.source, policy.since_frame = "cv", frame
            elif policy.source == "cv":
                policy.source, policy.since_frame = "e2e", frame
            policies.append(policy)
        # Each agent's alarm: the largest statistic over its predictions made since
        # its current source was chosen (those made before a switch have had their
        # say: no flapping on old evidence).
        since = np.array([p.since_frame for p in policies], dtype=np.int64)
        row = _rows_of(ids, det.owner)
        safe = np.maximum(row, 0)
        current = (row >= 0) & np.isfinite(det.statistic) & (det.made_frame >= since[safe])
        current &= full[safe]
        alarms = np.full(len(ids), -np.inf)
        np.maximum.at(alarms, row[current], det.statistic[current])
        counted = np.zeros(len(ids), dtype=bool)
        counted[row[current]] = True
        score = np.where(counted, alarms, np.nan)
        for i, policy in enumerate(policies):
            if not full[i]:
                continue
            agent, alarm = int(ids[i]), float(alarms[i])
            if policy.source == "e2e" and self.detector.fires(alarm):
                mine = np.flatnonzero(current & (row == i))
                firing = mine[np.argmax(det.statistic[mine])]
                policy.source, policy.since_frame, policy.regained_frames = "plan", frame, 0
                policy.detector_steps = int(det.seen[firing])
                switches.append(Switch(agent, frame, "plan", alarm, policy.detector_steps))
            elif policy.source == "plan":
                regained = counted[i] and not self.detector.fires(alarm)
                policy.regained_frames = policy.regained_frames + 1 if regained else 0
                if policy.regained_frames >= self.config.switch_back_frames:
                    policy.source, policy.since_frame = "e2e", frame
                    switches.append(Switch(agent, frame, "e2e", alarm, 0))
        return score, switches

    def plan_pending(self, scene_name: str) -> Counter[str]:
        """Solve the plans the scene's last predicted frame left due (new
        switches, then the stalest), in one stacked solve; call it after that
        frame is published and before the scene's next frame is observed."""
        counters: Counter[str] = Counter()
        scene = self.scenes.get(scene_name)
        pending = scene.pending if scene is not None else None
        if scene is None or pending is None:
            return counters
        scene.pending = None
        requests = self._plan_requests(
            scene,
            pending.rows,
            pending.due,
            pending.paths,
            pending.xy_m,
            pending.e2e_mean_xy_m,
            pending.cv,
        )
        plan = self.planner.plan(requests)
        for i, mean, std in zip(pending.due.tolist(), plan.mean_xy_m, plan.std_xy_m):
            scene.plans[int(pending.ids[i])] = (pending.frame, mean, np.maximum(std, 1e-3))
        counters["plans_solved"] += len(requests)
        counters["plan_fallbacks"] += sum(s.value != "optimal" for s in plan.status)
        return counters

    def _force_plan(self, scene: SceneState, ids: np.ndarray, full: np.ndarray, frame: int) -> None:
        """Hold the lowest-id agents with a full history and a route on the planner."""
        eligible = sorted(int(a) for a in ids[full])
        for agent in eligible[: self.config.force_plan_agents]:
            policy = scene.policies[agent]
            if policy.source != "plan":
                policy.source, policy.since_frame, policy.regained_frames = "plan", frame, 0

    def _plan_requests(
        self,
        scene: SceneState,
        rows: np.ndarray,
        planned: np.ndarray,
        paths: list[ReferencePath | None],
        xy: FloatArray,
        e2e_mean: FloatArray,
        cv: Prediction,
    ) -> list[PlanRequest]:
        config = self.planner.config
        tracks = scene.tracks
        others_future = np.where(np.isnan(e2e_mean), cv.mean_xy_m, e2e_mean)
        others_xy = np.concatenate([xy[:, None], others_future], axis=1)  # (N, T + 1, 2)
        lengths = np.where(tracks.length_m[rows] > 0, tracks.length_m[rows], 4.5)
        requests = []
        for i in planned:
            k = rows[i]
            path = paths[k]
            assert path is not None  # on the planner only with a path (policy)
            state = frenet_state(path, tracks.history_xy_m[k], tracks.history_valid[k], config)
            reach = PLAN_REACH_M + 3.0 * state.v0_mps
            near = np.hypot(*(others_xy - xy[i]).transpose(2, 0, 1)).min(axis=1) <= reach
            others = near & (np.arange(len(rows)) != i)
            s, valid, ahead_length = corridor_ahead(
                path, state.s0_m, state.v0_mps, others_xy[others], lengths[others], config
            )
            requests.append(
                PlanRequest(
                    path=path,
                    s0_m=state.s0_m,
                    d0_m=state.d0_m,
                    v0_mps=state.v0_mps,
                    a0_mps2=state.a0_mps2,
                    length_m=float(tracks.length_m[k]),
                    ahead_s_m=s,
                    ahead_valid=valid,
                    ahead_length_m=ahead_length,
                    stop_s_m=stop_to_respect(path, state, config),
                )
            )
        return requests


_E2E: Final = AgentPolicy(source="e2e")


def _rows_of(ids: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """(P,) the row of each owner in the (N,) distinct ids, -1 where absent."""
    if len(ids) == 0:
        return np.full(len(owner), -1, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    pos = np.minimum(np.searchsorted(ids[order], owner), len(ids) - 1)
    return np.where(ids[order][pos] == owner, order[pos], -1).astype(np.int64)


def _advanced(plan: FloatArray, steps: int, hold: bool = False) -> FloatArray:
    """A (F, 2) plan made `steps` frames ago as of now: its first `steps` rows
    dropped, the end extended by its last step (constant velocity), or with
    `hold` by repeating its last row (standard deviations)."""
    if steps == 0:
        return plan
    steps = min(steps, len(plan) - 1)
    last_step = np.zeros(2) if hold else plan[-1] - plan[-2]
    tail = plan[-1] + last_step * np.arange(1, steps + 1)[:, None]
    return np.concatenate([plan[steps:], tail])
