"""The detector rows of the paper's tables, added to run_experiment's.

Every detector is fitted on the training split only: its inputs are the social
LSTM's predictions of the training samples, the ensemble's member predictions
and the observed futures, and the labels are the training switch cases (e2e
ADE > training mean + 2 std). The same label threshold marks the validation
and test switch cases. Rows (detectors.evaluation): accuracy, hybrid ADE/FDE,
delay-aware hybrid ADE/FDE, switch delay, detection and false-alarm rates.
`fit_detectors` fits them once; `score_detectors` decides and scores on any
validation and test samples (the experiments score them twice: with the
ground-truth routes and with the inferred ones); `detector_results` is both.
"""

from __future__ import annotations

import hashlib
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np

from detectors.base import (
    Decisions,
    Detector,
    DetectorInputs,
    combine_first,
    switch_labels,
    switch_threshold_m,
)
from detectors.ensemble import EnsembleDetector
from detectors.evaluation import SplitOutcome, detector_row, oracle_decisions
from detectors.online import BayesWindow, OnlineConfig, OnlineDetector, Statistic
from predictors.lstm.ensemble import ENSEMBLE_MEMBERS
from predictors.lstm.social_lstm import SocialLstm
from predictors.prediction import EnsemblePrediction, Predictor, ade_m
from replay.samples import Observed, sample_fingerprint
from replay.splits import ExperimentData, noisy_observations
from replay.types import Sample
from service.console import Console
from service.offline.training import TrainingRecipe, cached_model, reusable, trained_fingerprint

COMBINATION = ("classifier", Statistic.BAYES_INC.value)  # the paper's recommendation: first to fire


def start_ensemble(
    path: Path,
    data: ExperimentData,
    recipe: TrainingRecipe,
    console: Console,
    stack: ExitStack,
) -> Callable[[SocialLstm], SocialLstm]:
    """The e2e LSTM plus ENSEMBLE_MEMBERS - 1 more members trained on the same
    split with their own seeds (the recipe's ensemble schedule), stacked;
    cached like the LSTM. Unless `path` holds them, the other members start
    training now, on worker processes beside the e2e LSTM's own training
    (which takes one torch thread, one core): the returned function waits for
    them, stacks them behind the e2e LSTM it is given and saves the ensemble.
    `stack` stops the workers should the run end before."""
    from predictors.lstm.batch import batch_from_samples
    from predictors.lstm.ensemble import (
        MemberRuns,
        member_pool,
        member_seeds,
        stack_members,
        stop_members,
        submit_members,
    )
    from predictors.lstm.model_io import ModelFileError, load_model, save_model
    from predictors.lstm.social_lstm import LstmConfig, Normalisation
    from predictors.processes import available_cores

    fingerprint = trained_fingerprint(data.train, recipe.schedule, recipe.ensemble_schedule)

    def load(path: Path) -> tuple[SocialLstm, str]:
        model, meta = load_model(path)
        if model.members != ENSEMBLE_MEMBERS:
            raise ModelFileError(f"{path}: {model.members} members, want {ENSEMBLE_MEMBERS}")
        return model, meta.data_fingerprint

    cached = reusable(path, fingerprint, load, console, "the ensemble")
    if cached is not None:
        return lambda lstm: cached
    seeds = member_seeds(recipe.seed, ENSEMBLE_MEMBERS)[1:]
    workers = max(1, min(available_cores() - 1, len(seeds)))
    console.say(
        f"training {len(seeds)} more ensemble members on {workers} process(es), "
        "beside the social LSTM"
    )
    config = LstmConfig()  # the e2e LSTM's (service.offline.training.train_social_lstm)
    train_batch = batch_from_samples(data.train, config.inputs)
    val_batch = batch_from_samples(data.val, config.inputs)
    pool = member_pool(workers)
    stack.callback(stop_members, pool)  # a run that fails first waits for none of them
    runs = MemberRuns(
        train_batch,
        val_batch,
        config,
        seeds,
        [f"ensemble {j + 2}/{ENSEMBLE_MEMBERS}" for j in range(len(seeds))],
        recipe.ensemble_schedule,
        Normalisation.fit(train_batch),
        fingerprint,
    )
    futures = submit_members(pool, runs)

    def finish(lstm: SocialLstm) -> SocialLstm:
        started = time.perf_counter()
        members = [lstm, *(f.result()[0] for f in futures)]
        pool.shutdown()
        console.say(f"ensemble members: waited {time.perf_counter() - started:.1f} s for them")
        stacked = stack_members(members)  # refuses a member of another config or normalisation
        save_model(path, stacked, data_fingerprint=fingerprint, seeds=[recipe.seed, *seeds])
        return stacked

    return finish


