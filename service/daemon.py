"""The long-running prediction service on Zenoh.

Threads: Zenoh's callback thread only stamps the receive time and queues the
raw payload; one worker thread validates, predicts and publishes; a status
thread publishes the status every `status_period_s`. The planner solves in a
process of its own (service.planner_worker; `planner_process`): the worker
hands it the plans a frame left due after publishing the frame, and installs
the plans that come back as they arrive (woken by the planner's receiver
thread, between frames), so no frame waits for a solve or for its results.

Latest wins under overload: the worker takes everything queued; per scene,
every valid frame updates the tracks and detectors (Pipeline.observe) and only
the newest is predicted and published; the others are counted as skipped.

Bad input never stops the service: a message is rejected, counted by reason
(the wire's reasons plus unknown_scene, scene_mismatch, duplicate_frame,
out_of_order) and logged once per reason per `log_every_s` with the count.

A scene is served once its map is known: asked of the replay's queryable on
the scene's first frame (again at most once a second while unanswered) and
updated from the map publications. `scenes` (a key expression for the scene
chunk, e.g. `"junction-$*"`; Zenoh's `$*` matches part of a chunk) limits the
instance to some scenes: several instances split the scenes between them by
subscription, Zenoh routing.

Shutdown (`stop`, SIGINT, SIGTERM): the frame in hand is finished, queued ones
are counted (unprocessed_at_exit; maps: maps_unprocessed_at_exit), the Rerun
recording and the decision log are flushed and closed, and the liveliness
token is withdrawn.
"""

from __future__ import annotations

import gc
import os
import signal
import socket
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Final, TextIO

import msgpack
import numpy as np
import zenoh

from detectors.calibration import OnlineCalibrator
from detectors.online import Statistic
from predictors.planning.config import PlannerConfig
from predictors.planning.planner import PlanningPredictor
from replay.routes.prior import RoutePrior
from replay.routes.ways import ROUTE_MODES, check_route_modes
from replay.stream.wire import (
    ObsFrame,
    TruthFrame,
    WireError,
    check_name,
    decode_map,
    decode_obs,
    decode_truth,
    encode_pred,
    keys,
    scene_of,
    status_key,
)
from replay.types import Source
from service.decision_log import DecisionLog, frame_record
from service.models import ServiceModels
from service.pipeline import FrameResult, Pipeline, PipelineConfig
from service.planner_worker import ProcessPlanner
from service.policy import START_ON_PLAN_SHARE, SWITCH_BACK_FRAMES, Policy, SwitchingConfig
from service.stats import LATENCY_WINDOW, LatencyWindow
from service.streams import (
    MAX_FRAME_JUMP,
    MAX_SCENES,
    SCENE_IDLE_S,
    Refused,
    StreamBook,
    StreamConfig,
)

# The planner as the service runs it: stacks of up to 8 agents (a padded slot
# costs solver time), stacked from 2 agents on, a tolerance of 1e-4 (a tenth of
# a millimetre on metres) and at most 20 ms per solve. A stack that fails by
# then is solved agent by agent, an agent that fails alone by Clarabel, and
# one that fails that too falls back to its IDM roll-out (counted as
# plan_fallbacks). Unlike the offline planner's, a stack is not capped at 200
# iterations: retrying its 8 agents one by one (about 5 ms each) costs more
# than the 20 ms a stack may take.
SERVICE_PLANNER: Final = PlannerConfig(
    slots=8,
    stack_min_agents=2,
    eps=1e-4,
    max_iter=2000,
    stack_max_iter=2000,
    time_limit_s=0.02,
)
MAX_OBS_WAITING: Final = 4096  # observations not yet taken by the worker; more are dropped
MAX_MAPS_WAITING: Final = 16  # map publications not yet taken by the worker; more are dropped
# other instances' status (service._on_status): how many are remembered, for how
# long since their last status, and the largest status message read
MAX_OTHER_INSTANCES: Final = 64
OTHER_INSTANCE_TTL_S: Final = 5.0
MAX_STATUS_BYTES: Final = 1 << 20
HELD_FRAMES: Final = 20  # per scene waiting for its map (2 s at 10 Hz); older ones are dropped
PUBLISH_GRACE_S: Final = 0.002  # then what follows a publication (_let_the_prediction_leave)


def default_instance() -> str:
    return f"{socket.gethostname().split('.')[0]}-{os.getpid()}".replace("_", "-")


