"""One frame of one scene through the service, no I/O:

    route belief (replay.routes: the route each agent follows, inferred from
    the map and what it has done so far, unless the observation names one)
    -> track store -> online detector update with the new observation -> one
    batched LSTM pass (Kalman cv prediction for agents without a full history
    or a route) -> switching policy (service.policy; the agents it starts on
    the planner, the stream having shown the LSTM failing, are counted as
    agents_started_on_plan) -> the prediction message
    (agents on the planner from their latest plan) -> [published] -> a plan
    job (service.planner_worker.PlanJob) for the agents that have just switched
    and the stalest plans -> the planner (one stacked cvxpy solve) -> its plans
    installed (install_plans).

The daemon solves the jobs in a planner process of its own and installs the
plans when they come back: no frame ever waits for a solve. An agent that
switches is published from its e2e prediction (source e2e, `switched` false)
until its first plan is in, then from the planner; the frames it waited are
reported per frame (FrameResult.plan_waits_frames). A scene has at most one
job in flight: plans due meanwhile wait for the next frame after it returns,
so a slow planner lowers the plan rate, never the frame rate. `process` runs
the same steps with the solve inline (offline, benchmarks, tests).

Routes. An agent's predictions follow its most probable route (the belief's
best; an observation's route, a comparison run's oracle, wins where it names
one of the map's). An agent with no route gets the Kalman prediction and a
reason counted per frame: no_route_not_a_vehicle (pedestrians, bicycles),
no_route_off_map (no candidate: off the lanes, a parking lot), no_route_no_map.
One with a route but not yet a full history (new to the scene) gets the Kalman
prediction bent onto its route: as far along it as the constant velocity goes,
at the lateral offset it has now (`_along_routes`), instead of straight ahead
off a curving lane.

Modes. The agents the route belief saw have their candidate routes grouped
into ways (replay.routes.ways, the `ways` stage); each way past an agent's
first, up to PipelineConfig.route_modes - 1 of probability 0.05 or more, is a
mode: its rows join the frame's one LSTM batch, along the way's route from the
belief's arc length on it (an agent with no full history has none). The
frame publishes them (wire `modes`, their stds calibrated as the e2e
source's, with its tail) and each agent's `way_p`, the probability of the way
its published predictions follow. The detector and the policy see the main
rows only.

Calibration. With an online calibrator (detectors.calibration) every std
the frame publishes (and the e2e and plan stds the Rerun recording draws) is
the raw one times the calibrator's scale for its source and horizon step, and
is published with that step's tail (a Student-t; 0, the Gaussian, without a
calibrator); the calibrator watches the raw published predictions, and
the raw e2e ones of agents published from another source (`_to_calibrate`),
and resolves them with each new observation (adaptive conformal), so the
scales follow a shift as it happens. The detector and the policy see the raw
predictions. Only the scaling is on the frame path: the frame's observations
and predictions reach the calibrator after publication (`learn`, as plan jobs
are made), so a frame's scales are those of the observations up to the frame
before.

The fallback's blend. An agent on the planner is published from its plan
blended with its own e2e and Kalman predictions, the shares chosen per scene
online from how each set of shares' blends of the scene's fallback agents have
done (service.plan_blend; the plan alone until the evidence says otherwise).
The source stays `plan`; the shares are in FrameResult.plan_weight and
cv_weight and the decision log. The calibrator sees the published blend,
Rerun's plan layer the raw plan.

The planner's neighbours are the other agents' e2e predictions of this very
frame (the paper predicts them iteratively with simpler models offline; the
service has better ones at hand for free), projected into each planned
agent's corridor.
"""

from __future__ import annotations

import itertools
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Final

import numpy as np

from detectors.calibration import SOURCES, CalibrationState, OnlineCalibrator
from detectors.online import OnlineDetector, OnlineState
from predictors.kalman import KalmanState, along_paths_xy_m
from predictors.lstm.batch import batch_from_scene
from predictors.lstm.social_lstm import SocialLstm
from predictors.planning.planner import MIN_STD_M, PlanningPredictor, PlanStatus
from predictors.prediction import Prediction
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.geometry import ReferencePath
from replay.maps import RoadMap
from replay.path_bank import PathBank
from replay.routes import BeliefConfig, RouteBelief, RouteIndex
from replay.routes.belief import BeliefFrame
from replay.routes.prior import RoutePrior, prior_for
from replay.routes.together import together_table
from replay.routes.ways import BELIEF_TOP_K, ROUTE_MODES, check_route_modes
from replay.stream.wire import ObsFrame, PredFrame, PredModes
from replay.types import FUTURE_FRAMES, Source, boxes_or_default_m
from service.modes import Modes, frame_modes
from service.plan_blend import CV, PLAN, SHARES, BlendState, blend
from service.planner_worker import (
    PlanJob,
    PlanResult,
    solve_job,
    warm_up_planner,
    warm_up_road,
)
from service.policy import Policy, Switch, SwitchingConfig, SwitchingPolicy, SwitchingState, rows_of
from service.tracks import SceneTracks, TrackConfig, TrackStore

