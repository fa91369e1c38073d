"""Which observations and maps the service takes, scene by scene: the stateful
checks the wire cannot make, written so that no single message can lock a
scene out or grow the service without bound.

A scene's stream is (epoch, last frame). An observation
- of an unknown scene opens a stream, unless `max_scenes` are open
  (`too_many_scenes`; streams idle for `scene_idle_s` are closed first);
- of another epoch than the scene's opens a new stream in its place: a
  restarted publisher draws a new epoch, so it is served again from its first
  frame whatever its frame ids (the caller starts the scene's tracks anew). A
  forged epoch costs one such restart: the real stream's next frame restarts
  it back;
- of the same epoch must come after the last frame (`duplicate_frame`,
  `out_of_order`). A frame more than `max_frame_jump` frames ahead is held back
  (`frame_jump`) until a second frame confirms the jump (it follows the held
  one within `max_frame_jump`): one stray frame id far ahead cannot lock the
  scene out, and a real jump costs one frame. Frames skipped by a step forward
  are counted as missing (`frames_missing`, a router outage shows there).

A map is taken only for an open stream and only with that stream's epoch: a
map for a scene or an epoch nobody streams is not kept (counted as
`maps_unsolicited`: a replay publishes its map before its first frame, and is
asked for it again then), and a different map for the same epoch is refused
(`map_replaced`); a replacement needs a new stream epoch. The same map again
is no news (`maps_repeated`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from replay.maps import RoadMap

MAX_SCENES: Final = 64
SCENE_IDLE_S: Final = 60.0
MAX_FRAME_JUMP: Final = 600  # frames: a minute at 10 Hz


class Refused(Exception):
    """An observation or map the streams do not take: `reason` (counted by the
    service) and a detail naming the frame."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class StreamConfig:
    max_scenes: int = MAX_SCENES
    scene_idle_s: float = SCENE_IDLE_S
    max_frame_jump: int = MAX_FRAME_JUMP

    def __post_init__(self) -> None:
        if self.max_scenes < 1 or self.max_frame_jump < 1:
            raise ValueError("max_scenes and max_frame_jump must be >= 1")
        if not self.scene_idle_s > 0:
            raise ValueError(f"scene_idle_s must be > 0, got {self.scene_idle_s}")


@dataclass
class SceneStream:
    """One scene's stream: its epoch, last accepted frame, a far frame held
    back until confirmed, when it was last heard (monotonic s), the frames its
    steps forward skipped, and its map (with the epoch it came with)."""

    epoch: int
    last_frame: int
    last_heard_s: float
    held_frame: int | None = None
    frames_missing: int = 0
    road_map: RoadMap | None = None
    map_epoch: int | None = None

    @property
    def has_map(self) -> bool:
        return self.road_map is not None


@dataclass(frozen=True)
class Admission:
    """An accepted observation: `restarted` when it opened a new stream (a new
    scene or a new epoch), `missing` frames skipped since the last one."""

    restarted: bool
    missing: int


class StreamBook:
    """The open streams (module docstring)."""

    def __init__(self, config: StreamConfig = StreamConfig()) -> None:
        self.config = config
        self.scenes: dict[str, SceneStream] = {}
        self.frames_missing = 0  # over every stream, closed ones included

    def admit(self, scene: str, epoch: int, frame: int, now_s: float) -> Admission:
        """Take an observation or raise Refused."""
        stream = self.scenes.get(scene)
        if stream is None or stream.epoch != epoch:
            if stream is None and len(self.scenes) >= self.config.max_scenes:
                raise Refused(
                    "too_many_scenes",
                    f"{scene}: {len(self.scenes)} scenes open (max_scenes); frame {frame}",
                )
            road_map = None if stream is None else stream.road_map
            self.scenes[scene] = SceneStream(epoch, frame, now_s, road_map=road_map)
            return Admission(True, 0)
        stream.last_heard_s = now_s
        last = stream.last_frame
        if frame <= last:
            reason = "duplicate_frame" if frame == last else "out_of_order"
            raise Refused(reason, f"{scene}: frame {frame} after frame {last}")
        jump = self.config.max_frame_jump
        if frame - last > jump:
            held = stream.held_frame
            if held is None or not held < frame <= held + jump:
                stream.held_frame = frame
                raise Refused(
                    "frame_jump",
                    f"{scene}: frame {frame} is {frame - last} frames after frame {last} "
                    "(held until a next frame confirms it)",
                )
            stream.last_frame, stream.held_frame = frame, None
            return Admission(False, 0)
        stream.frames_missing += frame - last - 1
        self.frames_missing += frame - last - 1
        stream.last_frame, stream.held_frame = frame, None
        return Admission(False, frame - last - 1)

    def offer_map(self, scene: str, epoch: int, road_map: RoadMap) -> bool:
        """Take a scene's map (True), say it is the one already held (False), or
        raise Refused."""
        stream = self.scenes.get(scene)
        if stream is None:
            raise Refused("maps_unsolicited", f"{scene}: no stream of this scene is open")
        if epoch != stream.epoch:  # perhaps the next stream's, published before its frames
            raise Refused(
                "maps_unsolicited",
                f"{scene}: map of epoch {epoch}, the open stream's is {stream.epoch}",
            )
        if stream.map_epoch == epoch:
            if stream.road_map is not None and stream.road_map.to_json() == road_map.to_json():
                return False
            raise Refused("map_replaced", f"{scene}: a new map needs a new stream epoch")
        stream.road_map, stream.map_epoch = road_map, epoch
        return True

    def wants_map(self, scene: str) -> int | None:
        """The epoch to ask the scene's map for, or None when it has its map."""
        stream = self.scenes.get(scene)
        if stream is None or stream.map_epoch == stream.epoch:
            return None
        return stream.epoch

    def close_idle(self, now_s: float) -> list[str]:
        """Close the streams not heard from for scene_idle_s; their names."""
        idle = [
            name
            for name, stream in self.scenes.items()
            if now_s - stream.last_heard_s > self.config.scene_idle_s
        ]
        for name in idle:
            del self.scenes[name]
        return idle