@dataclass(frozen=True)
class DetectorSpec:
    """A row: its name and how to make the fitted detector (from training inputs,
    labels and the model cache folder)."""

    name: str
    make: Callable[[DetectorInputs, np.ndarray, Path], Detector]


def _fitted(detector: Detector) -> Callable[[DetectorInputs, np.ndarray, Path], Detector]:
    def make(train: DetectorInputs, switch: np.ndarray, cache: Path) -> Detector:
        detector.fit(train, switch)
        return detector

    return make


def _cached(
    kind: str, seed: int, console: Console
) -> Callable[[DetectorInputs, np.ndarray, Path], Detector]:
    """The GAN or the classifier, fitted once per training split and e2e model
    (the key hashes the samples and the e2e predictions of them) and cached."""

    def make(train: DetectorInputs, switch: np.ndarray, cache: Path) -> Detector:
        from detectors.classifier import ClassifierDetector
        from detectors.gan import GanDetector

        cls: type[GanDetector] | type[ClassifierDetector] = (
            GanDetector if kind == "gan" else ClassifierDetector
        )
        digest = hashlib.sha256(np.ascontiguousarray(train.e2e.mean_xy_m).tobytes())
        fingerprint = f"{sample_fingerprint(train.samples)}-{digest.hexdigest()[:16]}"

        def load(path: Path) -> tuple[Detector, str]:
            cached = cls.load(path)
            return cached, cached.data_fingerprint

        def build() -> tuple[Detector, Callable[[Path], None]]:
            detector = cls(seed=seed)
            detector.fit(train, switch)
            return detector, lambda path: detector.save(path, data_fingerprint=fingerprint)

        what = "the GAN" if kind == "gan" else "the classifier"
        return cached_model(cache / f"{kind}.pt", fingerprint, load, build, console, what)

    return make


def detector_specs(seed: int, console: Console) -> list[DetectorSpec]:
    return [
        DetectorSpec("ensemble", _fitted(EnsembleDetector())),
        DetectorSpec("gan", _cached("gan", seed, console)),
        DetectorSpec("classifier", _cached("classifier", seed, console)),
        DetectorSpec("bayes30", _fitted(BayesWindow(30))),
        DetectorSpec("bayes5", _fitted(BayesWindow(5))),
        *(
            DetectorSpec(s.value, _fitted(OnlineDetector(OnlineConfig(statistic=s))))
            for s in Statistic
        ),
    ]


def observations(samples: Sequence[Sample], noisy: bool, seed: int) -> list[Observed]:
    """What the online detectors and later predictions see after each sample's
    current frame: noisy in experiment III's test split, recorded otherwise."""
    if noisy:
        return noisy_observations(samples, seed)
    return [Observed.recorded(s) for s in samples]


class MemberPredictor(Protocol):
    """What the ensemble detector's members come from: the stacked SocialLstm,
    or a wrapper of it (the experiments' inferred-route table)."""

    def predict_members_samples(self, samples: Sequence[Sample]) -> EnsemblePrediction: ...


@dataclass(frozen=True, eq=False)
class DetectorResults:
    rows: list[dict[str, Any]]
    decisions: dict[str, dict[str, Decisions]]  # method -> split -> decisions
    splits: dict[str, SplitOutcome]
    label_threshold_m: float


@dataclass(frozen=True, eq=False)
class FittedDetectors:
    """Every detector fitted on the training split, with the label threshold
    (training e2e ADE mean + 2 std) that marks the switch cases of any split."""

    detectors: list[tuple[str, Detector]]
    label_threshold_m: float


