"""Coverage tables: do the published stds mean what they say (detectors.calibration)?

Per setting, source (e2e, plan, cv) and horizon bucket (steps 1-10, 11-20,
21-30: 0-1 s, 1-2 s, 2-3 s), the share of future positions inside the 1-sigma
and 2-sigma regions (68.27 % and 95.45 % ellipses of the step's published
distribution, detectors.calibration) of each prediction, three ways:

- raw: the predictor's Gaussian as it is;
- offline: its std times the per-step split-conformal scale, with the tail
  (a Student-t) fitted with it on the experiment's validation split
  (`OfflineCalibration.fit`, saved as OUT/calibration-exp<N>.json);
- online: the offline shape moved by the ACI corrections, the test split run as a
  stream (`replay_stream`: samples in frame order per run, runs one after the
  other; the observation at frame t + j resolves step j of the prediction
  made at t), each prediction scored at the scale published at its frame.

Settings, by the experiment pipeline (service.offline.experiment: the same
data, the same cached models, QUICK with quick=True):

- in-distribution: experiment III's models (trained on every map), its test
  runs (other seeds) without the noise;
- II: experiment II's models (the roundabout), tested on the new maps;
- III: experiment III's models, noisy test histories; the online calibrator is
  fed the noisy observations (all a service has); coverage is of the recorded
  future (the labels) and, as a second setting, of those noisy observations.

Each row also has `tail`: the 2-sigma level's own Gaussian conformal scale
over the 1-sigma level's on the scored data (median over the bucket's steps).
A Gaussian whose std is right up to a scale has 1.00; errors with heavier
tails (a mix of easy and hard agents) have more, and then no single Gaussian
std can put both levels within a few points: that is what the calibrations'
Student-t tails are for.

`coverage_rows` and `format_table` work on any radii and scales;
`run_coverage` runs the whole thing and writes OUT/coverage.json. Run it as
`python -m service.offline.coverage [--full] [--work DIR] [--out DIR]`.
Predictions are cached in OUT/predictions (keyed by the training and the
scored samples), so a rerun with another online config costs seconds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np

from detectors.calibration import (
    LEVELS,
    SOURCES,
    OfflineCalibration,
    OnlineCalibrationConfig,
    OnlineCalibrator,
    bucket_names,
    conformal_level_scales,
    coverage_by_bucket,
    normalised_radius,
    replay_stream,
)
from predictors.kalman import CvPredictor
from predictors.planning.pool import PlannerPool
from predictors.prediction import Prediction, Predictor
from predictors.processes import available_cores
from replay.arrays import FloatArray, IntArray
from replay.samples import sample_fingerprint
from replay.types import FUTURE_FRAMES, Sample, Source
from service.console import Console
from service.offline.experiment import (
    ExperimentConfig,
    build_experiment,
    fitted_planner,
    trained_lstm,
)
from service.offline.experiment_detectors import observations
from service.offline.training import trained_fingerprint

METHODS: Final = ("raw", "offline", "online")
LEVEL_NAMES: Final = ("1-sigma", "2-sigma")


@dataclass(frozen=True)
class Setting:
    """One block of the table: which experiment's models and data, whether its
    test split is noisy (None: as the experiment says), and whether coverage
    is of the observations the calibrator saw instead of the labels."""

    name: str
    experiment: int
    noisy_test: bool | None = None
    of_observations: bool = False


SETTINGS: Final = (
    Setting("in-distribution", 3, noisy_test=False),
    Setting("II new maps", 2),
    Setting("III noise", 3),
    Setting("III noise, of the observations", 3, of_observations=True),
)


@dataclass(frozen=True)
class CoverageConfig:
    quick: bool = True
    work_dir: Path = Path("runs")
    out_dir: Path = Path("runs/coverage")
    seed: int = 0
    online: OnlineCalibrationConfig = field(default_factory=OnlineCalibrationConfig)
    settings: tuple[Setting, ...] = SETTINGS
    max_samples: dict[str, int] | None = None

    def experiment(self, number: int) -> ExperimentConfig:
        return ExperimentConfig(
            experiment=number,
            quick=self.quick,
            out_dir=self.out_dir,
            work_dir=self.work_dir,
            seed=self.seed,
            max_samples=self.max_samples,
        )


# ---- the tables ---------------------------------------------------------------------


def coverage_rows(
    setting: str,
    radius: Mapping[Source, FloatArray],
    scales: Mapping[str, Mapping[Source, FloatArray]],
    levels: Sequence[float] = LEVELS,
    bucket_steps: int = 10,
    tails: Mapping[str, Mapping[Source, FloatArray]] | None = None,
) -> list[dict[str, Any]]:
    """One row per source and horizon bucket: the coverage of each level under
    each method's scales and tails ((F,) or (N, F) per source; a missing
    scale is 1, a missing tail 0: the Gaussian), as `<method>_<level name>`
    keys, with the number of predictions."""
    tails = tails or {}
    rows = []
    names = [f"{round(100 * p, 2):g}%" for p in levels]
    for source, d in radius.items():
        cover = {
            method: [
                coverage_by_bucket(
                    d,
                    per_source.get(source, 1.0),
                    p,
                    bucket_steps,
                    tails.get(method, {}).get(source, 0.0),
                )
                for p in levels
            ]
            for method, per_source in scales.items()
        }
        tail = _tail_ratio(d, levels)
        for b, bucket in enumerate(bucket_names(d.shape[1], bucket_steps)):
            row: dict[str, Any] = {
                "setting": setting,
                "source": Source(source).value,
                "steps": bucket,
                "n": int(np.isfinite(d).any(axis=1).sum()),
                "tail": float(np.median(tail[b * bucket_steps : (b + 1) * bucket_steps])),
            }
            for method, per_level in cover.items():
                for name, values in zip(names, per_level):
                    row[f"{method}_{name}"] = float(values[b])
            rows.append(row)
    return rows


def _tail_ratio(radius: FloatArray, levels: Sequence[float]) -> FloatArray:
    """(F,) per step, the last level's own conformal scale over the first's on
    these radii: 1 where the errors are Gaussian up to a scale; the further
    from 1, the more one std scale must miss one level to meet the other."""
    ratio = []
    for j in range(radius.shape[1]):
        own = conformal_level_scales(radius[:, j], levels)
        ratio.append(own[-1] / own[0])
    return np.array(ratio)


def format_table(rows: Sequence[dict[str, Any]], levels: Sequence[float] = LEVELS) -> str:
    """The rows as text: per level, raw / offline / online coverage in %."""
    names = [f"{round(100 * p, 2):g}%" for p in levels]
    methods = [m for m in METHODS if rows and f"{m}_{names[0]}" in rows[0]]
    head = f"{'setting':<32}{'source':<7}{'steps':<7}{'n':>6}{'tail':>6}"
    for name in names:
        head += "  " + " ".join(f"{m[:3] + ' ' + name:>13}" for m in methods)
    lines = [head]
    for row in rows:
        line = f"{row['setting']:<32}{row['source']:<7}{row['steps']:<7}{row['n']:>6}"
        line += f"{row['tail']:>6.2f}"
        for name in names:
            line += "  " + " ".join(f"{100 * row[f'{m}_{name}']:>13.1f}" for m in methods)
        lines.append(line)
    return "\n".join(lines)


# ---- predictions --------------------------------------------------------------------


def stream_frames(samples: Sequence[Sample]) -> IntArray:
    """(N,) the samples' frames on one clock: each run's frames, the runs one
    after the other (in order of first appearance) with a horizon between them."""
    span: dict[str, tuple[int, int]] = {}
    for s in samples:
        first, last = span.get(s.source, (s.frame_id, s.frame_id))
        span[s.source] = (min(first, s.frame_id), max(last, s.frame_id))
    offset, end = {}, 0
    for name, (first, last) in span.items():
        offset[name] = end - first
        end += last - first + 2 * FUTURE_FRAMES
    return np.array([offset[s.source] + s.frame_id for s in samples], dtype=np.int64)


def _save_predictions(path: Path, predictions: Mapping[Source, Prediction]) -> None:
    from replay.files import atomic_binary_file

    arrays = {}
    for source, p in predictions.items():
        arrays[f"{source.value}_mean"] = p.mean_xy_m
        arrays[f"{source.value}_std"] = p.std_xy_m
        arrays[f"{source.value}_rho"] = p.correlation
    with atomic_binary_file(path) as handle:
        np.savez(handle, **arrays)  # type: ignore[arg-type]


def _load_predictions(path: Path) -> dict[Source, Prediction] | None:
    try:
        with np.load(path) as z:
            return {
                s: Prediction(
                    z[f"{s.value}_mean"], z[f"{s.value}_std"], z[f"{s.value}_rho"], s.value
                )
                for s in Source
            }
    except (OSError, KeyError, ValueError):
        return None


def source_predictions(
    predictors: Mapping[Source, Predictor],
    samples: Sequence[Sample],
    cache: Path | None,
    console: Console,
) -> dict[Source, Prediction]:
    """Each source's prediction of the samples, from `cache` (an .npz) when
    there, else predicted and saved there."""
    if cache is not None and cache.exists():
        held = _load_predictions(cache)
        if held is not None and all(len(p) == len(samples) for p in held.values()):
            console.say(f"predictions: reusing {cache}")
            return held
    out = {}
    for source, predictor in predictors.items():
        console.say(f"predicting {len(samples)} samples with {source.value}")
        out[source] = predictor.predict_samples(samples)
    if cache is not None:
        _save_predictions(cache, out)
    return out


@dataclass(frozen=True, eq=False)
class _Split:
    predictions: dict[Source, Prediction]
    truth_xy_m: FloatArray
    observed_xy_m: FloatArray
    made_frame: IntArray


def _experiment_splits(
    config: CoverageConfig, number: int, noisy_test: bool | None, console: Console
) -> tuple[_Split, _Split]:
    """The experiment's data and its validation and test predictions."""
    exp = config.experiment(number)
    data = build_experiment(exp, console, noisy_test)
    lstm = trained_lstm(exp, data, console)
    planner = PlannerPool(fitted_planner(exp, data, console), available_cores())
    predictors: dict[Source, Predictor] = {
        Source.E2E: lstm,
        Source.PLAN: planner,
        Source.CV: CvPredictor(),
    }
    noisy = data.noisy_test if noisy_test is None else noisy_test
    trained = trained_fingerprint(data.train, exp.recipe.schedule)
    with planner:  # its workers stop once both splits are planned
        splits = []
        for name, samples in (("val", data.val), ("test", data.test)):
            key = hashlib.sha256(
                f"{trained}|{sample_fingerprint(samples)}|{config.seed}|{config.quick}".encode()
            ).hexdigest()[:16]
            cache = config.out_dir / "predictions" / f"exp{number}-{name}-{key}.npz"
            predictions = source_predictions(predictors, samples, cache, console)
            seen = observations(samples, noisy and name == "test", config.seed + 5)
            splits.append(
                _Split(
                    predictions,
                    np.stack([s.future_xy_m for s in samples]),
                    np.stack([o.target_xy_m for o in seen]),
                    stream_frames(samples),
                )
            )
    return splits[0], splits[1]


