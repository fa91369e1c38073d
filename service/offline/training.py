"""The one training recipe, the one model cache, and the service's models.

Recipe. A `TrainingRecipe` says how models are trained: the generated dataset,
the social LSTM's schedule, the sample caps, the number of demonstrations for
the planner's max-ent IRL fit, the schedule of the ensemble detector's extra
members and the seed. Two presets:

    preset  data          LSTM schedule   caps train/val/test   IRL   ensemble members
    QUICK   `quick`       QUICK_TRAIN     8000 / 1500 / 1500    1500  8 epochs of 128
    FULL    `experiments` DEFAULT_TRAIN   60000 / 5000 / 5000   5000  12 epochs of 128

used by
- `hybrid-predict experiment` (service.offline.experiment): QUICK with --quick,
  else FULL;
- the service's models, made on first use by `serve`, `demo`, `shift` and
  `bench` (service.offline.first_use's `ensure_models`: the shipped copy, or
  `train_models`: all maps of the data unless a `TrainingData` names some, no
  test split): QUICK;
- `hybrid-predict train` (service.commands.train): the data and the LSTM
  schedule of QUICK with --quick, else FULL's; it trains on every sample (no
  caps) and `train irl` fits on at most FULL's 5000 demonstrations either way.

Seeds: the recipe's seed trains the LSTM and draws the training subset;
seed + 1 the validation subset, seed + 2 the test subset, seed + 4 the IRL
demonstrations (seed + 3 is experiment III's history noise, seed + 5 its
noisy observations).

Cache. `cached_model(path, fingerprint, load, build, console, what)` reuses the
model file at `path` when it was made for exactly this training data (and, for
the LSTM and the ensemble, this schedule: `trained_fingerprint`), and
otherwise builds the model, saves it there and says why it did not reuse it.
The experiments' social LSTM, planner cost, ensemble, GAN and classifier all
go through it.

Service models. `TrainingData` picks which of the dataset's runs they learn
from: some maps only (`hybrid-predict shift`'s new-map streams need models that
never saw the merge or the intersection), and on one map the targets leaving by
one exit (experiment I's protocol, replay.splits.one_exit_filter); the manifest
records it as `training_data`, and `ensure_models` (service.offline.first_use)
refuses a folder made from other data than the one asked for. The folder
service.models loads (DIR/lstm.pt, DIR/planner_weights.json, DIR/detector.json,
DIR/manifest.json) is written by
`train_models` with replay.files.atomic_folder: under a temporary name,
renamed when complete, so a folder that exists holds a whole, consistent set.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Final, TextIO, TypeVar

import numpy as np

from predictors.lstm.training import DEFAULT_TRAIN, QUICK_TRAIN, TrainConfig
from replay.samples import sample_fingerprint
from replay.splits import one_exit_filter, subsample
from replay.types import Sample, Source
from service.console import Console
from service.models import (
    CALIBRATION_FILE,
    MANIFEST_VERSION,
    ServiceModels,
)

if TYPE_CHECKING:
    from predictors.lstm.social_lstm import SocialLstm
    from predictors.lstm.training import TrainingMetrics
    from predictors.planning.irl import IrlResult
    from replay.sources import TrackSource
    from replay.stream.scene import ReplayScene
    from replay.synth.scenario import ScenarioConfig

T = TypeVar("T")

# The service's online detectors are first fitted per prediction (their
# standardisation, and a threshold at this false-alarm rate per good sample);
# the threshold the service runs is then fitted on validation streams
# (service.offline.stream_fit: false switches per agent-second), since an
# agent's alarm is the largest statistic over its ~30 outstanding predictions.
SERVICE_FALSE_ALARM_TARGET: Final = 0.01
# The validation streams' seed: a run of each training map that no preset trains on.
STREAM_FIT_SEED: Final = 50
CALIBRATION_SAMPLES: Final = 400


@dataclass(frozen=True)
class TrainingRecipe:
    """How the models are trained (module docstring). A cap of None keeps every
    sample."""

    preset: str  # the generated dataset (replay.synth.dataset.PRESETS)
    schedule: TrainConfig  # the social LSTM's
    max_train_samples: int | None
    max_val_samples: int | None
    max_test_samples: int | None  # experiments only
    irl_samples: int  # demonstrations (training samples) for the planner's IRL fit
    ensemble_schedule: TrainConfig  # the ensemble detector's extra members (experiments)
    seed: int = 0
    # validation samples the calibration of the published stds is fitted on
    # (every source predicts them; the planner's solves bound how many)
    calibration_samples: int = CALIBRATION_SAMPLES
    # minutes of arrivals of each training map's validation stream, on which
    # the service's detector thresholds are fitted
    stream_fit_minutes: float = 2.0

    def with_max_epochs(self, max_epochs: int | None) -> TrainingRecipe:
        """The recipe with the LSTM schedule cut to `max_epochs` (None: as it is)."""
        if max_epochs is None:
            return self
        return replace(self, schedule=replace(self.schedule, max_epochs=max_epochs))

    def with_caps(self, caps: Mapping[str, int] | None) -> TrainingRecipe:
        """The recipe with the caps named in `caps` ("train", "val", "test") replaced."""
        caps = dict(caps or {})
        unknown = sorted(set(caps) - {"train", "val", "test"})
        if unknown:
            raise ValueError(f"unknown sample caps {unknown}; caps are train, val and test")
        return replace(
            self,
            max_train_samples=caps.get("train", self.max_train_samples),
            max_val_samples=caps.get("val", self.max_val_samples),
            max_test_samples=caps.get("test", self.max_test_samples),
        )

    def capped(
        self, train: list[Sample], val: list[Sample], test: list[Sample] | None = None
    ) -> tuple[list[Sample], list[Sample], list[Sample]]:
        """The deterministic subsets of the three splits within the caps."""
        return (
            subsample(train, self.max_train_samples, self.seed),
            subsample(val, self.max_val_samples, self.seed + 1),
            subsample(test or [], self.max_test_samples, self.seed + 2),
        )

    def irl_demonstrations(self, train: list[Sample]) -> list[Sample]:
        """The training samples the planner's cost is fitted on."""
        return subsample(train, self.irl_samples, self.seed + 4)


