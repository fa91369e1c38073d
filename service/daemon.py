"""The long-running prediction service on Zenoh.

Threads: Zenoh's callback thread only stamps the receive time and queues the
raw payload; one worker thread validates, predicts and publishes; a status
thread publishes the status every `status_period_s`.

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
are counted (unprocessed_at_exit), the Rerun recording and the decision log are
flushed and closed, and the liveliness token is withdrawn.
"""

from __future__ import annotations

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

from detectors.online import Statistic
from predictors.planning.config import PlannerConfig
from predictors.planning.planner import PlanningPredictor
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
from service.policy import Policy, SwitchingConfig
from service.stats import LATENCY_WINDOW, LatencyWindow

# The planner as the service runs it: stacks of up to 8 agents (a padded slot
# costs solver time), stacked from 2 agents on, a tolerance of 1e-4 (a tenth of
# a millimetre on metres) and at most 20 ms per solve, after which the agent
# falls back to its IDM roll-out (counted as plan_fallbacks).
SERVICE_PLANNER: Final = PlannerConfig(
    slots=8, stack_min_agents=2, eps=1e-4, max_iter=2000, time_limit_s=0.02
)
PUBLISH_GRACE_S: Final = 0.002  # between a publication and the planner (_let_the_prediction_leave)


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
    switch_back_frames: int = 10
    plan_agents: int = 0  # hold this many agents on the planner (latency experiments)
    torch_threads: int = 1  # the model's tensors are small; more threads contend with Zenoh's
    # predictions go out with congestion control DROP: a stalled subscriber must not
    # hold the service; True: BLOCK, every prediction is delivered (a recorder's choice)
    block_when_congested: bool = False
    status_period_s: float = 1.0
    map_query_timeout_s: float = 2.0
    log_every_s: float = 10.0

    def __post_init__(self) -> None:
        check_name(self.instance, "instance")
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

    @classmethod
    def from_json(cls, doc: Any, source: str) -> ServeConfig:
        if not isinstance(doc, dict):
            raise ValueError(f"{source}: the service config must be a JSON object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise ValueError(f"{source}: unknown setting(s) {unknown}; known: {sorted(known)}")
        try:
            return cls(**doc)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from exc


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
        if config.detector.value not in models.detectors:
            raise ValueError(
                f"no fitted {config.detector.value!r} detector in the models "
                f"(have {sorted(models.detectors)})"
            )
        self.session, self.models, self.config, self.rerun = session, models, config, rerun
        self.log = log
        detector = models.detectors[config.detector.value]
        self.pipeline = Pipeline(
            models.lstm,
            PlanningPredictor(SERVICE_PLANNER, models.planner.weights),
            detector,
            PipelineConfig(
                SwitchingConfig(config.policy, config.switch_back_frames, config.plan_agents)
            ),
        )
        self.decisions = (
            None
            if decision_log_path is None
            else DecisionLog(
                decision_log_path,
                {
                    "instance": config.instance,
                    "policy": config.policy.value,
                    "detector": config.detector.value,
                    "threshold": detector.threshold,
                    "models": models.manifest,
                },
            )
        )
        if self.decisions is not None and self.decisions.kept_path is not None:
            self._say(
                f"kept the decision log of a run that did not close as {self.decisions.kept_path}"
            )
        self.counters: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.latency = LatencyWindow()
        self.detector_steps: deque[int] = deque(maxlen=LATENCY_WINDOW)
        self.sources_now: dict[str, Counter[str]] = {}
        self._pending: list[tuple[str, bytes, int]] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._last_accepted: dict[str, int] = {}
        self._map_asked: dict[str, float] = {}
        self._truth: dict[tuple[str, int], TruthFrame] = {}
        self._logged: dict[str, float] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._last_pred: Any = None
        self._last_pub_ns = 0
        self.started_s = time.monotonic()

    # ---- lifecycle --------------------------------------------------------------

    def start(self) -> Service:
        if self.config.torch_threads > 0:
            import torch

            torch.set_num_threads(self.config.torch_threads)
        self.pipeline.warm_up()
        p, s = self.config.prefix, self.config.scenes
        self._handles = [
            self.session.declare_subscriber(f"{p}/{s}/obs", self._on_obs),
            self.session.declare_subscriber(f"{p}/{s}/truth", self._on_truth),
            self.session.declare_subscriber(f"{p}/{s}/map", self._on_map),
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
        if self.rerun is not None:
            self.rerun.close()
        if self.decisions is not None:
            self.decisions.close(dict(self.counters) | {"rejected": dict(self.rejected)})
        self._done.set()
        return status

    def run_until_signal(self) -> dict[str, Any]:
        """Serve until SIGINT or SIGTERM (main thread only), then stop."""
        wake = threading.Event()
        previous = {
            sig: signal.signal(sig, lambda *_: wake.set())
            for sig in (signal.SIGINT, signal.SIGTERM)
        }
        try:
            while not wake.wait(0.5):
                pass
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return self.stop()

    # ---- Zenoh callbacks (Zenoh's threads: stamp, queue, return) -----------------

    def _on_obs(self, sample: zenoh.Sample) -> None:
        t_recv = time.time_ns()
        item = (str(sample.key_expr), sample.payload.to_bytes(), t_recv)
        with self._cond:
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

    def _on_map(self, sample: zenoh.Sample) -> None:
        self._accept_map(sample.payload.to_bytes())

    def _accept_map(self, payload: bytes) -> bool:
        try:
            frame = decode_map(payload)
        except WireError as exc:
            self._reject(f"map_{exc.reason}", exc.detail)
            return False
        with self._cond:
            self.pipeline.set_map(frame.scene, frame.road_map)
        if self.rerun is not None:
            self.rerun.log_map(frame.scene, frame.road_map)
        self._say(f"map of {frame.scene}: {len(frame.road_map.routes)} routes")
        return True

    # ---- the worker -------------------------------------------------------------

    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._stop.is_set():
                    self._cond.wait(0.2)
                    if self.decisions is not None:
                        self.decisions.flush_if_due()
                if self._stop.is_set():
                    self.counters["unprocessed_at_exit"] += len(self._pending)
                    self._pending = []
                    return
                batch, self._pending = self._pending, []
            try:
                self._handle(batch)
            except Exception as exc:  # a bug must not kill the daemon: count, say, go on
                self.counters["internal_errors"] += 1
                self._say_rate_limited("internal_error", f"internal error: {exc!r}")

    def _handle(self, batch: list[tuple[str, bytes, int]]) -> None:
        by_scene: dict[str, list[tuple[ObsFrame, int]]] = {}
        for key, payload, t_recv in batch:
            self.counters["frames_in"] += 1
            obs = self._validate(key, payload)
            if obs is not None:
                by_scene.setdefault(obs.scene, []).append((obs, t_recv))
        for frames in by_scene.values():
            for obs, _ in frames[:-1]:
                self.pipeline.observe(obs)
                self.counters["frames_skipped"] += 1
            obs, t_recv = frames[-1]
            t_start = time.time_ns()
            result = self.pipeline.predict(obs, self.pipeline.observe(obs))
            self._publish(obs, result, t_recv, t_start)
            self._let_the_prediction_leave()
            started = time.perf_counter()
            self.counters.update(self.pipeline.plan_pending(obs.scene))
            self.latency.add({"planner_after_publish": (time.perf_counter() - started) * 1e3})
            self._record(obs, result, self._last_pred, self._last_pub_ns)

    def _let_the_prediction_leave(self) -> None:
        """Wait up to PUBLISH_GRACE_S (less when an observation arrives) before
        the planner: started at once, the solve takes the core that Zenoh's
        transmit thread needs to send the prediction just published (on two
        cores this delayed it by 3.9 ms at p90 against 1.1 ms with the grace)."""
        with self._cond:
            if not self._pending and not self._stop.is_set():
                self._cond.wait(PUBLISH_GRACE_S)

    def _validate(self, key: str, payload: bytes) -> ObsFrame | None:
        scene = scene_of(self.config.prefix, key)
        try:
            obs = decode_obs(payload)
        except WireError as exc:
            self._reject(exc.reason, f"{key}: {exc.detail}")
            return None
        if obs.scene != scene:
            self._reject("scene_mismatch", f"{key}: message names scene {obs.scene!r}")
            return None
        if (
            obs.scene not in self.pipeline.scenes
            or self.pipeline.scenes[obs.scene].road_map is None
        ):
            if not self._fetch_map(obs.scene):
                self._reject("unknown_scene", f"{key}: no map for scene {obs.scene!r} (yet)")
                return None
        last = self._last_accepted.get(obs.scene, -1)
        if obs.frame <= last:
            reason = "duplicate_frame" if obs.frame == last else "out_of_order"
            self._reject(reason, f"{key}: frame {obs.frame} after frame {last}")
            return None
        self._last_accepted[obs.scene] = obs.frame
        return obs

    def _fetch_map(self, scene: str) -> bool:
        now = time.monotonic()
        if now - self._map_asked.get(scene, -1e9) < 1.0:
            return False
        self._map_asked[scene] = now
        key = keys(self.config.prefix, scene).map
        for reply in self.session.get(key, timeout=self.config.map_query_timeout_s):
            if reply.ok is not None and self._accept_map(reply.ok.payload.to_bytes()):
                return True
        return False

    def _publish(self, obs: ObsFrame, result: FrameResult, t_recv: int, t_start: int) -> None:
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
        stages = {"queue": (t_start - t_recv) / 1e6, **result.stages_ms}
        t_pub = time.time_ns()
        stages["service"] = (t_pub - t_recv) / 1e6
        pred = result.pred_frame(t_recv, t_pub, stages)
        pub.put(encode_pred(pred))
        self.counters["frames_predicted"] += 1
        self.counters.update(result.counters)
        self.latency.add(stages | {"send_to_publish": max(t_pub - obs.t_send_ns, 0) / 1e6})
        for sw in result.switches:
            self.counters["switches_to_" + sw.to_source.value] += 1
            if sw.to_source is Source.PLAN:
                self.detector_steps.append(sw.detector_steps)
        self.sources_now[obs.scene] = Counter(s.value for s in result.sources)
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
        )
        if self.rerun is not None:
            self._log_rerun(obs, result, events)
        if self.decisions is not None:
            self.decisions.frame(frame_record(obs, result, pred, t_pub))

    def _log_rerun(self, obs: ObsFrame, result: FrameResult, events: tuple[str, ...]) -> None:
        from service.rerun_log import FrameLog

        tracks, rows = result.tracks, result.slots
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
        self.rerun.log_frame(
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
            )
        )

    # ---- status and logging ---------------------------------------------------

    def status(self) -> dict[str, Any]:
        by_source: Counter[str] = Counter()
        for counts in self.sources_now.values():
            by_source.update(counts)
        steps = np.fromiter(self.detector_steps, float)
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
            "scenes": sorted(self.pipeline.scenes),
            "agents_tracked": sum(len(s.tracks) for s in self.pipeline.scenes.values()),
            "agents_by_source": dict(by_source),
            "switches": self.counters["switches_to_plan"],
            "switches_back": self.counters["switches_to_e2e"],
            "detector_steps": {
                "p50": float(np.median(steps)) if steps.size else None,
                "mean": float(steps.mean()) if steps.size else None,
                "n": int(steps.size),
            },
            "latency_ms": self.latency.summary(),
        }

    def _report(self) -> None:
        while not self._stop.wait(self.config.status_period_s):
            try:
                self._status_pub.put(msgpack.packb(self.status()))
            except zenoh.ZError as exc:
                self._say_rate_limited("status", f"status not published: {exc}")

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