@dataclass(frozen=True)
class ServeConfig:
    """The daemon's settings (a JSON file with these keys, `--config`)."""

    prefix: str = "hp"
    instance: str = field(default_factory=default_instance)
    scenes: str = "*"
    detector: Statistic = Statistic.CUSUM
    policy: Policy = Policy.HYBRID
    switch_back_frames: int = SWITCH_BACK_FRAMES
    # the stream's e2e failure share above which new agents start on the planner
    # (service.policy; 1: never)
    start_on_plan_share: float = START_ON_PLAN_SHARE
    plan_agents: int = 0  # hold this many agents on the planner (latency experiments)
    torch_threads: int = 1  # the model's tensors are small; more threads contend with Zenoh's
    # the published stds rescaled online per source and horizon step (adaptive
    # conformal, detectors.calibration) from the models' calibration.json on;
    # False: the raw stds
    calibrate: bool = True
    # the planner in a process of its own (False: solved on the worker thread
    # after each publication, holding the frames that arrive meanwhile)
    planner_process: bool = True
    # predictions go out with congestion control DROP: a stalled subscriber must not
    # hold the service; True: BLOCK, every prediction is delivered (a recorder's choice)
    block_when_congested: bool = False
    status_period_s: float = 1.0
    map_query_timeout_s: float = 2.0
    log_every_s: float = 10.0
    # service.streams: scenes open at once, seconds without a frame before a
    # scene is closed, frames ahead a jump is held back until confirmed
    max_scenes: int = MAX_SCENES
    scene_idle_s: float = SCENE_IDLE_S
    max_frame_jump: int = MAX_FRAME_JUMP
    # the ways an agent's predictions are published for: its route's and up to
    # route_modes - 1 others as modes (service.pipeline; 1: none)
    route_modes: int = ROUTE_MODES
    # route frequencies per map (replay.routes.prior; in the JSON file a list of
    # prior files, relative to it): a scene's route belief starts from the one
    # counted for its map's routes, uniform where none is
    route_priors: tuple[RoutePrior, ...] = ()

    def __post_init__(self) -> None:
        check_name(self.instance, "instance")
        check_route_modes(self.route_modes)
        object.__setattr__(self, "route_priors", tuple(self.route_priors))
        for i, a in enumerate(self.route_priors):
            for b in self.route_priors[i + 1 :]:
                if a.lanelets == b.lanelets:
                    raise ValueError(
                        f"two route priors for the same routes: {a.describe()}, {b.describe()}"
                    )
        try:
            zenoh.KeyExpr(f"{self.prefix}/{self.scenes}/obs")
        except zenoh.ZError:
            raise ValueError(
                f"scenes {self.scenes!r} is not a key expression for scene names "
                "(e.g. '*', 'roundabout-$*'; '$*' matches part of a name)"
            ) from None
        for name, kind in (("detector", Statistic), ("policy", Policy)):
            try:
                object.__setattr__(self, name, kind(getattr(self, name)))
            except ValueError:
                known = [k.value for k in kind]
                raise ValueError(
                    f"{name} must be one of {known}, got {getattr(self, name)!r}"
                ) from None
        if self.switch_back_frames < 1 or self.status_period_s <= 0:
            raise ValueError("switch_back_frames must be >= 1 and status_period_s > 0")
        self.switching()  # checks the switching settings
        StreamConfig(self.max_scenes, self.scene_idle_s, self.max_frame_jump)  # checks them

    def switching(self) -> SwitchingConfig:
        """The switching policy's settings (service.policy)."""
        return SwitchingConfig(
            self.policy, self.switch_back_frames, self.plan_agents, self.start_on_plan_share
        )

    @classmethod
    def from_json(cls, doc: Any, source: str) -> ServeConfig:
        if not isinstance(doc, dict):
            raise ValueError(f"{source}: the service config must be a JSON object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise ValueError(f"{source}: unknown setting(s) {unknown}; known: {sorted(known)}")
        doc = dict(doc)
        if "route_priors" in doc:
            files = doc["route_priors"]
            if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
                raise ValueError(f"{source}: route_priors must be a list of route prior files")
            here = Path(source).parent
            doc["route_priors"] = tuple(RoutePrior.load(here / f) for f in files)
        try:
            return cls(**doc)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from exc


def freeze_startup_objects() -> None:
    """Move every object made so far (torch, ONNX Runtime, the models: about
    250,000) out of the garbage collector's reach (gc.freeze). A full
    collection over them took 264 ms on a 2-core Intel Xeon at 2.0 GHz, more
    than two frames, at moments of the collector's choosing; later
    collections scan only what is made while serving."""
    gc.collect()
    gc.freeze()


def service_pipeline(
    models: ServiceModels, config: ServeConfig, planner: PlannerConfig = SERVICE_PLANNER
) -> Pipeline:
    """The pipeline an instance runs: the models' LSTM, the service's planner
    (`planner`) with their cost, the configured detector, policy and calibration."""
    if config.detector.value not in models.detectors:
        raise ValueError(
            f"no fitted {config.detector.value!r} detector in the models "
            f"(have {sorted(models.detectors)})"
        )
    return Pipeline(
        models.lstm,
        PlanningPredictor(planner, models.planner.weights),
        models.detectors[config.detector.value],
        PipelineConfig(
            config.switching(), route_modes=config.route_modes, route_priors=config.route_priors
        ),
        OnlineCalibrator(models.calibration) if config.calibrate else None,
    )


def decision_log_header(models: ServiceModels, config: ServeConfig) -> dict[str, Any]:
    """The decision log's header (service.decision_log) for these models and settings."""
    return {
        "instance": config.instance,
        "policy": config.policy.value,
        "detector": config.detector.value,
        "threshold": models.detectors[config.detector.value].threshold,
        "calibrated": config.calibrate,
        "route_priors": [p.describe() for p in config.route_priors],
        "models": models.manifest,
    }


class Service:
    """One instance of the daemon on an open Zenoh session (module docstring)."""

    def __init__(
        self,
        session: zenoh.Session,
        models: ServiceModels,
        config: ServeConfig = ServeConfig(),
        rerun: Any = None,
        decision_log_path: Path | None = None,
        log: TextIO | None = sys.stderr,
    ) -> None:
        self.session, self.models, self.config, self.rerun = session, models, config, rerun
        self.log = log
        self.pipeline = service_pipeline(models, config)
        self.decisions = (
            None
            if decision_log_path is None
            else DecisionLog(decision_log_path, decision_log_header(models, config))
        )
        if self.decisions is not None and self.decisions.kept_path is not None:
            self._say(
                f"kept the decision log of a run that did not close as {self.decisions.kept_path}"
            )
        self.counters: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.sink_errors: Counter[str] = Counter()  # by sink: "rerun", "decision_log"
        self.latency = LatencyWindow()
        self.detector_steps: deque[int] = deque(maxlen=LATENCY_WINDOW)
        self.sources_now: dict[str, Counter[str]] = {}
        # per scene, the fallback blend's plan and Kalman shares (service.plan_blend)
        self.shares_now: dict[str, tuple[float, float]] = {}
        self._pending: list[tuple[str, bytes, int]] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._done = threading.Event()
        self.streams = StreamBook(
            StreamConfig(config.max_scenes, config.scene_idle_s, config.max_frame_jump)
        )
        self._maps_in: list[bytes] = []  # map payloads (publications, replies) for the worker
        self._plans_in = False  # the planner process has sent plans since the worker took them
        self._map_queries: dict[str, tuple[Any, float]] = {}  # scene -> (replies, deadline)
        self._map_asked: dict[str, float] = {}
        # frames of a scene whose map is on its way, held (at most HELD_FRAMES)
        self._held: dict[str, list[tuple[ObsFrame, int]]] = {}
        self._released: list[tuple[ObsFrame, int]] = []
        self._last_idle_check_s = time.monotonic()
        self._truth: dict[tuple[str, int], TruthFrame] = {}
        self._logged: dict[str, float] = {}
        # other instances on the same prefix: instance -> (its scenes, when heard)
        self._others: dict[str, tuple[frozenset[str], float]] = {}
        self._said_shared: set[tuple[str, str]] = set()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._last_pred: Any = None
        self.planner: ProcessPlanner | None = None
        self._last_pub_ns = 0
        self.started_s = time.monotonic()

    # ---- lifecycle --------------------------------------------------------------

    def start(self) -> Service:
        if self.config.torch_threads > 0:
            import torch

            torch.set_num_threads(self.config.torch_threads)
        if self.config.planner_process:
            self.planner = ProcessPlanner(
                SERVICE_PLANNER, self.models.planner.weights, on_result=self._on_plans
            )
        self.pipeline.warm_up(planner=self.planner is None)
        if self.planner is not None:
            self.planner.warm_up()  # it warms up in parallel with the LSTM
        freeze_startup_objects()
        p, s = self.config.prefix, self.config.scenes
        self._handles = [
            self.session.declare_subscriber(f"{p}/{s}/obs", self._on_obs),
            self.session.declare_subscriber(f"{p}/{s}/truth", self._on_truth),
            self.session.declare_subscriber(f"{p}/{s}/map", self._on_map),
            self.session.declare_subscriber(f"{p}/status/*", self._on_status),
        ]
        self._status_pub = self.session.declare_publisher(status_key(p, self.config.instance))
        self._token = self.session.liveliness().declare_token(status_key(p, self.config.instance))
        for target in (self._work, self._report):
            thread = threading.Thread(target=target, name=f"hp-{target.__name__}", daemon=True)
            thread.start()
            self._threads.append(thread)
        self._say(f"serving {p}/{s}/obs as {self.config.instance} ({self.config.policy.value})")
        return self

    def stop(self) -> dict[str, Any]:
        """Finish the frame in hand, flush and close everything; the final status."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for thread in self._threads:
            thread.join()
        for handle in self._handles:
            handle.undeclare()
        self._handles = []
        status = self.status()
        try:
            self._status_pub.put(msgpack.packb(status))
        except zenoh.ZError:
            pass
        self._token.undeclare()
        self._status_pub.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        if self.planner is not None:
            self.planner.close()
        if self.rerun is not None:
            self.rerun.close()
            if self.rerun.failure is not None:
                self._sink_failed("rerun", self.rerun.failure)
        if self.decisions is not None:
            end = dict(self.counters) | {"rejected": dict(self.rejected)}
            self._sink("decision_log", self.decisions.close, end)
        status["sink_errors"] = dict(self.sink_errors)
        self._done.set()
        return status

    # ---- sinks: a failing file never stops the predictions -----------------------

    def _sink(self, name: str, write: Any, *args: Any) -> None:
        """Run one write to a sink; an OSError (full or read-only disk...) is
        counted, said once, and that sink is given up: its file stays under its
        temporary name (.part), never renamed as if complete."""
        try:
            write(*args)
        except OSError as exc:
            self._sink_failed(name, str(exc))

    def _sink_failed(self, name: str, why: str) -> None:
        self.sink_errors[name] += 1
        if self.sink_errors[name] > 1:
            return
        if name == "decision_log" and self.decisions is not None:
            kept = self.decisions.abandon()
            self.decisions = None
            self._say(f"decision log: cannot write ({why}); stopped, kept {kept} as it is")
        elif name == "rerun" and self.rerun is not None:
            self._say(f"Rerun recording: {why}")

    def run_until_signal(
        self, wake: threading.Event | None = None, restore: dict[int, Any] | None = None
    ) -> dict[str, Any]:
        """Serve until SIGINT or SIGTERM (main thread only) or `wake` is set (a
        signal that came while starting up), then restore the signals'
        handlers (`restore`, else those before) and stop."""
        wake = wake or threading.Event()
        previous = {
            sig: signal.signal(sig, lambda *_: wake.set())
            for sig in (signal.SIGINT, signal.SIGTERM)
        }
        try:
            while not wake.wait(0.5):
                pass
        finally:
            for sig, handler in (restore or previous).items():
                signal.signal(sig, handler)
        return self.stop()

    # ---- Zenoh callbacks (Zenoh's threads: stamp, queue, return) -----------------

    def _on_obs(self, sample: zenoh.Sample) -> None:
        t_recv = time.time_ns()
        item = (str(sample.key_expr), sample.payload.to_bytes(), t_recv)
        with self._cond:
            if len(self._pending) >= MAX_OBS_WAITING:  # a flood faster than the worker
                self.counters["frames_dropped_overload"] += 1
                return
            self._pending.append(item)
            self._cond.notify()

    def _on_truth(self, sample: zenoh.Sample) -> None:
        try:
            truth = decode_truth(sample.payload.to_bytes())
        except WireError as exc:
            self._reject(f"truth_{exc.reason}", exc.detail)
            return
        with self._cond:
            self._truth[(truth.scene, truth.frame)] = truth
            while len(self._truth) > 64:
                self._truth.pop(next(iter(self._truth)))

    def _on_status(self, sample: zenoh.Sample) -> None:
        """Another instance's status: which scenes it serves (a scene two
        instances serve gets two predictions of each frame: `_say_shared`).
        Anything unreadable is ignored: it changes no decision."""
        payload = sample.payload.to_bytes()
        if len(payload) > MAX_STATUS_BYTES:
            return
        try:
            doc = msgpack.unpackb(payload)
        except Exception:  # noqa: BLE001 (any malformed bytes)
            return
        if not isinstance(doc, dict):
            return
        instance, scenes = doc.get("instance"), doc.get("scenes")
        if not isinstance(instance, str) or instance == self.config.instance:
            return
        if not isinstance(scenes, list) or not all(isinstance(x, str) for x in scenes):
            return
        with self._cond:
            self._others.pop(instance, None)
            self._others[instance] = (frozenset(scenes), time.monotonic())
            while len(self._others) > MAX_OTHER_INSTANCES:
                self._others.pop(next(iter(self._others)))

    def scenes_also_served(self) -> dict[str, list[str]]:
        """My scenes that another instance heard from in the last
        OTHER_INSTANCE_TTL_S also serves: scene -> those instances."""
        now = time.monotonic()
        with self._cond:
            others = [
                (i, sc) for i, (sc, t) in self._others.items() if now - t <= OTHER_INSTANCE_TTL_S
            ]
        mine = set(list(self.pipeline.scenes))  # one C-level copy: the worker adds scenes
        shared: dict[str, list[str]] = {}
        for instance, scenes in others:
            for scene in sorted(mine & scenes):
                shared.setdefault(scene, []).append(instance)
        return {scene: sorted(names) for scene, names in sorted(shared.items())}

    def _say_shared(self, shared: dict[str, list[str]]) -> None:
        for scene, instances in shared.items():
            for instance in instances:
                if (scene, instance) not in self._said_shared:
                    self._said_shared.add((scene, instance))
                    self._say(
                        f"scene {scene} is also served by instance {instance}: its "
                        "subscribers get two predictions of each frame (give each instance "
                        "its own --scenes)"
                    )

    def _on_map(self, sample: zenoh.Sample) -> None:
        with self._cond:
            if len(self._maps_in) >= MAX_MAPS_WAITING:  # a flood: bounded memory
                self.counters["maps_dropped"] += 1
                return
            self._maps_in.append(sample.payload.to_bytes())
            self._cond.notify()

    def _on_plans(self) -> None:
        """The planner's receiver thread has queued plans: the worker installs
        them now, between frames, not at the start of the next one."""
        with self._cond:
            self._plans_in = True
            self._cond.notify()

    # ---- maps (the worker's) ------------------------------------------------------

    def _take_maps(self) -> None:
        """Decode the maps that arrived and offer them to their streams
        (service.streams: only a streamed scene's, only with its epoch)."""
        with self._cond:
            payloads, self._maps_in = self._maps_in, []
        for payload in payloads:
            try:
                frame = decode_map(payload)
            except WireError as exc:
                self._reject(f"map_{exc.reason}", exc.detail)
                continue
            try:
                new = self.streams.offer_map(frame.scene, frame.epoch, frame.road_map)
            except Refused as refused:
                if refused.reason == "maps_unsolicited":  # published before its stream
                    self.counters["maps_unsolicited"] += 1
                else:
                    self._reject(refused.reason, refused.detail)
                continue
            if not new:
                self.counters["maps_repeated"] += 1
                continue
            self._map_queries.pop(frame.scene, None)
            self._released += self._held.pop(frame.scene, [])
            self.pipeline.set_map(frame.scene, frame.road_map)
            if self.rerun is not None:
                self._sink("rerun", self.rerun.log_map, frame.scene, frame.road_map)
            routes = len(frame.road_map.routes)
            self._say(f"map of {frame.scene}: {routes} routes{self._prior_note(frame.scene)}")

    def _prior_note(self, scene: str) -> str:
        """What the scene's route belief starts from, where priors were given."""
        if not self.config.route_priors:
            return ""
        prior = self.pipeline.scenes[scene].route_prior
        if prior is not None:
            return f"; its route belief starts from the {prior.describe()}"
        return "; no route prior given was counted for its routes: its route belief starts uniform"

    def _ask_map(self, scene: str) -> None:
        """Query the scene's map without waiting: the replies are polled by
        `_poll_map_queries` between frames, so a publisher that never answers
        holds up no frame of any scene. At most one query per scene a second."""
        now = time.monotonic()
        if scene in self._map_queries or now - self._map_asked.get(scene, -1e9) < 1.0:
            return
        self._map_asked[scene] = now
        timeout_s = self.config.map_query_timeout_s
        try:
            replies = self.session.get(keys(self.config.prefix, scene).map, timeout=timeout_s)
        except zenoh.ZError as exc:
            self._say_rate_limited("map_query", f"map query for {scene} failed: {exc}")
            return
        self._map_queries[scene] = (replies, now + timeout_s + 0.5)

    def _poll_map_queries(self) -> None:
        now = time.monotonic()
        for scene, (replies, deadline) in list(self._map_queries.items()):
            try:
                while (reply := replies.try_recv()) is not None:
                    if reply.ok is not None:
                        with self._cond:
                            self._maps_in.append(reply.ok.payload.to_bytes())
            except zenoh.ZError:  # every reply is in: the query is over
                deadline = now
            if now >= deadline:
                del self._map_queries[scene]
        self._take_maps()
        for scene in [s for s in self._held if s not in self._map_queries]:
            for obs, _ in self._held.pop(scene):  # nobody answered with its map
                self._reject("unknown_scene", f"{scene}: no map for frame {obs.frame}")

    def _close_idle(self) -> None:
        now = time.monotonic()
        if now - self._last_idle_check_s < 1.0:
            return
        self._last_idle_check_s = now
        for scene in self.streams.close_idle(now):
            self.pipeline.drop(scene)
            self._map_queries.pop(scene, None)
            self._map_asked.pop(scene, None)
            self.sources_now.pop(scene, None)
            self.shares_now.pop(scene, None)
            pub = self._publishers.pop(scene, None)
            if pub is not None:
                pub.undeclare()
            with self._cond:
                for key in [k for k in self._truth if k[0] == scene]:
                    del self._truth[key]
            self.counters["scenes_closed_idle"] += 1

    # ---- the worker -------------------------------------------------------------

    def _work(self) -> None:
        while True:
            with self._cond:
                while not (self._pending or self._maps_in or self._plans_in or self._stop.is_set()):
                    self._cond.wait(0.05 if self._map_queries else 0.2)
                    if self._map_queries:
                        break
                    if self.decisions is not None:
                        self._sink("decision_log", self.decisions.flush_if_due)
                if self._stop.is_set():
                    held = sum(len(frames) for frames in self._held.values())
                    self.counters["unprocessed_at_exit"] += len(self._pending) + held
                    self.counters["maps_unprocessed_at_exit"] += len(self._maps_in)
                    self._pending, self._held = [], {}
                    return
                batch, self._pending = self._pending, []
                self._plans_in = False
            t_taken = time.time_ns()
            self._guarded(self._poll_map_queries)
            self._guarded(self._close_idle)
            self._guarded(self._handle, batch, t_taken)

    def _guarded(self, step: Any, *args: Any) -> None:
        """Run one step of the worker; a bug must not kill the daemon: count, say, go on."""
        try:
            step(*args)
        except Exception as exc:
            self.counters["internal_errors"] += 1
            self._say_rate_limited("internal_errors", f"internal error: {exc!r}")

    def _handle(self, batch: list[tuple[str, bytes, int]], t_taken: int) -> None:
        """The frames received (key, payload, receive time) and taken by the
        worker at `t_taken`: plans in, frames decoded and checked, the newest of
        each scene predicted and published."""
        self._take_plans()
        by_scene: dict[str, list[tuple[ObsFrame, int]]] = {}
        released, self._released = self._released, []
        for obs, t_recv in released:
            by_scene.setdefault(obs.scene, []).append((obs, t_recv))
        for key, payload, t_recv in batch:
            self.counters["frames_in"] += 1
            valid = self._validate(key, payload, t_recv)
            if valid is not None:
                by_scene.setdefault(valid.scene, []).append((valid, t_recv))
        for frames in by_scene.values():
            for obs, _ in frames[:-1]:
                self.pipeline.observe(obs)
                self.counters["frames_skipped"] += 1
            obs, t_recv = frames[-1]
            t_start = time.time_ns()
            result = self.pipeline.predict(obs, self.pipeline.observe(obs))
            self._publish(obs, result, t_recv, t_taken, t_start)
            self._let_the_prediction_leave()
            # the worker's time after the publication, by step: a frame arriving meanwhile queues
            clock = [time.perf_counter()]
            for step in (self._plan, self.pipeline.learn):
                step(obs.scene)
                clock.append(time.perf_counter())
            self._record(obs, result, self._last_pred, self._last_pub_ns)
            clock.append(time.perf_counter())
            ms = np.diff(clock) * 1e3
            self.latency.add(
                {
                    "after_publish": float(ms.sum()),
                    "after_publish_plan_job": float(ms[0]),
                    "after_publish_learn": float(ms[1]),
                    "after_publish_record": float(ms[2]),
                }
            )

    def _plan(self, scene: str) -> None:
        """The plans the frame just published left due: to the planner process,
        or (planner_process off) solved here."""
        if self.planner is not None:
            job = self.pipeline.plan_job(scene)
            if job is not None:
                self.planner.submit(job)
            return
        started = time.perf_counter()
        self.counters.update(self.pipeline.plan_now(scene))
        self.latency.add({"planner_after_publish": (time.perf_counter() - started) * 1e3})

    def _take_plans(self) -> None:
        """Install the plans the planner process has sent since the worker last took them."""
        if self.planner is None:
            return
        done, lost = self.planner.take()
        for result in done:
            self.counters.update(self.pipeline.install_plans(result))
            self.latency.add({"planner": result.solve_ms})
        for job in lost:
            self.pipeline.abandon(job)
        if lost or self.planner.restarts > self.counters["planner_restarts"]:
            self.counters["plan_jobs_lost"] += len(lost)
            self.counters["planner_restarts"] = self.planner.restarts
            self._say_rate_limited("planner_restarts", "the planner process died: started again")

    def _let_the_prediction_leave(self) -> None:
        """Wait up to PUBLISH_GRACE_S (less when an observation arrives) before
        the work that follows a publication (the plan job, the calibrator, the
        logs): started at once, it takes the core that Zenoh's transmit thread
        needs to send the prediction just published. On two cores, an inline
        solve delayed it by 3.9 ms at p90 against 1.1 ms with the grace; with
        the planner process, the prediction's encode and transit took p50 3.4 -
        4.5 ms without the grace against 1.4 - 2.7 ms with it (AMD EPYC, latency
        benchmark, alternating runs)."""
        until = time.monotonic() + PUBLISH_GRACE_S
        with self._cond:  # plans arriving meanwhile wait for the worker's next turn
            while not self._pending and not self._stop.is_set():
                left_s = until - time.monotonic()
                if left_s <= 0 or not self._cond.wait(left_s):
                    return

    def _validate(self, key: str, payload: bytes, t_recv: int) -> ObsFrame | None:
        scene = scene_of(self.config.prefix, key)
        try:
            obs = decode_obs(payload)
        except WireError as exc:
            self._reject(exc.reason, f"{key}: {exc.detail}")
            return None
        if obs.scene != scene:
            self._reject("scene_mismatch", f"{key}: message names scene {obs.scene!r}")
            return None
        known = obs.scene in self.streams.scenes
        try:
            admission = self.streams.admit(obs.scene, obs.epoch, obs.frame, time.monotonic())
        except Refused as refused:
            self._reject(refused.reason, f"{key}: {refused.detail}")
            return None
        if admission.restarted:
            self.pipeline.restart(obs.scene)
            if known:
                self.counters["streams_restarted"] += 1
                self._say(f"{obs.scene}: a new stream (epoch {obs.epoch}) from frame {obs.frame}")
        if self.streams.wants_map(obs.scene) is not None:
            self._ask_map(obs.scene)
        if not self.streams.scenes[obs.scene].has_map:
            if obs.scene not in self._map_queries:
                self._reject("unknown_scene", f"{key}: no map for scene {obs.scene!r}")
                return None
            held = self._held.setdefault(obs.scene, [])
            held.append((obs, t_recv))
            if len(held) > HELD_FRAMES:
                old, _ = held.pop(0)
                self._reject("map_pending", f"{key}: frame {old.frame} waited too long for its map")
            return None
        return obs

    def _publish(
        self, obs: ObsFrame, result: FrameResult, t_recv: int, t_taken: int, t_start: int
    ) -> None:
        """Stages: queue (receipt to the worker taking the frame), intake (plans
        installed, map queries, decoding and checks), the pipeline's, service
        (receipt to publication)."""
        pub = self._publishers.get(obs.scene)
        if pub is None:
            pub = self.session.declare_publisher(
                keys(self.config.prefix, obs.scene).pred,
                congestion_control=(
                    zenoh.CongestionControl.BLOCK
                    if self.config.block_when_congested
                    else zenoh.CongestionControl.DROP
                ),
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[obs.scene] = pub
        stages = {
            "queue": max(t_taken - t_recv, 0) / 1e6,
            "intake": max(t_start - t_taken, 0) / 1e6,
            **result.stages_ms,
        }
        t_pub = time.time_ns()
        stages["service"] = (t_pub - t_recv) / 1e6
        pred = result.pred_frame(t_recv, t_pub, stages)
        pub.put(encode_pred(pred))
        self.counters["frames_predicted"] += 1
        self.counters.update(result.counters)
        for wait in result.plan_waits_frames:
            self.latency.add({"plan_wait_frames": float(wait)})
        self.latency.add(stages | {"send_to_publish": max(t_pub - obs.t_send_ns, 0) / 1e6})
        for sw in result.switches:
            self.counters["switches_to_" + sw.to_source.value] += 1
            if sw.to_source is Source.PLAN:
                self.detector_steps.append(sw.detector_steps)
        self.sources_now[obs.scene] = Counter(s.value for s in result.sources)
        self.shares_now[obs.scene] = (result.plan_weight, result.cv_weight)
        self._last_pred, self._last_pub_ns = pred, t_pub

    def _record(self, obs: ObsFrame, result: FrameResult, pred: Any, t_pub: int) -> None:
        events = tuple(
            f"agent {s.agent_id} -> {s.to_source.value} (score {s.score:.2f}"
            + (
                f", {s.detector_steps} obs after the prediction)"
                if s.to_source is Source.PLAN
                else ")"
            )
            for s in result.switches
        ) + tuple(
            f"agent {a} starts on plan (the scene's e2e failure share is high)"
            for a in result.started_on_plan
        )
        if self.rerun is not None:
            self._log_rerun(obs, result, events)
        if self.decisions is not None:
            self._sink("decision_log", self.decisions.frame, frame_record(obs, result, pred, t_pub))

    def _log_rerun(self, obs: ObsFrame, result: FrameResult, events: tuple[str, ...]) -> None:
        from service.rerun_log import FrameLog

        tracks, rows, modes = result.tracks, result.slots, result.modes
        history = np.where(tracks.history_valid[rows][..., None], tracks.history_xy_m[rows], np.nan)
        truth = self._truth.get((obs.scene, obs.frame))
        truth_xy = None
        if truth is not None:
            where = {a: i for i, a in enumerate(truth.ids)}
            truth_xy = np.full((len(obs), truth.future_xy_m.shape[1], 2), np.nan)
            for i, agent in enumerate(obs.ids):
                j = where.get(agent)
                if j is not None:
                    truth_xy[i] = np.where(
                        truth.future_valid[j][:, None], truth.future_xy_m[j], np.nan
                    )
        self._sink(
            "rerun",
            self.rerun.log_frame,
            FrameLog(
                scene=obs.scene,
                frame=obs.frame,
                time_s=obs.t_data_ms / 1000.0,
                agent_ids=np.asarray(obs.ids, dtype=np.int64),
                agent_types=tuple(t.value for t in obs.agent_types),
                xy_m=obs.xy_m.astype(np.float64),
                yaw_rad=obs.yaw_rad.astype(np.float64),
                length_m=obs.length_m.astype(np.float64),
                width_m=obs.width_m.astype(np.float64),
                history_xy_m=history,
                source=tuple(s.value for s in result.sources),
                e2e_mean_xy_m=result.e2e_mean_xy_m,
                e2e_std_xy_m=result.e2e_std_xy_m,
                plan_mean_xy_m=result.plan_mean_xy_m,
                plan_std_xy_m=result.plan_std_xy_m,
                score=result.score,
                switch_events=events,
                stages_ms=dict(result.stages_ms),
                truth_xy_m=truth_xy,
                plan_weight=result.plan_weight,
                cv_weight=result.cv_weight,
                e2e_tail=result.e2e_tail,
                plan_tail=result.plan_tail,
                mode_rows=None if modes is None else modes.rows,
                mode_routes=() if modes is None else modes.routes,
                mode_p=None if modes is None else modes.p,
                mode_mean_xy_m=None if modes is None else modes.mean_xy_m,
            ),
        )

    # ---- status and logging ---------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The service's status. The status thread builds it while the worker
        changes what it reads: every container is copied in one C-level call
        (list(), dict()) before it is iterated."""
        by_source: Counter[str] = Counter()
        for counts in list(self.sources_now.values()):
            by_source.update(counts)
        steps = np.array(list(self.detector_steps), dtype=float)
        scenes = list(self.pipeline.scenes.values())
        shares_now = dict(self.shares_now)
        return {
            "v": 1,
            "kind": "status",
            "instance": self.config.instance,
            "t_ns": time.time_ns(),
            "uptime_s": round(time.monotonic() - self.started_s, 3),
            "frames_in": self.counters["frames_in"],
            "frames_predicted": self.counters["frames_predicted"],
            "frames_skipped": self.counters["frames_skipped"],
            "rejected": dict(self.rejected),
            "counters": dict(self.counters),
            "scenes": sorted(s.scene for s in scenes),
            "agents_tracked": sum(len(s.tracks) for s in scenes),
            "agents_by_source": dict(by_source),
            "plan_weight": {scene: plan for scene, (plan, _) in shares_now.items()},
            "cv_weight": {scene: cv for scene, (_, cv) in shares_now.items()},
            "e2e_failure_share": {s.scene: round(s.switching.trials.share, 4) for s in scenes},
            "scenes_tipped": sorted(s.scene for s in scenes if s.switching.trials.tipped),
            "switches": self.counters["switches_to_plan"],
            "switches_back": self.counters["switches_to_e2e"],
            "detector_steps": {
                "p50": float(np.median(steps)) if steps.size else None,
                "mean": float(steps.mean()) if steps.size else None,
                "n": int(steps.size),
            },
            "latency_ms": self.latency.summary(),
            "frames_missing": self.streams.frames_missing,
            "scenes_open": len(self.streams.scenes),
            "sink_errors": dict(self.sink_errors),
            "scenes_also_served": self.scenes_also_served(),
        }

    def _report(self) -> None:
        while not self._stop.wait(self.config.status_period_s):
            try:
                status = self.status()
                self._status_pub.put(msgpack.packb(status))
                self._say_shared(status["scenes_also_served"])
            except zenoh.ZError as exc:
                self._say_rate_limited("status", f"status not published: {exc}")
            except Exception as exc:  # a bug here must not end the status for good
                self._say_rate_limited("status", f"status not built: {exc!r}")

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self._say_rate_limited(reason, f"rejected ({reason}): {detail}")

    def _say_rate_limited(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._logged.get(kind, -1e9) >= self.config.log_every_s:
            self._logged[kind] = now
            total = self.rejected.get(kind, 0) or self.counters.get(kind, 0)
            self._say(f"{text} [{total} so far]")

    def _say(self, text: str) -> None:
        if self.log is not None:
            print(f"serve: {text}", file=self.log, flush=True)