def fit_detectors(
    data: ExperimentData,
    lstm: Predictor,
    ensemble: MemberPredictor,
    cache: Path,
    seed: int,
    log: Console | TextIO | None = sys.stderr,
) -> FittedDetectors:
    """Fit every detector on the training split (module docstring)."""
    console = Console.of(log)
    observed = observations(data.train, False, seed + 5)
    train = DetectorInputs(
        data.train,
        lstm.predict_samples(data.train),
        np.stack([o.target_xy_m for o in observed]),
        ensemble.predict_members_samples(data.train),
    )
    train_truth = np.stack([s.future_xy_m for s in data.train])
    threshold = switch_threshold_m(ade_m(train.e2e, train_truth))
    train_switch = switch_labels(train, threshold)
    console.say(f"switch cases: ADE > {threshold:.3f} m; train {train_switch.mean():.1%}")
    fitted = []
    for spec in detector_specs(seed, console):
        started = time.perf_counter()
        fitted.append((spec.name, spec.make(train, train_switch, cache)))
        console.say(f"{spec.name} fitted: {time.perf_counter() - started:.1f} s")
    return FittedDetectors(fitted, threshold)


def score_detectors(
    fitted: FittedDetectors,
    val: Sequence[Sample],
    test: Sequence[Sample],
    noisy_test: bool,
    lstm: Predictor,
    ensemble: MemberPredictor,
    planner: Predictor,
    seed: int,
    log: Console | TextIO | None = sys.stderr,
    plan_means: dict[str, np.ndarray] | None = None,
) -> DetectorResults:
    """Decide on the validation and test samples with the fitted detectors and
    score them (module docstring); the switch cases are the samples whose e2e
    ADE exceeds the training threshold. `plan_means` reuses the planner's
    predictions of the validation and test samples where already made."""
    console = Console.of(log)
    inputs: dict[str, DetectorInputs] = {}
    splits: dict[str, SplitOutcome] = {}
    for split, samples in (("val", val), ("test", test)):
        observed = observations(samples, noisy_test and split == "test", seed + 5)
        inputs[split] = DetectorInputs(
            samples,
            lstm.predict_samples(samples),
            np.stack([o.target_xy_m for o in observed]),
            ensemble.predict_members_samples(samples),
        )
        plan = (plan_means or {}).get(split)
        if plan is None:
            plan = np.asarray(planner.predict_samples(samples).mean_xy_m)
        splits[split] = SplitOutcome(
            samples,
            observed,
            np.stack([s.future_xy_m for s in samples]),
            inputs[split].e2e.mean_xy_m,
            plan,
            switch_labels(inputs[split], fitted.label_threshold_m),
            planner,
        )
    console.say(
        f"switch cases: ADE > {fitted.label_threshold_m:.3f} m; "
        + ", ".join(f"{k} {v.switch.mean():.1%}" for k, v in splits.items()),
    )
    decisions: dict[str, dict[str, Decisions]] = {}
    for name, detector in fitted.detectors:
        started = time.perf_counter()
        decisions[name] = {split: detector.decide(inputs[split]) for split in splits}
        console.say(f"{name}: {time.perf_counter() - started:.1f} s")
    combined = "+".join(COMBINATION)
    decisions[combined] = {
        split: combine_first([decisions[name][split] for name in COMBINATION]) for split in splits
    }
    decisions["oracle"] = {split: oracle_decisions(outcome) for split, outcome in splits.items()}
    rows = []
    for name, per_split in decisions.items():
        started = time.perf_counter()
        row = detector_row(name, per_split, splits)
        if name == "oracle":
            row.update({k: None for k in row if k.endswith("_acc")})
        rows.append(row)
        console.say(f"{name} rows: {time.perf_counter() - started:.1f} s")
    return DetectorResults(rows, decisions, splits, fitted.label_threshold_m)


def detector_results(
    data: ExperimentData,
    lstm: Predictor,
    ensemble: MemberPredictor,
    planner: Predictor,
    cache: Path,
    seed: int,
    log: Console | TextIO | None = sys.stderr,
    plan_means: dict[str, np.ndarray] | None = None,
) -> DetectorResults:
    """Fit every detector on the training split, decide on validation and test,
    and score them (module docstring): `fit_detectors` then `score_detectors`."""
    fitted = fit_detectors(data, lstm, ensemble, cache, seed, log)
    return score_detectors(
        fitted, data.val, data.test, data.noisy_test, lstm, ensemble, planner, seed, log, plan_means
    )