REPLAN_EVERY_FRAMES: Final = 5
MAX_REPLANS_PER_FRAME: Final = 2
MAX_PLAN_AGE_FRAMES: Final = 15
ALONG_ROUTE_WINDOW_M: Final = 10.0  # around the belief's arc length, where it has one
_BELIEF: Final = BeliefConfig(top_k=BELIEF_TOP_K)
_GENERATIONS = itertools.count()


class _Stages:
    """Wall time of consecutive stages, in ms."""

    def __init__(self) -> None:
        self.stages_ms: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, name: str) -> None:
        """The time since the last lap, added to stage `name`."""
        now = time.perf_counter()
        self.stages_ms[name] = self.stages_ms.get(name, 0.0) + (now - self._last) * 1e3
        self._last = now


@dataclass(frozen=True)
class PipelineConfig:
    """switching: the switching policy's settings. replan_every_frames: an agent
    on the planner is re-planned at its switch and then every this many frames;
    in between its last plan is published advanced in time (its first steps
    dropped, the end extended at its final velocity), which bounds the solver's
    share of a frame (planners re-plan at a few hertz for the same reason). An
    agent that has just switched is always planned; refreshes of older plans are
    limited to max_replans_per_frame per frame, the stalest first, so that a
    backlog (frames skipped under load) cannot make every frame re-plan everyone.
    A plan older than max_plan_age_frames (a planner that cannot keep up: many
    agents on it, a fast replay) is not published: its agent is published from
    its e2e prediction, as one awaiting its first plan, until a newer plan is
    in (counted per frame as plans_too_old); its re-plan stays due.
    route_modes: the most ways (replay.routes.ways) an agent's predictions are
    published for: its route's, and up to route_modes - 1 other ways as modes,
    each with its own e2e prediction (1: no modes). route_priors: route
    frequencies counted on recordings of the maps the service may be sent
    (replay.routes.prior); a scene's route belief starts from the one counted
    for its map's routes, uniform where none is."""

    switching: SwitchingConfig = field(default_factory=SwitchingConfig)
    replan_every_frames: int = REPLAN_EVERY_FRAMES
    max_replans_per_frame: int = MAX_REPLANS_PER_FRAME
    max_plan_age_frames: int = MAX_PLAN_AGE_FRAMES
    track: TrackConfig = field(default_factory=TrackConfig)
    route_modes: int = ROUTE_MODES
    route_priors: tuple[RoutePrior, ...] = ()

    def __post_init__(self) -> None:
        check_route_modes(self.route_modes)
        if self.replan_every_frames < 1:
            raise ValueError(f"replan_every_frames must be >= 1, got {self.replan_every_frames}")
        if self.max_plan_age_frames < self.replan_every_frames:
            raise ValueError(
                f"max_plan_age_frames ({self.max_plan_age_frames}) must be >= "
                f"replan_every_frames ({self.replan_every_frames})"
            )
        if self.max_replans_per_frame < 0:
            raise ValueError(
                f"max_replans_per_frame must be >= 0, got {self.max_replans_per_frame}"
            )


@dataclass(frozen=True, eq=False)
class Plan:
    """An agent's plan made at `made_frame`: mean and std (F, 2) world metres."""

    made_frame: int
    mean_xy_m: FloatArray
    std_xy_m: FloatArray

    def as_of(self, frame: int) -> tuple[FloatArray, FloatArray]:
        """The plan at a later frame: its first steps dropped, the mean extended
        at its last velocity, the std holding its last value."""
        steps = min(frame - self.made_frame, len(self.mean_xy_m) - 1)
        if steps <= 0:
            return self.mean_xy_m, self.std_xy_m
        ahead = np.arange(1, steps + 1)[:, None]
        velocity = self.mean_xy_m[-1] - self.mean_xy_m[-2]
        mean = np.concatenate([self.mean_xy_m[steps:], self.mean_xy_m[-1] + velocity * ahead])
        std = np.concatenate([self.std_xy_m[steps:], np.repeat(self.std_xy_m[-1:], steps, 0)])
        return mean, std


@dataclass(frozen=True, eq=False)
class PendingPlans:
    """What a predicted frame leaves for the planner: the frame, the rows (of
    its N agents) due for a plan, and the frame's agents: slots in the tracks,
    ids, positions and predictions (the planned agents' neighbours)."""

    frame: int
    due: IntArray
    slots: IntArray
    ids: IntArray
    xy_m: FloatArray
    predicted_xy_m: FloatArray  # (N, F, 2): e2e where there is one, else cv


@dataclass(frozen=True, eq=False)
class _ToCalibrate:
    """The raw predictions of a frame the calibrator watches (`_to_calibrate`),
    their sources and agents."""

    sources: tuple[Source, ...]
    raw: Prediction
    owners: IntArray


