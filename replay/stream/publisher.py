"""The replay publisher: a recording sent over Zenoh as paced obs messages
(replay.stream.wire), the streaming service's input.
What is sent is a `ReplayScene` (replay.stream.scene: the tracks, wire ids,
routes and map, and the frame and id offsets of each pass with `loop`).

Pacing. Frame i of the replay (counted in frame ids since the first, so gaps
in a recording keep their length) is sent at t0 + i * 100 ms / speed on an
absolute schedule: the publisher sleeps until then, and when it is behind it
sends at once and counts the lateness, so delays never accumulate. Speed 0 sends
as fast as possible. Obs and truth are published reliably with congestion
control BLOCK: nothing is dropped on the way (BLOCK only holds the sender while
Zenoh's queue is full; a receiver that queues in its callback, as the service
does, never holds it). `drop_when_congested` selects DROP instead for a paced
replay that must keep its schedule against a stalled receiver, as a sensor
would; Zenoh then also drops a frame when its queue is briefly unavailable on a
loaded machine, which a replay meant to be measured must not do.

Noise. `noise=(mean, std)` publishes the frames a noisy sensor reports
(replay.stream.noise: i.i.d. Gaussian noise per coordinate and observation,
seeded; velocities and yaws from the noisy positions). Truth stays clean.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Final

import zenoh

from replay.stream.noise import NoisyFrames
from replay.stream.scene import ReplayScene
from replay.stream.wire import encode_map, encode_obs, encode_truth, keys
from replay.types import FRAME_PERIOD_MS

LATE_TOLERANCE_MS: Final = 5.0
_NS_PER_MS: Final = 1_000_000
_POLL_NS: Final = 10_000_000  # map queries are answered within this while waiting


@dataclass
class ReplayStats:
    """What a run did. Times: t0_ns the wall clock (time.time_ns) of the
    schedule's origin (frame i is due at t0_ns + i * period_ns); lateness is the
    send time after the scheduled one (monotonic clock)."""

    scene: str
    period_ns: int
    frames_sent: int = 0
    truth_sent: int = 0
    loops_completed: int = 0
    late_frames: int = 0
    max_lateness_ms: float = 0.0
    t0_ns: int = 0
    duration_s: float = 0.0
    stopped: bool = False
    last_frame: int | None = None
    errors: list[str] = field(default_factory=list)
    # whether a subscriber of the obs or truth key matched when the frames
    # started and when they ended (None: not started)
    heard_at_start: bool | None = None
    heard_at_end: bool | None = None

    def summary(self) -> str:
        parts = [
            f"replay {self.scene}: {self.frames_sent} frames",
            f"{self.truth_sent} truth" if self.truth_sent else "",
            f"in {self.duration_s:.1f} s",
            f"{self.loops_completed} passes" if self.loops_completed > 1 else "",
            (
                f"max lateness {self.max_lateness_ms:.1f} ms ({self.late_frames} late)"
                if self.period_ns
                else "unpaced"
            ),
            "stopped" if self.stopped else "",
            self._unheard(),
        ]
        return ", ".join(p for p in parts if p)

    def _unheard(self) -> str:
        if self.heard_at_start is False and self.heard_at_end is False:
            return "NO SUBSCRIBER heard it (is serve running and reachable?)"
        if self.heard_at_start is False:
            return "no subscriber yet when it started: the first frames went unheard"
        if self.heard_at_end is False:
            return "the subscriber had gone by its end"
        return ""


def _matching(publisher: zenoh.Publisher) -> bool:
    # The stubs say bool; zenoh 1.10 returns a MatchingStatus with `.matching`.
    status: object = publisher.matching_status
    return bool(getattr(status, "matching", status))


class ReplayPublisher:
    """Publishes a ReplayScene on a Zenoh session (module docstring). Usable from a
    thread: `run(stop_event)` returns when the scene ends (never with `loop`) or
    the event is set; `stats` can be read meanwhile."""

    def __init__(
        self,
        session: zenoh.Session,
        scene: ReplayScene,
        *,
        prefix: str = "hp",
        speed: float = 1.0,
        loop: bool = False,
        noise: tuple[float, float] | None = None,
        noise_seed: int = 0,
        truth: bool = False,
        liveliness: bool = True,
        drop_when_congested: bool = False,
        epoch: int | None = None,
    ) -> None:
        if not (math.isfinite(speed) and speed >= 0):
            raise ValueError(f"speed must be finite and >= 0, got {speed}")
        self.session = session
        self.scene = scene
        self.keys = keys(prefix, scene.name)
        self.speed = float(speed)
        self.loop = loop
        self.noise = noise
        self.truth = truth
        self.liveliness = liveliness
        self.drop_when_congested = drop_when_congested and speed > 0
        # A fresh stream epoch per publisher: a receiver starts the scene anew
        # when a restarted replay sends frame ids it has already seen.
        self.epoch = secrets.randbits(63) if epoch is None else epoch
        self._frames = NoisyFrames(scene, noise, noise_seed, self.epoch)
        period_ns = 0 if speed == 0 else round(FRAME_PERIOD_MS * _NS_PER_MS / speed)
        self.stats = ReplayStats(scene.name, period_ns)
        self._map_payload = encode_map(scene.map_frame(self.epoch))
        self._queryable: zenoh.Queryable[Any] | None = None

    # -- frames

    def _serve_queries(self) -> None:
        """Answer the map queries waiting in the queryable's channel."""
        queryable = self._queryable
        while queryable is not None:
            query = queryable.try_recv()
            if query is None:
                return
            with query:  # leaving the block finalises the query: the querier stops waiting
                try:
                    query.reply(self.keys.map, self._map_payload)
                except zenoh.ZError as exc:  # the querier went away: nothing to answer
                    self.stats.errors.append(f"map query: {exc}")

    def _wait_until(self, deadline_ns: int, stop: threading.Event) -> bool:
        """Sleep until `deadline_ns` (monotonic) serving map queries; True if stopped."""
        while True:
            self._serve_queries()
            left_ns = deadline_ns - time.monotonic_ns()
            if left_ns <= 0:
                return False
            if stop.wait(min(left_ns, _POLL_NS) / 1e9):
                return True

    # -- run

    def run(
        self, stop_event: threading.Event | None = None, wait_for_subscriber_s: float = 0.0
    ) -> ReplayStats:
        """Declare the keys, wait (up to `wait_for_subscriber_s`, 0: not at all) for
        a subscriber of the obs or truth key, publish the map, then every frame on
        schedule until the end (with `loop`: until `stop_event` is set).

        No Python callback is handed to Zenoh (map queries are taken from a channel
        between frames, matching is polled): with zenoh 1.10, callbacks declared
        from a thread other than the main one can abort the process at exit."""
        stop = stop_event if stop_event is not None else threading.Event()
        block = zenoh.CongestionControl.BLOCK
        congestion = zenoh.CongestionControl.DROP if self.drop_when_congested else block
        reliable = zenoh.Reliability.RELIABLE
        session = self.session
        declared: list[Any] = []  # undeclared in reverse order at the end
        try:
            obs_pub = session.declare_publisher(
                self.keys.obs, congestion_control=congestion, reliability=reliable
            )
            declared.append(obs_pub)
            truth_pub = None
            if self.truth:
                truth_pub = session.declare_publisher(
                    self.keys.truth, congestion_control=congestion, reliability=reliable
                )
                declared.append(truth_pub)
            map_pub = session.declare_publisher(
                self.keys.map, congestion_control=block, reliability=reliable
            )
            declared.append(map_pub)
            self._queryable = session.declare_queryable(self.keys.map, complete=True)
            declared.append(self._queryable)
            if self.liveliness:
                declared.append(session.liveliness().declare_token(self.keys.alive))

            def heard() -> bool:  # a subscriber of the obs or truth key matches
                return _matching(obs_pub) or (truth_pub is not None and _matching(truth_pub))

            deadline = time.monotonic_ns() + round(max(wait_for_subscriber_s, 0.0) * 1e9)
            while not heard():
                if time.monotonic_ns() >= deadline or self._wait_until(
                    min(deadline, time.monotonic_ns() + _POLL_NS), stop
                ):
                    break
            self.stats.heard_at_start = heard()
            map_pub.put(self._map_payload)
            self._send_frames(stop, obs_pub, truth_pub)
            self.stats.heard_at_end = heard()
        finally:
            self._queryable = None
            for entity in reversed(declared):
                entity.undeclare()
        return self.stats

    def _send_frames(
        self, stop: threading.Event, obs_pub: zenoh.Publisher, truth_pub: zenoh.Publisher | None
    ) -> None:
        stats, scene, period = self.stats, self.scene, self.stats.period_ns
        t0 = time.monotonic_ns()
        stats.t0_ns = time.time_ns()
        loop = 0
        try:
            while not stop.is_set():
                for index in range(len(scene)):
                    if stop.is_set():
                        break
                    obs = self._frames.obs(loop, index)
                    truth = None
                    if truth_pub is not None:
                        truth = encode_truth(scene.truth(loop, index, self.epoch))
                    due = t0 + (obs.frame - scene.first_frame) * period
                    if period:
                        if self._wait_until(due, stop):
                            break
                    else:
                        self._serve_queries()
                    payload = encode_obs(obs, time.time_ns())
                    lateness_ms = (time.monotonic_ns() - due) / _NS_PER_MS
                    obs_pub.put(payload)
                    if truth_pub is not None and truth is not None:
                        truth_pub.put(truth)
                        stats.truth_sent += 1
                    stats.frames_sent += 1
                    stats.last_frame = obs.frame
                    if period:
                        stats.max_lateness_ms = max(stats.max_lateness_ms, lateness_ms)
                        stats.late_frames += lateness_ms > LATE_TOLERANCE_MS
                else:
                    stats.loops_completed += 1
                    loop += 1
                    if self.loop:
                        continue
                break
        finally:
            stats.stopped = stop.is_set()
            stats.duration_s = (time.monotonic_ns() - t0) / 1e9