# The ensemble's extra members: a detector's baseline, not the predictor, so a
# short schedule keeps runs within their budget (4 more full trainings of the
# largest split would take over an hour on two cores).
_ENSEMBLE_MEMBER_TRAIN: Final = TrainConfig(max_epochs=8, patience_epochs=4, batch_size=128)

QUICK: Final = TrainingRecipe(
    preset="quick",
    schedule=QUICK_TRAIN,
    max_train_samples=8000,
    max_val_samples=1500,
    max_test_samples=1500,
    irl_samples=1500,
    ensemble_schedule=_ENSEMBLE_MEMBER_TRAIN,
)
FULL: Final = TrainingRecipe(
    preset="experiments",
    schedule=DEFAULT_TRAIN,
    max_train_samples=60000,
    max_val_samples=5000,
    max_test_samples=5000,
    irl_samples=5000,
    ensemble_schedule=replace(_ENSEMBLE_MEMBER_TRAIN, max_epochs=12),
)


# ---- steps ------------------------------------------------------------------


def generated(work_dir: Path, preset: str, console: Console) -> dict[str, list[TrackSource]]:
    """replay.synth.dataset.generated_sources with a bar over the runs it generates."""
    from replay.synth.dataset import generated_sources

    def run_name(config: ScenarioConfig) -> str:
        return f"{config.map_name} seed {config.seed}"

    def progress(runs: Sequence[ScenarioConfig]) -> Iterator[ScenarioConfig]:
        return console.each(runs, f"generating {preset}", "run", run_name)

    return generated_sources(work_dir, preset, progress)


def train_social_lstm(
    train: list[Sample], val: list[Sample], recipe: TrainingRecipe, console: Console
) -> tuple[SocialLstm, TrainingMetrics]:
    """The social LSTM by the recipe's schedule and seed."""
    from predictors.lstm.training import train_lstm

    console.say(f"training the social LSTM on {len(train)} samples")
    return train_lstm(
        train, val, seed=recipe.seed, train_config=recipe.schedule, progress=console.training()
    )


def fit_planner_cost(demos: list[Sample], console: Console) -> IrlResult:
    """The planner's cost weights by max-ent IRL on `demos`."""
    from predictors.planning.irl import IrlConfig, fit_irl

    console.say(f"fitting the planner's cost by max-ent IRL on {len(demos)} samples")
    result = fit_irl(demos, IrlConfig())
    console.say(
        f"IRL: {result.fit_time_s:.1f} s fit, {result.feature_time_s:.1f} s features, "
        f"theta {np.round(result.theta, 4).tolist()}"
    )
    return result


# ---- the model cache ----------------------------------------------------------


def trained_fingerprint(samples: Sequence[Sample], *schedules: TrainConfig) -> str:
    """The cache key of a model trained on `samples` by `schedules` (a model
    made from others, the ensemble from the LSTM, names theirs too): a changed
    schedule retrains as changed data does."""
    digest = hashlib.sha256(repr(schedules).encode()).hexdigest()[:8]
    return f"{sample_fingerprint(samples)}-{digest}"