def _to_calibrate(
    published: tuple[Source, ...],
    mean: FloatArray,
    std: FloatArray,
    ids: IntArray,
    e2e: _Rows,
    has_e2e: BoolArray,
) -> _ToCalibrate:
    """What the calibrator watches of a frame: every published prediction with
    a finite Gaussian, and the raw e2e prediction of every agent published
    from another source. A source's scale is learnt from all of its
    predictions, not only from those the policy kept: under noise the hybrid
    publishes e2e for a frame or two before the detector fires, too few
    resolved steps to learn the e2e scale from (its published e2e regions
    held 0 - 5 % of the later positions at 1 sigma, README)."""

    def finite(m: FloatArray, s: FloatArray) -> BoolArray:
        return np.asarray(np.isfinite(m).all(axis=(1, 2)) & (s > 0).all(axis=(1, 2)))

    ok = finite(mean, std)
    other = has_e2e & np.array([s is not Source.E2E for s in published], dtype=bool)
    other &= finite(e2e.mean_xy_m, e2e.std_xy_m)
    sources = tuple(published[i] for i in np.flatnonzero(ok).tolist())
    sources += (Source.E2E,) * int(other.sum())
    raw = Prediction(
        np.concatenate([mean[ok], e2e.mean_xy_m[other]]),
        np.concatenate([std[ok], e2e.std_xy_m[other]]),
    )
    return _ToCalibrate(sources, raw, np.concatenate([ids[ok], ids[other]]))


@dataclass(frozen=True, eq=False)
class _ToLearn:
    """A predicted frame for `learn`: its frame, agents (N,) and their observed
    positions (N, 2); for the fallback's blend, the agents published from the
    planner that had an e2e prediction too (M,): none but under the hybrid
    policy) with their raw plan, e2e and Kalman means (M, 3, F, 2); for the calibrator
    (None without one) the frame's published predictions."""

    frame: int
    ids: IntArray
    xy_m: FloatArray
    fallback_ids: IntArray
    fallback_means_xy_m: FloatArray
    calibration: Callable[[], _ToCalibrate] | None = None  # built in `learn`, off the frame path


@dataclass(eq=False)
class SceneState:
    """A scene's state; `generation` is new for every restart (a plan job made
    before it is stale), `planning` the job in flight (None when none), and
    `awaiting` agent -> the frame it switched to the planner, until its first
    plan is published."""

    scene: str
    generation: int = field(default_factory=lambda: next(_GENERATIONS))
    paths: dict[str, ReferencePath] = field(default_factory=dict)
    bank: PathBank | None = None  # the map's paths, for the batched projections
    road_map: RoadMap | None = None
    route_index: RouteIndex | None = None  # the map's routes, for the route belief
    belief: RouteBelief | None = None
    route_prior: RoutePrior | None = None  # the belief's prior (None: uniform)
    tracks: SceneTracks = field(default_factory=SceneTracks)
    detector: OnlineState = field(default_factory=OnlineState)
    switching: SwitchingState = field(default_factory=SwitchingState)
    plans: dict[int, Plan] = field(default_factory=dict)
    path_s_m: dict[int, tuple[str, float]] = field(default_factory=dict)  # id -> (route, s)
    pending: PendingPlans | None = None
    planning: int | None = None
    awaiting: dict[int, int] = field(default_factory=dict)
    calibration: CalibrationState | None = None  # with a calibrator: its state
    blend: BlendState = field(default_factory=BlendState)  # the fallback's plan share
    # the last predicted frame's observations and raw predictions, for `learn`
    to_learn: _ToLearn | None = None


@dataclass(frozen=True, eq=False)
class Observation:
    """A frame observed: slots (N,) of its agents in the scene's tracks, the
    route each follows (None: none) with its probability (N,) and the agent's
    arc length on it where the route belief projected it (N,) (NaN: not), the
    stage clock, the counters so far and the agents forgotten as it was
    observed (dropped, or an id reused: sorted)."""

    slots: IntArray
    clock: _Stages
    counters: Counter[str]
    routes: tuple[str | None, ...]
    route_p: FloatArray
    route_s_m: FloatArray
    forgotten: tuple[int, ...] = ()
    asked: _Asked | None = None  # what the route belief said, None where it was not asked


