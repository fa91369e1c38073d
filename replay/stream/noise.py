"""A scene's frames as a noisy sensor reports them: the replay's `--noise`.

`NoisyFrames(scene, noise=(mean, std), seed)` adds i.i.d. Gaussian noise per
coordinate and per observation (seeded) to the positions of the scene's
frames, as experiment III does to histories; the velocity is then the
backward difference of the agent's noisy positions, and the yaw its
direction (the recorded values at an agent's first frame, where there is no
previous position). Frames are taken in order (the differences need the
previous frame's noisy positions). The publisher publishes these
(replay.stream.publisher); the in-process shift streams (service.offline.in_process)
feed the same ones to the pipeline.
"""

from __future__ import annotations

import math

import numpy as np

from replay.arrays import FloatArray
from replay.stream.scene import ReplayScene
from replay.stream.wire import ObsFrame
from replay.types import FRAME_PERIOD_MS


def check_noise(noise: tuple[float, float] | None) -> None:
    """ValueError unless `noise` is None or (mean, std >= 0), both finite."""
    if noise is not None and not (
        len(noise) == 2 and all(math.isfinite(v) for v in noise) and noise[1] >= 0
    ):
        raise ValueError(f"noise must be (mean, std >= 0), finite, got {noise}")


class NoisyFrames:
    """The scene's obs frames with `noise` (None: as recorded), in order (module docstring)."""

    def __init__(
        self,
        scene: ReplayScene,
        noise: tuple[float, float] | None = None,
        seed: int = 0,
        epoch: int = 0,
    ) -> None:
        check_noise(noise)
        self.scene, self.noise, self.epoch = scene, noise, epoch
        self._rng = np.random.default_rng(seed)
        self._previous: dict[int, tuple[int, FloatArray]] = {}  # wire id -> (frame, xy)

    def obs(self, loop: int, index: int) -> ObsFrame:
        """The frame at `index` of pass `loop`, with the noise."""
        clean = self.scene.obs(loop, index, epoch=self.epoch)
        if self.noise is None:
            return clean
        mean, std = self.noise
        xy = clean.xy_m.astype(np.float64) + self._rng.normal(mean, std, size=clean.xy_m.shape)
        velocity = clean.velocity_mps.astype(np.float64)
        yaw = clean.yaw_rad.astype(np.float64)
        current: dict[int, tuple[int, FloatArray]] = {}
        for i, agent in enumerate(clean.ids):
            before = self._previous.get(agent)
            if before is not None and before[0] == clean.frame - 1:
                velocity[i] = (xy[i] - before[1]) / (FRAME_PERIOD_MS / 1000)
                yaw[i] = math.atan2(velocity[i, 1], velocity[i, 0])
            current[agent] = (clean.frame, xy[i])
        self._previous = current
        f4 = np.float32
        return self.scene.obs(
            loop, index, xy.astype(f4), velocity.astype(f4), yaw.astype(f4), self.epoch
        )