def cached_model(
    path: Path,
    fingerprint: str,
    load: Callable[[Path], tuple[T, str]],
    build: Callable[[], tuple[T, Callable[[Path], None]]],
    console: Console,
    what: str,
) -> T:
    """`what`, reused from `path` when the file there was made for `fingerprint`
    (of the training data and schedule, `trained_fingerprint`), else built and
    saved to `path`.

    load(path): the model and the fingerprint it was made for; raises
    ValueError (or OSError) for a file it cannot use. build(): the model and
    how to save it (a function of the path). Why a file is not reused is said
    on `console`."""
    model = reusable(path, fingerprint, load, console, what)
    if model is not None:
        return model
    model, save = build()
    save(path)
    return model


def reusable(
    path: Path,
    fingerprint: str,
    load: Callable[[Path], tuple[T, str]],
    console: Console,
    what: str,
) -> T | None:
    """`cached_model`'s reuse: the model at `path` when it was made for
    `fingerprint`, else None (why, said on `console`)."""
    if not path.exists():
        return None
    try:
        model, made_for = load(path)
    except (ValueError, OSError) as exc:
        console.say(f"{what}: rebuilding, {path} is unusable: {exc}")
        return None
    if made_for == fingerprint:
        console.say(f"{what}: reusing {path}")
        return model
    console.say(
        f"{what}: rebuilding, {path} was made for other training data or by "
        f"another schedule (fingerprint {made_for or 'none'}, this run's {fingerprint})"
    )
    return None


# ---- the service's models -------------------------------------------------------


@dataclass(frozen=True)
class TrainingData:
    """Which runs of the recipe's dataset the service's models learn from
    (module docstring): `maps` (None: every map) and, with one map, `exit`: only
    the targets whose route leaves by it (None: every target)."""

    maps: tuple[str, ...] | None = None
    exit: str | None = None

    def __post_init__(self) -> None:
        if self.maps is not None and not self.maps:
            raise ValueError("training data: name at least one map (or none for every map)")
        if self.maps is not None:
            object.__setattr__(self, "maps", tuple(sorted(set(self.maps))))
        if self.exit is not None and (self.maps is None or len(self.maps) != 1):
            raise ValueError(f"training data: exit {self.exit!r} needs exactly one map")

    def __str__(self) -> str:
        maps = "every map" if self.maps is None else ", ".join(self.maps)
        return maps if self.exit is None else f"{maps}, targets leaving by exit {self.exit}"

    def to_json(self) -> dict[str, object]:
        return {"maps": None if self.maps is None else sorted(self.maps), "exit": self.exit}

    def select(
        self, runs: Mapping[str, list[TrackSource]]
    ) -> tuple[list[TrackSource], Callable[[Sample], bool]]:
        """The training sources among `runs` (map -> runs) and which of their
        samples to keep; ValueError naming a map or exit the data lacks."""
        missing = sorted(set(self.maps or ()) - set(runs))
        if missing:
            raise ValueError(f"training data: no map {missing} in the dataset ({sorted(runs)})")
        sources = [s for name, ss in runs.items() if name in (self.maps or runs) for s in ss]
        if self.exit is None:
            return sources, lambda sample: True
        keep, _ = one_exit_filter(sources, self.exit, f"the {', '.join(self.maps or ())}'s")
        return sources, keep


def made_from(manifest: Mapping[str, object]) -> TrainingData:
    """The TrainingData a models folder's manifest records (before the record:
    every map)."""
    doc = manifest.get("training_data")
    if not isinstance(doc, dict):
        return TrainingData()
    maps = doc.get("maps")
    return TrainingData(None if maps is None else tuple(maps), doc.get("exit"))


