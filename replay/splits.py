"""The paper's three experiments as train / validation / test sample sets.

- I   (new exits): roundabout; train on targets leaving by one exit, test on all.
- II  (new maps): train on the roundabout (all exits), test on the other maps.
- III (noise): train on all maps, test on all maps with Gaussian noise
       (mean 0.5 m, std 0.1 m, per coordinate, i.i.d. per observation) added to
       every observed history; velocities are then finite differences of the
       noisy positions, as a sensor would give them.

Training and test data come from different generated runs (seeds) or, for real
files, from the files given as --train and --test. The validation set is drawn
from the training distribution: of each training source's targets, one in
`VAL_EVERY` by rank of its key is held out (stable, independent of where the
files lie, and never sharing a target with training).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Final

import numpy as np

from replay.samples import Observed, SampleConfig
from replay.sources import TrackSource
from replay.types import FRAME_PERIOD_S, Sample

VAL_EVERY: Final = 5
NOISE_MEAN_M: Final = 0.5
NOISE_STD_M: Final = 0.1


@dataclass(frozen=True, eq=False)
class ExperimentData:
    """The three sample sets of one experiment and what they are."""

    experiment: int
    description: str
    train: list[Sample]
    val: list[Sample]
    test: list[Sample]

    def sizes(self) -> dict[str, int]:
        return {"train": len(self.train), "val": len(self.val), "test": len(self.test)}


def split_train_val(
    sources: Sequence[TrackSource],
    config: SampleConfig,
    keep: Callable[[Sample], bool] = lambda s: True,
) -> tuple[list[Sample], list[Sample]]:
    """Training and validation samples of the training sources: of each source's
    targets (those with a kept sample), in key order, one in VAL_EVERY is held
    out (ranks 2, 7, 12, ...), so any source with three or more targets gives
    validation data and the choice does not depend on where the files lie."""
    train: list[Sample] = []
    val: list[Sample] = []
    for source in sources:
        kept = [s for s in source.samples(config) if keep(s)]
        targets = sorted({s.target for s in kept})
        held_out = set(targets[VAL_EVERY // 2 :: VAL_EVERY])
        for sample in kept:
            (val if sample.target in held_out else train).append(sample)
    return train, val


def all_samples(
    sources: Sequence[TrackSource],
    config: SampleConfig,
    keep: Callable[[Sample], bool] = lambda s: True,
) -> list[Sample]:
    return [s for source in sources for s in source.samples(config) if keep(s)]


def route_exit(source: TrackSource, route_id: str | None) -> str | None:
    if route_id is None or source.road_map is None:
        return None
    return source.road_map.routes[route_id].exit


def _noisy_xy(
    xy_m: np.ndarray, rng: np.random.Generator, mean_m: float, std_m: float
) -> np.ndarray:
    return xy_m + rng.normal(mean_m, std_m, size=xy_m.shape)


def _finite_difference_velocity(xy_m: np.ndarray) -> np.ndarray:
    return np.gradient(xy_m, FRAME_PERIOD_S, axis=0)


def add_history_noise(
    samples: Sequence[Sample],
    seed: int,
    mean_m: float = NOISE_MEAN_M,
    std_m: float = NOISE_STD_M,
) -> list[Sample]:
    """Experiment III's test inputs: every observed history position (target and
    neighbours) gets i.i.d. Gaussian noise per coordinate; the target's history
    velocity becomes the finite difference of its noisy positions and its
    heading the direction of that velocity (no clean value leaks through).
    Futures (the labels) and reference paths are untouched."""
    rng = np.random.default_rng(seed)
    out = []
    for s in samples:
        history = _noisy_xy(s.history_xy_m, rng, mean_m, std_m)
        neighbours = np.where(
            s.neighbour_history_valid[..., None],
            _noisy_xy(s.neighbour_history_xy_m, rng, mean_m, std_m),
            0.0,
        )
        velocity = _finite_difference_velocity(history)
        out.append(
            replace(
                s,
                history_xy_m=history,
                history_velocity_mps=velocity,
                current_heading_rad=float(np.arctan2(velocity[-1, 1], velocity[-1, 0])),
                neighbour_history_xy_m=neighbours,
            )
        )
    return out


def noisy_observations(
    samples: Sequence[Sample],
    seed: int,
    mean_m: float = NOISE_MEAN_M,
    std_m: float = NOISE_STD_M,
) -> list[Observed]:
    """Experiment III's future observations: the sensor that put noise on the
    histories keeps reporting with the same noise after the current frame, so the
    online detectors and any later prediction see noisy positions too (the labels
    stay the recorded futures)."""
    rng = np.random.default_rng(seed)
    return [
        Observed(
            _noisy_xy(s.future_xy_m, rng, mean_m, std_m),
            np.where(
                s.neighbour_future_valid[..., None],
                _noisy_xy(s.neighbour_future_xy_m, rng, mean_m, std_m),
                0.0,
            ),
        )
        for s in samples
    ]
