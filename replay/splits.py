"""The paper's three experiments as train / validation / test sample sets, in one
table (`EXPERIMENTS`, one `Experiment` each):

- I   (new exits): roundabout; train on targets leaving by one exit, test on all.
- II  (new maps): train on the roundabout (all exits), test on the other maps.
- III (noise): train on all maps, test on all maps with Gaussian noise
       (mean 0.5 m, std 0.1 m, per coordinate, i.i.d. per observation) added to
       every observed history; velocities are then finite differences of the
       noisy positions, as a sensor would give them.

Training and test data come from different generated runs (seeds): of each
map's runs in seed order, all but the last are training runs and the last is
the test run. For real files, they are the files given as --train and --test
(`Experiment.file_samples`). Experiment I picks its training exit from the
routes the training tracks drive (`one_exit_filter`): the generator's routes,
or the map-matched routes of real files read with their map (--map); any map's
routes name their exit (`Route.exit`).
`subsample` caps a set at a deterministic subset. The validation set is drawn
from the training distribution: of each training source's targets, one in
`VAL_EVERY` by rank of its key is held out (stable, independent of where the
files lie, and never sharing a target with training).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np

from replay.maps import RoadMap
from replay.samples import Observed, SampleConfig
from replay.sources import TrackSource
from replay.types import FRAME_PERIOD_S, Sample

VAL_EVERY: Final = 5
NOISE_MEAN_M: Final = 0.5
NOISE_STD_M: Final = 0.1


@dataclass(frozen=True)
class Experiment:
    """One of the paper's experiments: which generated runs train and which test
    (module docstring: each map's last run is its test run, the others its
    training runs), and whether the test histories get noise."""

    number: int
    description: str  # of the generated runs
    file_description: str  # of a run on real files (--train, --test)
    train_maps: tuple[str, ...] | None  # the maps whose training runs train; None: every map
    # test on every run of the maps not trained on (they are new, so all their
    # runs are unseen); else on the test runs of the maps trained on
    test_other_maps: bool = False
    one_exit: bool = False  # train only on targets leaving the one training map by one exit
    noisy_test: bool = False  # add_history_noise / noisy_observations on the test split

    def samples(
        self,
        runs: Mapping[str, Sequence[TrackSource]],
        config: SampleConfig,
        train_exit: str | None = None,
    ) -> tuple[list[Sample], list[Sample], list[Sample], str]:
        """(train, validation, test, description) from `runs` (map name -> its
        runs in seed order); `train_exit` picks the exit of a one-exit experiment
        (the first in sorted order by default)."""
        for name, sources in runs.items():
            if len(sources) < 2:
                raise ValueError(f"map {name} needs >= 2 runs (train, test), has {len(sources)}")
        missing = sorted(set(self.train_maps or ()) - set(runs))
        if missing:
            raise ValueError(f"experiment {self.number} trains on {missing}, not in the data")
        trained = [name for name in runs if self.train_maps is None or name in self.train_maps]
        train_runs = [s for name in trained for s in runs[name][:-1]]
        if self.test_other_maps:
            test_runs = [s for name, ss in runs.items() if name not in trained for s in ss]
        else:
            test_runs = [runs[name][-1] for name in trained]
        description = self.description
        keep: Callable[[Sample], bool] = _every
        if self.one_exit:
            if len(trained) != 1:
                raise ValueError(f"experiment {self.number}: one exit of one map, got {trained}")
            keep, chosen = one_exit_filter(train_runs, train_exit, f"the {trained[0]}'s")
            description = f"{description} (training exit {chosen})"
        train, val = split_train_val(train_runs, config, keep)
        return train, val, all_samples(test_runs, config), description

    def file_samples(
        self,
        train_sources: Sequence[TrackSource],
        test_sources: Sequence[TrackSource],
        config: SampleConfig,
        train_exit: str | None = None,
    ) -> FileSplit:
        """The split of real files (`--train`, `--test`): validation held out of
        the training files as for generated runs; a one-exit experiment keeps
        the training targets whose route (map-matched: the files need their
        map) leaves by one exit of the map (`one_exit_filter`). Targets of a
        file read with a map that no route matched (their path is their own
        track, an oracle: `TrackSource.oracle_keys`) are left out of all three
        sets and counted; a file read without a map keeps them (every path is
        then the track's own, the paper's protocol on real data)."""
        excluded: dict[str, int] = {"train_files": 0, "test_files": 0}

        def routed(kind: str, inner: Callable[[Sample], bool]) -> Callable[[Sample], bool]:
            oracle = {
                (s.recording.source, k)
                for s in (train_sources if kind == "train_files" else test_sources)
                if s.road_map is not None
                for k in s.oracle_keys
            }

            def keep(sample: Sample) -> bool:
                if (sample.source, sample.target) in oracle:
                    excluded[kind] += 1
                    return False
                return inner(sample)

            return keep

        description = f"{self.file_description} (real files)"
        keep: Callable[[Sample], bool] = _every
        if self.one_exit:
            keep, chosen = one_exit_filter(train_sources, train_exit, "the training files'")
            description = f"{self.file_description} (real files, training exit {chosen})"
        train, val = split_train_val(train_sources, config, routed("train_files", keep))
        test = all_samples(test_sources, config, routed("test_files", _every))
        return FileSplit(train, val, test, description, excluded)


@dataclass(frozen=True, eq=False)
class FileSplit:
    """`Experiment.file_samples`: the three sets, the description and the
    samples left out because their target had no map route (by file kind)."""

    train: list[Sample]
    val: list[Sample]
    test: list[Sample]
    description: str
    excluded_oracle_samples: dict[str, int]


def _every(sample: Sample) -> bool:
    return True


def route_exits(sources: Sequence[TrackSource]) -> list[str]:
    """The exits (`Route.exit` of the sources' maps: a generated map's exit
    names, a lanelet2 map's exit lanelet names or ids, replay/lanelet/derive.py)
    of the routes the sources' tracks drive, sorted."""
    return sorted(
        {
            source.road_map.routes[rid].exit
            for source in sources
            if source.road_map is not None
            for rid in source.routes.values()
        }
    )


def one_exit_filter(
    sources: Sequence[TrackSource], train_exit: str | None, whose: str
) -> tuple[Callable[[Sample], bool], str]:
    """Experiment I's training filter: keep the samples whose target's route
    leaves by `train_exit` (default: the first of `route_exits` in sorted
    order), and that exit. Works for any map whose routes the sources' tracks
    were given (generated: the generator's; real: map-matched)."""
    exits = route_exits(sources)
    if not exits:
        raise ValueError(
            "experiment 1 splits the training data by exit: its tracks need map routes "
            "(real files: give their map with --map)"
        )
    chosen = train_exit or exits[0]
    if chosen not in exits:
        raise ValueError(f"unknown exit {chosen!r}; {whose} exits: {exits}")
    exit_of = {
        (source.recording.source, rid): source.road_map.routes[rid].exit
        for source in sources
        if source.road_map is not None
        for rid in set(source.routes.values())
    }

    def by_exit(sample: Sample) -> bool:
        return exit_of.get((sample.source, sample.route_id or "")) == chosen

    return by_exit, chosen


EXPERIMENTS: Final[dict[int, Experiment]] = {
    e.number: e
    for e in (
        Experiment(
            1,
            "new exits: roundabout, train on one exit, test on all",
            "new exits: train on the targets leaving the map by one exit, test on all",
            train_maps=("roundabout",),
            one_exit=True,
        ),
        Experiment(
            2,
            "new maps: train on the roundabout, test on the intersection and the merge",
            "new maps: train on the --train files, test on the --test files",
            train_maps=("roundabout",),
            test_other_maps=True,
        ),
        Experiment(
            3,
            "noise: train on all maps, test with N(0.5 m, 0.1 m) noise on the history",
            "noise: test with N(0.5 m, 0.1 m) noise on the history",
            train_maps=None,
            noisy_test=True,
        ),
    )
}


@dataclass(frozen=True, eq=False)
class ExperimentData:
    """The three sample sets of one experiment and what they are. `maps`: the
    map of each sample's source (by `Sample.source`; empty for real files read
    without a map), what routes can be inferred on; `route_truth`: where the
    samples' reference paths come from."""

    experiment: int
    description: str
    train: list[Sample]
    val: list[Sample]
    test: list[Sample]
    maps: Mapping[str, RoadMap] = field(default_factory=dict)
    route_truth: str = "the generator's route"
    excluded_oracle_samples: Mapping[str, int] = field(default_factory=dict)  # FileSplit's

    @property
    def noisy_test(self) -> bool:
        """Whether the test split's histories and later observations are noisy."""
        return EXPERIMENTS[self.experiment].noisy_test

    def sizes(self) -> dict[str, int]:
        return {"train": len(self.train), "val": len(self.val), "test": len(self.test)}


def subsample(samples: list[Sample], limit: int | None, seed: int) -> list[Sample]:
    """A deterministic subset of at most `limit` samples (all for None), in the
    original order."""
    if limit is None or len(samples) <= limit:
        return samples
    keep = np.sort(np.random.default_rng(seed).choice(len(samples), limit, replace=False))
    return [samples[i] for i in keep]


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