@dataclass(frozen=True, eq=False)
class _Asked:
    """The rows (of a frame's N agents) the route belief saw, its update for
    them and their speeds (m/s)."""

    rows: IntArray
    frame: BeliefFrame
    speed_mps: FloatArray


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What one frame produced for its N agents: the published choice (sources,
    mean and std (N, F, 2), the detector's alarm (N,) with NaN where none,
    on_plan (N,) published from a plan, since_frame), the e2e and planner
    predictions (NaN rows where none), the scene's tracks after the frame with
    each agent's slot (N,), switches, per-stage times and counters."""

    scene: str
    frame: int
    epoch: int
    t_send_ns: int
    ids: tuple[int, ...]
    sources: tuple[Source, ...]
    mean_xy_m: FloatArray
    std_xy_m: FloatArray
    score: FloatArray
    on_plan: BoolArray
    since_frame: tuple[int, ...]
    e2e_mean_xy_m: FloatArray
    e2e_std_xy_m: FloatArray
    plan_mean_xy_m: FloatArray
    plan_std_xy_m: FloatArray
    tracks: SceneTracks
    slots: IntArray
    switches: tuple[Switch, ...]
    stages_ms: dict[str, float]
    counters: Counter[str]
    plan_waits_frames: tuple[int, ...] = ()  # per agent whose first plan is published now
    routes: tuple[str | None, ...] = ()  # the route each agent's predictions follow
    route_p: FloatArray = field(default_factory=lambda: np.zeros(0))  # its probability (N,)
    forgotten: tuple[int, ...] = ()  # agents forgotten before this frame's decisions
    started_on_plan: tuple[int, ...] = ()  # agents the policy started on the planner
    plan_weight: float = 1.0  # the plan's share of the fallback rows (service.plan_blend)
    cv_weight: float = 0.0  # the Kalman prediction's share of them (e2e's: the rest)
    # the published tails (N, F) (detectors.calibration; empty: 0, Gaussian, for
    # every agent), and the e2e and plan layers' (F,)
    tail: FloatArray = field(default_factory=lambda: np.zeros(0))
    e2e_tail: FloatArray = field(default_factory=lambda: np.zeros(FUTURE_FRAMES))
    plan_tail: FloatArray = field(default_factory=lambda: np.zeros(FUTURE_FRAMES))
    modes: Modes | None = None  # the agents' other ways (None: none); their tail is e2e_tail

    def pred_frame(
        self, t_recv_ns: int = 0, t_pub_ns: int = 0, stages_ms: dict[str, float] | None = None
    ) -> PredFrame:
        """The prediction message (built and validated once, at publication)."""
        modes, n = self.modes, len(self.ids)
        return PredFrame(
            scene=self.scene,
            frame=self.frame,
            t_send_ns=self.t_send_ns,
            t_recv_ns=t_recv_ns,
            t_pub_ns=t_pub_ns,
            ids=self.ids,
            sources=self.sources,
            mean_xy_m=self.mean_xy_m.astype(np.float32),
            std_xy_m=self.std_xy_m.astype(np.float32),
            score=self.score.astype(np.float32),
            switched=tuple(bool(v) for v in self.on_plan),
            since_frame=self.since_frame,
            stages_ms=self.stages_ms if stages_ms is None else stages_ms,
            epoch=self.epoch,
            routes=self.routes,
            route_p=self.route_p.astype(np.float32),
            tail=self.tail.astype(np.float32),
            way_p=(modes.way_p if modes is not None else np.full(n, np.nan)).astype(np.float32),
            modes=None
            if modes is None or not len(modes.rows)
            else PredModes(
                rows=tuple(modes.rows.tolist()),
                routes=modes.routes,
                p=modes.p.astype(np.float32),
                mean_xy_m=modes.mean_xy_m.astype(np.float32),
                std_xy_m=modes.std_xy_m.astype(np.float32),
                tail=np.broadcast_to(self.e2e_tail, (len(modes.rows), FUTURE_FRAMES)).astype(
                    np.float32
                ),
            ),
        )


def _belief(index: RouteIndex | None, prior: RoutePrior | None) -> RouteBelief | None:
    if index is None:
        return None
    return RouteBelief(index, _BELIEF, None if prior is None else prior.weights)