def _radii(split: _Split, of_observations: bool = False) -> dict[Source, FloatArray]:
    target = split.observed_xy_m if of_observations else split.truth_xy_m
    return {s: normalised_radius(p, target) for s, p in split.predictions.items()}


def run_coverage(
    config: CoverageConfig = CoverageConfig(), log: Console | TextIO | None = sys.stderr
) -> dict[str, Any]:
    """Every setting's rows (module docstring); writes OUT/coverage.json and the
    offline calibrations OUT/calibration-exp<N>.json."""
    console = Console.of(log)
    rows: list[dict[str, Any]] = []
    fitted: dict[int, OfflineCalibration] = {}
    online_state: dict[str, Any] = {}
    loaded: dict[tuple[int, bool | None], tuple[_Split, _Split]] = {}
    for setting in config.settings:
        key = (setting.experiment, setting.noisy_test)
        if key not in loaded:
            loaded[key] = _experiment_splits(
                config, setting.experiment, setting.noisy_test, console
            )
        val, test = loaded[key]
        if setting.experiment not in fitted:
            offline = OfflineCalibration.fit(
                _radii(val), meta={"experiment": setting.experiment, "quick": config.quick}
            )
            offline.save(config.out_dir / f"calibration-exp{setting.experiment}.json")
            fitted[setting.experiment] = offline
        offline = fitted[setting.experiment]
        calibrator = OnlineCalibrator(offline, config.online)
        published, published_tails, state = replay_stream(
            calibrator, test.predictions, test.observed_xy_m, test.made_frame
        )
        scales = {
            "raw": {},
            "offline": {s: offline.scale(s) for s in Source},
            "online": published,
        }
        tails = {"offline": {s: offline.tail(s) for s in Source}, "online": published_tails}
        radii = _radii(test, setting.of_observations)
        rows += coverage_rows(setting.name, radii, scales, tails=tails)
        final_scale, final_tail = calibrator.shape_table(state)
        online_state[setting.name] = {
            s.value: {
                "scale": final_scale[i].round(3).tolist(),
                "tail": final_tail[i].round(3).tolist(),
            }
            for i, s in enumerate(SOURCES)
        }
        console.say(f"{setting.name}: done")
    results = {
        "quick": config.quick,
        "levels": list(LEVELS),
        "online": asdict(config.online),
        "rows": rows,
        "offline_scales": {
            n: {s.value: c.scale(s).round(3).tolist() for s in Source} for n, c in fitted.items()
        },
        "offline_tails": {
            n: {s.value: c.tail(s).round(3).tolist() for s in Source} for n, c in fitted.items()
        },
        "final_online_scales": online_state,
    }
    from replay.files import atomic_write_text

    atomic_write_text(config.out_dir / "coverage.json", json.dumps(results, indent=1) + "\n")
    return results


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m service.offline.coverage", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--full", action="store_true", help="the FULL recipe (default QUICK)")
    parser.add_argument("--work", type=Path, default=Path("runs"), help="data and model cache")
    parser.add_argument("--out", type=Path, default=Path("runs/coverage"), help="results folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gamma", type=float, default=OnlineCalibrationConfig().gamma)
    args = parser.parse_args(argv)
    config = CoverageConfig(
        quick=not args.full,
        work_dir=args.work,
        out_dir=args.out,
        seed=args.seed,
        online=OnlineCalibrationConfig(gamma=args.gamma),
    )
    results = run_coverage(config)
    print(format_table(results["rows"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