def train_models(
    models_dir: Path,
    work_dir: Path,
    recipe: TrainingRecipe = QUICK,
    log: Console | TextIO | None = sys.stderr,
    data: TrainingData = TrainingData(),
) -> ServiceModels:
    """Train the LSTM, fit the planner's cost and the online detectors on the
    recipe's generated data (the maps and exit of `data`), and write
    `models_dir` atomically."""
    from detectors.base import DetectorInputs, switch_labels, switch_threshold_m
    from detectors.calibration import OfflineCalibration
    from detectors.online import OnlineConfig, OnlineDetector, Statistic
    from predictors.kalman import CvPredictor
    from predictors.lstm.model_io import save_trained
    from predictors.planning.planner import PlanningPredictor
    from predictors.prediction import ade_m
    from replay.files import atomic_folder
    from replay.samples import SampleConfig
    from replay.splits import split_train_val
    from service.offline.stream_fit import FALSE_ALARMS_PER_AGENT_S, fit_stream_thresholds

    console = Console.of(log, "models")
    runs = generated(work_dir, recipe.preset, console)
    sources, keep = data.select(runs)
    train, val, _ = recipe.capped(*split_train_val(sources, SampleConfig(), keep))
    lstm, metrics = train_social_lstm(train, val, recipe, console)
    irl = fit_planner_cost(recipe.irl_demonstrations(train), console)
    console.say("fitting the online detectors")
    e2e = lstm.predict_samples(train)
    truth = np.stack([s.future_xy_m for s in train])
    inputs = DetectorInputs(train, e2e, truth)
    threshold_m = switch_threshold_m(ade_m(e2e, truth))
    switch = switch_labels(inputs, threshold_m)
    detectors = {}
    for statistic in Statistic:
        detector = OnlineDetector(
            OnlineConfig(statistic=statistic, false_alarm_target=SERVICE_FALSE_ALARM_TARGET)
        )
        detector.fit(inputs, switch)
        detectors[statistic.value] = detector
    per_sample = {name: d.threshold for name, d in detectors.items()}
    scenes = validation_streams(work_dir, data.maps or tuple(sorted(runs)), recipe, console)
    console.say(
        f"fitting the detectors' thresholds on validation streams "
        f"({', '.join(s.name for s in scenes)})"
    )
    fitted = fit_stream_thresholds(
        lstm, PlanningPredictor(None, irl.weights), detectors, scenes, threshold_m
    )
    for name, outcome in fitted.items():
        detectors[name].threshold = outcome.threshold
        console.say(f"{name}: {outcome.summary()}")
    wanted = recipe.calibration_samples
    held_out = val[:: max(len(val) // wanted, 1)][:wanted]
    console.say(f"fitting the calibration of the published stds on {len(held_out)} samples")
    from service.daemon import SERVICE_PLANNER  # the planner the service runs

    calibration = OfflineCalibration.fit_samples(
        {
            Source.E2E: lstm,
            Source.PLAN: PlanningPredictor(SERVICE_PLANNER, irl.weights),
            Source.CV: CvPredictor(),
        },
        held_out,
        meta={"validation_samples": len(held_out)},
    )
    manifest = {
        "version": MANIFEST_VERSION,
        "recipe": asdict(recipe),
        "training_data": data.to_json(),
        "false_alarm_target": SERVICE_FALSE_ALARM_TARGET,
        "train_samples": len(train),
        "val_samples": len(val),
        "val_ade_m": metrics.best.val_ade_m,
        "switch_threshold_m": threshold_m,
        "detector_thresholds": {
            "fitted_on": [s.name for s in scenes],
            "false_alarms_per_agent_s": FALSE_ALARMS_PER_AGENT_S,
            "per_sample": per_sample,
            "streams": {name: o.to_json() for name, o in fitted.items()},
        },
        "seconds": round(console.elapsed_s(), 1),
    }
    with atomic_folder(models_dir) as tmp:
        save_trained(tmp / "lstm.pt", lstm, metrics)
        irl.save(tmp / "planner_weights.json")
        (tmp / "detector.json").write_text(
            json.dumps({k: d.to_json() for k, d in detectors.items()}, indent=1)
        )
        calibration.save(tmp / CALIBRATION_FILE)
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    console.say(f"wrote {models_dir}")
    return ServiceModels(
        lstm, PlanningPredictor(None, irl.weights), detectors, manifest, calibration
    )


def validation_streams(
    work_dir: Path, maps: Sequence[str], recipe: TrainingRecipe, console: Console
) -> list[ReplayScene]:
    """One generated run of each map (STREAM_FIT_SEED, the recipe's
    stream_fit_minutes; made on first use beside the preset's runs, so that a
    change of the generator makes them anew), as `replay` publishes it."""
    from replay.sources import load_source
    from replay.stream.scene import scene_from_source
    from replay.synth.dataset import PRESETS, RunFiles, generate, preset_dir
    from replay.synth.scenario import ScenarioConfig

    trained = {(c.map_name, c.seed) for c in PRESETS[recipe.preset]}
    out_dir = preset_dir(work_dir, recipe.preset) / f"stream-fit-{recipe.stream_fit_minutes:g}min"
    scenes = []
    for map_name in maps:
        if (map_name, STREAM_FIT_SEED) in trained:
            raise ValueError(
                f"the {recipe.preset} preset trains on {map_name} seed {STREAM_FIT_SEED}"
            )
        config = ScenarioConfig(map_name, recipe.stream_fit_minutes, STREAM_FIT_SEED)
        files = RunFiles.of(out_dir, map_name, STREAM_FIT_SEED)
        if not files.complete():
            console.say(f"generating the {map_name} validation stream ({config.minutes:g} min)")
            generate(config, out_dir)
        scenes.append(scene_from_source(load_source(files.tracks), f"{map_name}-{STREAM_FIT_SEED}"))
    return scenes