class Pipeline:
    """The per-frame processing of every scene an instance serves."""

    def __init__(
        self,
        lstm: SocialLstm,
        planner: PlanningPredictor,
        detector: OnlineDetector,
        config: PipelineConfig = PipelineConfig(),
        calibrator: OnlineCalibrator | None = None,
    ) -> None:
        self.lstm = lstm
        self.planner = planner
        self.detector = detector
        self.calibrator = calibrator  # None: the raw stds are published
        self.policy = SwitchingPolicy(detector, config.switching)
        self.config = config
        self.track_store = TrackStore(config.track)
        self.scenes: dict[str, SceneState] = {}
        self._job_ids = itertools.count()

    def warm_up(self, planner: bool = True) -> None:
        """One LSTM pass (and, with `planner`, one solve of each compiled QP) on
        a made-up straight road, so that torch's first pass and cvxpy's first
        compiles (about a second) happen before the first frame, not in it."""
        path = warm_up_road()
        h = self.lstm.config.history_frames
        n = max(self.planner.config.slots, 2)
        history = np.zeros((n, h, 2))
        history[..., 0] = 10.0 * np.arange(n)[:, None] + np.arange(h) * 0.8
        batch, _ = batch_from_scene(
            history, np.ones((n, h), bool), [path] * n, self.lstm.config.inputs
        )
        self.lstm.predict(batch)
        if planner:
            warm_up_planner(self.planner)

    def restart(self, scene: str) -> None:
        """Start a scene anew (a new stream): no tracks, detector state,
        switching state or plans; its map stays until a new one is set."""
        old = self.scenes.get(scene)
        state = self.scenes[scene] = SceneState(scene)
        if old is not None:
            state.road_map, state.paths, state.bank = old.road_map, old.paths, old.bank
            state.route_index, state.route_prior = old.route_index, old.route_prior
            state.belief = _belief(state.route_index, state.route_prior)

    def _scene(self, name: str) -> SceneState:
        """The scene's state, a new one for a scene not seen yet."""
        scene = self.scenes.get(name)
        if scene is None:
            scene = self.scenes[name] = SceneState(name)
        return scene

    def drop(self, scene: str) -> None:
        """Forget a scene (its stream has closed)."""
        self.scenes.pop(scene, None)

    def set_map(self, scene: str, road_map: RoadMap) -> None:
        state = self._scene(scene)
        state.road_map = road_map
        state.paths = road_map.reference_paths()
        state.bank = PathBank(list(state.paths.values())) if state.paths else None
        state.route_index = RouteIndex(road_map) if road_map.routes else None
        state.route_prior = prior_for(road_map, self.config.route_priors)
        state.belief = _belief(state.route_index, state.route_prior)
        if state.route_index is not None and self.config.route_modes > 1:
            together_table(state.route_index)  # built now, not in a frame (service.modes)

    def process(self, obs: ObsFrame) -> FrameResult:
        """Observe, predict and then plan one frame inline (its frame id later
        than the scene's last: the caller checks order and that the scene is
        known). The daemon runs the steps itself: it publishes between predict
        and the plan job, and solves the job in its planner process."""
        result = self.predict(obs, self.observe(obs))
        self.learn(obs.scene)
        result.counters.update(self.plan_now(obs.scene))
        return result

    def learn(self, scene_name: str) -> None:
        """The scene's last predicted frame to the fallback's blend
        (service.plan_blend) and to the online calibrator (module docstring):
        its observations resolve their outstanding predictions, its raw
        predictions join them. Call it after publication."""
        scene = self.scenes.get(scene_name)
        if scene is None or scene.to_learn is None:
            return
        todo, scene.to_learn = scene.to_learn, None
        if len(todo.fallback_ids) or len(scene.blend.ids):
            scene.blend.observe(todo.frame, todo.ids, todo.xy_m)
            scene.blend.add(todo.frame, todo.fallback_ids, todo.fallback_means_xy_m)
        cal, made = self.calibrator, todo.calibration
        if cal is not None and made is not None and scene.calibration is not None:
            state = cal.update(scene.calibration, todo.frame, todo.ids, todo.xy_m)
            watched = made()
            scene.calibration = cal.add(
                state, watched.sources, watched.raw, todo.frame, watched.owners
            )

    def plan_now(self, scene_name: str) -> Counter[str]:
        """The scene's plan job, if any, solved here and installed."""
        job = self.plan_job(scene_name)
        if job is None:
            return Counter()
        return self.install_plans(PlanResult(job, *solve_job(self.planner, job)))

    def observe(self, obs: ObsFrame) -> Observation:
        """Tracks and detector updated with the frame's observations (every frame,
        also those that are skipped under overload)."""
        clock = _Stages()
        counters: Counter[str] = Counter()
        scene = self._scene(obs.scene)
        ids = np.asarray(obs.ids, dtype=np.int64)
        xy = obs.xy_m.astype(np.float64)
        routes, route_p, route_s_m, asked = self._routes(scene, obs, ids, xy, counters)
        clock.lap("routes")
        scene.tracks, update = self.track_store.update(
            scene.tracks,
            obs.frame,
            ids,
            obs.agent_types,
            xy,
            routes,
            obs.length_m.astype(np.float64),
            obs.width_m.astype(np.float64),
            obs.velocity_mps,
        )
        counters["agents_reused"] += len(update.reused)
        gone = set(update.dropped) | set(update.reused)
        self.policy.forget(scene.switching, gone)
        for agent in gone:
            scene.plans.pop(agent, None)
            scene.path_s_m.pop(agent, None)
            scene.awaiting.pop(agent, None)
        if scene.belief is not None and update.dropped:
            scene.belief.forget(update.dropped)
        if gone:
            scene.detector = self.detector.forget(scene.detector, list(gone))
        calibrator = self.calibrator
        if calibrator is not None:
            if scene.calibration is None:
                scene.calibration = calibrator.init()
            if gone:
                scene.calibration = calibrator.forget(scene.calibration, list(gone))
        clock.lap("tracks")

        # Detector: the new observation of every agent, to its outstanding predictions.
        det = scene.detector
        row_of = rows_of(ids, det.owner)
        present = row_of >= 0
        observed = xy[np.maximum(row_of, 0)] if len(xy) else np.zeros((len(row_of), 2))
        scene.detector = self.detector.update(det, observed, obs.frame, present)
        clock.lap("detector")
        forgotten = tuple(sorted(gone))
        return Observation(
            update.slots, clock, counters, routes, route_p, route_s_m, forgotten, asked
        )

    def _routes(
        self,
        scene: SceneState,
        obs: ObsFrame,
        ids: IntArray,
        xy_m: FloatArray,
        counters: Counter[str],
    ) -> tuple[tuple[str | None, ...], FloatArray, FloatArray, _Asked | None]:
        """The route of each agent of the frame, its probability and the
        belief's arc length on it (module docstring, Observation); the belief
        sees every vehicle with no route given, and what it said of them."""
        n = len(obs.ids)
        paths = scene.paths
        given = [r if r is not None and r in paths else None for r in obs.routes]
        p = np.array([np.nan if r is None else 1.0 for r in given], dtype=np.float64)
        s_m = np.full(n, np.nan)
        vehicle = [t.is_vehicle for t in obs.agent_types]
        ask_rows = [i for i in range(n) if vehicle[i] and given[i] is None]
        counters["no_route_not_a_vehicle"] += n - sum(vehicle)
        if not ask_rows:
            return tuple(given), p, s_m, None
        if scene.belief is None:
            counters["no_route_no_map"] += len(ask_rows)
            return tuple(given), p, s_m, None
        # every agent asks, as on a stream with no route hints: no gathers
        ask = slice(None) if len(ask_rows) == n else np.array(ask_rows, dtype=np.int64)
        velocity = obs.velocity_mps[ask]
        speed_mps = np.hypot(velocity[:, 0], velocity[:, 1]).astype(np.float64)
        frame = scene.belief.update(
            obs.ids if len(ask_rows) == n else ids[ask].tolist(),
            xy_m[ask],
            obs.yaw_rad[ask].astype(np.float64),
            speed_mps,
            obs.frame,
        )
        for i, route in zip(ask_rows, frame.best_route_ids()):
            given[i] = route
        p[ask] = frame.best_probability
        s_m[ask] = frame.best_s_m
        counters["no_route_off_map"] += int((frame.candidates == 0).sum())
        asked = _Asked(np.array(ask_rows, dtype=np.int64), frame, speed_mps)
        return tuple(given), p, s_m, asked

    def predict(self, obs: ObsFrame, observation: Observation) -> FrameResult:
        """Predict every agent of the frame just observed (module docstring)."""
        scene = self.scenes[obs.scene]
        clock = observation.clock
        ids = np.asarray(obs.ids, dtype=np.int64)
        slots = observation.slots
        asked, index = observation.asked, scene.route_index
        modes = Modes.none(len(ids))
        if asked is not None and index is not None and self.config.route_modes > 1:
            modes = frame_modes(
                asked.frame, asked.rows, asked.speed_mps, index, self.config.route_modes, len(ids)
            )
        clock.lap("ways")
        e2e, full, modes = self._lstm(scene, obs, ids, slots, observation.route_s_m, modes)
        clock.lap("lstm")
        score, switches = self.policy.update(scene.switching, ids, full, obs.frame, scene.detector)
        started = tuple(scene.switching.started.tolist())
        observation.counters["agents_started_on_plan"] += len(started)
        clock.lap("policy")
        sources = scene.switching.sources(ids)
        # the Kalman prediction of the agents on it, and under the hybrid of the
        # agents on the planner (the fallback's blend): one call for both
        hybrid = self.policy.config.policy is Policy.HYBRID
        wanted = (Source.CV, Source.PLAN) if hybrid else (Source.CV,)
        kalman = np.fromiter((s in wanted for s in sources), bool, len(sources))
        cv = _Rows.empty(len(ids))
        self._kalman(scene, np.flatnonzero(kalman), slots, cv, observation.route_s_m)
        clock.lap("cv")
        plan_mean, plan_std, on_plan = self._latest_plans(
            scene, obs, ids, slots, sources, e2e, cv, observation.counters
        )
        waits = []
        for agent in ids[on_plan].tolist():
            since = scene.awaiting.pop(agent, None)
            if since is not None:
                waits.append(obs.frame - since)
        published = tuple(
            Source.PLAN if on_plan[i] else (Source.E2E if s is Source.PLAN else s)
            for i, s in enumerate(sources)
        )
        use_cv = np.array([s is Source.CV for s in published], dtype=bool)[:, None, None]
        use_plan = on_plan[:, None, None]
        # the blend is the hybrid's: plan only publishes the plan alone
        shares = scene.blend.shares() if hybrid else SHARES[0]
        has_e2e = np.isfinite(e2e.mean_xy_m[:, 0, 0])
        fallback = on_plan & has_e2e & hybrid  # blended rows (service.plan_blend)
        blended = np.flatnonzero(fallback)
        sources_of = (plan_mean, e2e.mean_xy_m, cv.mean_xy_m)  # SHARES' column order
        means = np.stack([m[blended] for m in sources_of], axis=1)  # (M, 3, F, 2)
        fallback_mean, fallback_std = plan_mean, plan_std
        if shares[PLAN] < 1.0 and len(blended):
            stds = np.stack([s[blended] for s in (plan_std, e2e.std_xy_m, cv.std_xy_m)], axis=1)
            fallback_mean, fallback_std = plan_mean.copy(), plan_std.copy()
            fallback_mean[blended], fallback_std[blended] = blend(shares, means, stds)
        mean = np.where(use_cv, cv.mean_xy_m, np.where(use_plan, fallback_mean, e2e.mean_xy_m))
        std = np.where(use_cv, cv.std_xy_m, np.where(use_plan, fallback_std, e2e.std_xy_m))
        e2e_std = e2e.std_xy_m
        clock.lap("plans")
        made = None
        tail = np.zeros(0)
        e2e_tail = plan_tail = np.zeros(FUTURE_FRAMES)
        if self.calibrator is not None and scene.calibration is not None and len(ids):
            made = partial(_to_calibrate, published, mean, std, ids, e2e, has_e2e)
            cal, state = self.calibrator, scene.calibration
            scale_of, tail_of = cal.shape_table(state)  # (sources, F)
            rows = np.fromiter((SOURCES.index(s) for s in published), np.int64, len(published))
            std = std * np.take(scale_of, rows, axis=0)[:, :, None]
            tail = np.take(tail_of, rows, axis=0)
            e2e_row, plan_row = SOURCES.index(Source.E2E), SOURCES.index(Source.PLAN)
            e2e_std = e2e_std * scale_of[e2e_row][None, :, None]
            modes = replace(modes, std_xy_m=modes.std_xy_m * scale_of[e2e_row][None, :, None])
            plan_std = plan_std * scale_of[plan_row][None, :, None]
            e2e_tail, plan_tail = tail_of[e2e_row], tail_of[plan_row]
            clock.lap("calibration")
        scene.to_learn = _ToLearn(
            obs.frame,
            ids,
            obs.xy_m.astype(np.float64),
            ids[blended],
            means,
            made,
        )
        return FrameResult(
            scene=obs.scene,
            frame=obs.frame,
            epoch=obs.epoch,
            t_send_ns=obs.t_send_ns,
            ids=obs.ids,
            sources=published,
            mean_xy_m=mean,
            std_xy_m=std,
            score=score,
            on_plan=on_plan,
            since_frame=scene.switching.since_frames(ids),
            e2e_mean_xy_m=e2e.mean_xy_m,
            e2e_std_xy_m=e2e_std,
            plan_mean_xy_m=plan_mean,
            plan_std_xy_m=plan_std,
            tracks=scene.tracks,
            slots=slots,
            switches=tuple(switches),
            stages_ms=clock.stages_ms,
            counters=observation.counters,
            plan_waits_frames=tuple(waits),
            routes=observation.routes,
            route_p=observation.route_p,
            forgotten=observation.forgotten,
            started_on_plan=started,
            tail=tail,
            e2e_tail=e2e_tail,
            plan_tail=plan_tail,
            plan_weight=float(shares[PLAN]),
            cv_weight=float(shares[CV]),
            modes=modes,
        )

    def _lstm(
        self,
        scene: SceneState,
        obs: ObsFrame,
        ids: IntArray,
        slots: IntArray,
        route_s_m: FloatArray,
        modes: Modes,
    ) -> tuple[_Rows, BoolArray, Modes]:
        """One batched LSTM pass over every agent with a full history and a path
        (full (N,)); its predictions join the detector's outstanding ones. An
        agent's arc length on its path is the route belief's (route_s_m (N,))
        where it has one, else its projection near last frame's. The same pass
        predicts the modes (service.modes) of those agents, along their ways' routes
        from the belief's arc length on them: the modes returned are theirs,
        with their means and stds."""
        tracks = scene.tracks
        paths = [scene.paths.get(r) if r is not None else None for r in tracks.routes]
        e2e = _Rows.empty(len(ids))
        full = tracks.history_valid[slots].all(axis=1) & np.array(
            [paths[k] is not None for k in slots], dtype=bool
        )
        targets = slots[full]
        kept = full[modes.rows]
        modes = modes.take(kept)
        if not len(targets):
            return e2e, full, modes
        # Last frame's arc length on the same route as a hint: the projection
        # then searches a window around it, not the whole path.
        hints = np.full(len(tracks), np.nan)
        s_now = np.full(len(tracks), np.nan)
        s_now[slots] = route_s_m
        unknown = np.isnan(route_s_m)
        for k, agent in zip(slots[unknown].tolist(), ids[unknown].tolist()):
            route = tracks.routes[k]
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
            s_now,
            slots[modes.rows],
            [scene.paths[r] for r in modes.routes],
            modes.s_m,
        )
        b = len(targets)
        for agent, k, s_m in zip(ids[full].tolist(), targets.tolist(), batch.path_s_m[:b]):
            scene.path_s_m[agent] = (str(tracks.routes[k]), float(s_m))
        pred = self.lstm.predict(batch)
        if len(modes.rows):
            modes = replace(modes, mean_xy_m=pred.mean_xy_m[b:], std_xy_m=pred.std_xy_m[b:])
            pred = Prediction(pred.mean_xy_m[:b], pred.std_xy_m[:b])
        e2e.mean_xy_m[full], e2e.std_xy_m[full] = pred.mean_xy_m, pred.std_xy_m
        scene.detector = self.detector.add(scene.detector, pred, obs.frame, ids[full])
        return e2e, full, modes

    def _kalman(
        self, scene: SceneState, rows: IntArray, slots: IntArray, cv: _Rows, route_s_m: FloatArray
    ) -> None:
        """The Kalman prediction of the frame's `rows` into `cv`, along their
        routes where they have one (`_along_routes`)."""
        if not len(rows):
            return
        state = scene.tracks.kalman.select(slots[rows])
        kalman = self.track_store.kalman.predict(state)
        cv.mean_xy_m[rows], cv.std_xy_m[rows] = kalman.mean_xy_m, kalman.std_xy_m
        self._along_routes(scene, rows, slots[rows], state, cv, route_s_m[rows])

    def _along_routes(
        self,
        scene: SceneState,
        rows: IntArray,
        slots: IntArray,
        state: KalmanState,
        cv: _Rows,
        route_s_m: FloatArray,
    ) -> None:
        """The Kalman prediction of the agents of `rows` that have a route, bent
        onto it: each step as far along the route as the filter's constant
        velocity goes (|v| t from the filtered position's Frenet projection),
        at the lateral offset the agent has now; the std stays the filter's.
        route_s_m (len(rows),) the belief's arc length where known (the search
        window's centre), else NaN."""
        bank = scene.bank
        if bank is None:
            return
        routes = scene.tracks.routes
        paths = [scene.paths.get(routes[k]) if routes[k] is not None else None for k in slots]
        on = np.array([p is not None for p in paths], dtype=bool)
        if not on.any():
            return
        which = bank.rows([p for p in paths if p is not None])
        cv.mean_xy_m[rows[on]] = along_paths_xy_m(
            bank,
            which,
            state.xy_m[on],
            state.speed_mps[on],
            cv.mean_xy_m.shape[1],
            route_s_m[on],
            ALONG_ROUTE_WINDOW_M,
        )

    def _latest_plans(
        self,
        scene: SceneState,
        obs: ObsFrame,
        ids: IntArray,
        slots: IntArray,
        sources: tuple[Source, ...],
        e2e: _Rows,
        cv: _Rows,
        counters: Counter[str],
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """The latest plans of the agents on the planner, advanced to now (NaN
        rows where none or too old: PipelineConfig), and which agents have one
        (N,). New and stale plans
        are left pending for a plan job (plan_job), made after this frame is
        published: no solve ever delays a frame, and an agent that has just
        switched is published from its e2e prediction until its plan is in."""
        latest = _Rows.empty(len(ids))
        on_plan = np.zeros(len(ids), dtype=bool)
        fresh, refresh = [], []
        since_frames = scene.switching.since_frames(ids)
        for i, source in enumerate(sources):
            if source is not Source.PLAN:
                continue
            agent = int(ids[i])
            plan = scene.plans.get(agent)
            since = since_frames[i]
            if plan is None or plan.made_frame < since:
                scene.awaiting[agent] = since
                fresh.append(i)
                continue
            age = obs.frame - plan.made_frame
            if age >= self.config.replan_every_frames:
                refresh.append((age, i))
            if age > self.config.max_plan_age_frames:
                counters["plans_too_old"] += 1
                continue
            latest.mean_xy_m[i], latest.std_xy_m[i] = plan.as_of(obs.frame)
            on_plan[i] = True
        refresh.sort(reverse=True)
        due = fresh + [i for _, i in refresh[: self.config.max_replans_per_frame]]
        scene.pending = None
        if due:
            xy_m = obs.xy_m.astype(np.float64)
            predicted = np.where(np.isnan(e2e.mean_xy_m), cv.mean_xy_m, e2e.mean_xy_m)
            scene.pending = PendingPlans(obs.frame, np.array(due), slots, ids, xy_m, predicted)
        on_plan_ids = scene.switching.on(Source.PLAN)
        for held in (scene.plans, scene.awaiting):
            for agent in [a for a in held if a not in on_plan_ids]:
                del held[agent]
        return latest.mean_xy_m, latest.std_xy_m, on_plan

    def plan_job(self, scene_name: str) -> PlanJob | None:
        """The plans the scene's last predicted frame left due (new switches,
        then the stalest) as one job; None when none are due or the scene has a
        job in flight. Make it after that frame is published and before the
        scene's next frame is observed; give its result to install_plans."""
        scene = self.scenes.get(scene_name)
        pending = scene.pending if scene is not None else None
        if scene is None or pending is None or scene.planning is not None:
            return None
        scene.pending = None
        tracks = scene.tracks
        slots = pending.slots
        planned = slots[pending.due]
        lengths, _ = boxes_or_default_m(
            [tracks.agent_types[k] for k in slots], tracks.length_m[slots], tracks.width_m[slots]
        )
        job = PlanJob(
            job_id=next(self._job_ids),
            scene=scene_name,
            scene_generation=scene.generation,
            frame=pending.frame,
            agent_ids=tuple(int(pending.ids[i]) for i in pending.due),
            # on the planner: a path
            paths=tuple(scene.paths[str(tracks.routes[k])] for k in planned),
            history_xy_m=tracks.history_xy_m[planned],
            history_valid=tracks.history_valid[planned],
            length_m=lengths[pending.due],
            scene_xy_m=np.concatenate([pending.xy_m[:, None], pending.predicted_xy_m], axis=1),
            scene_length_m=lengths,
            scene_rows=tuple(pending.due.tolist()),
        )
        scene.planning = job.job_id
        return job

    def install_plans(self, result: PlanResult) -> Counter[str]:
        """A job's plans into its scene (they are published from the scene's
        next frame on); a job of a scene dropped or restarted since is discarded."""
        counters: Counter[str] = Counter()
        job = result.job
        scene = self.scenes.get(job.scene)
        if scene is None or scene.generation != job.scene_generation:
            counters["plans_discarded"] += len(job.agent_ids)
            return counters
        if scene.planning == job.job_id:
            scene.planning = None
        plans = result.prediction
        for agent, mean, std in zip(job.agent_ids, plans.mean_xy_m, plans.std_xy_m):
            scene.plans[agent] = Plan(job.frame, mean, np.maximum(std, MIN_STD_M))
        counters["plans_solved"] += len(job.agent_ids)
        counters["plan_fallbacks"] += sum(s == PlanStatus.FALLBACK_IDM for s in plans.status)
        return counters

    def abandon(self, job: PlanJob) -> None:
        """A job that will not come back (its planner died): its agents are due again."""
        scene = self.scenes.get(job.scene)
        if scene is not None and scene.planning == job.job_id:
            scene.planning = None


@dataclass(frozen=True, eq=False)
class _Rows:
    """Per-agent Gaussian predictions (N, F, 2), NaN rows where none."""

    mean_xy_m: FloatArray
    std_xy_m: FloatArray

    @classmethod
    def empty(cls, n: int) -> _Rows:
        return cls(np.full((n, FUTURE_FRAMES, 2), np.nan), np.full((n, FUTURE_FRAMES, 2), np.nan))
