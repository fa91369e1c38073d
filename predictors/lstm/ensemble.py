"""Ensembles of social LSTMs (paper, Ensemble Disagreement).

M members (5 by default) share the architecture, the training data and the
normalisation; each has its own seed, hence its own initialisation and data
order. Trained one after the other, or side by side on `workers` processes
(spawned; each member on one torch thread, so the weights are those of a run
in turn, bit for bit), they are then stacked into one SocialLstm
with `members = M`, whose forward pass evaluates all members at once
(predictors.lstm.stacked). `SocialLstm.predict_members` gives each member's
prediction and, from the members' most likely final positions, the
disagreement E = max(var x_F, var y_F) that the ensemble detector thresholds.
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import torch

from predictors.lstm.batch import AgentBatch, batch_from_samples
from predictors.lstm.social_lstm import LstmConfig, Normalisation, SocialLstm
from predictors.lstm.training import (
    DEFAULT_TRAIN,
    TrainConfig,
    TrainingMetrics,
    TrainingProgress,
    train_lstm_on_batches,
)
from predictors.processes import SPAWN
from replay.samples import sample_fingerprint
from replay.types import Sample

ENSEMBLE_MEMBERS: Final = 5


def member_seeds(seed: int, members: int) -> tuple[int, ...]:
    """Independent per-member seeds derived from one seed (numpy SeedSequence.spawn)."""
    children = np.random.SeedSequence(seed).spawn(members)
    return tuple(int(c.generate_state(1)[0]) for c in children)


def stack_members(models: Sequence[SocialLstm]) -> SocialLstm:
    """One SocialLstm evaluating `models` (same config and normalisation) as its
    members, in order; member j computes exactly what models[j] does."""
    if not models:
        raise ValueError("stack_members needs at least one model")
    first = models[0]
    for j, m in enumerate(models[1:], start=1):
        if m.config != first.config or m.normalisation != first.normalisation:
            raise ValueError(f"member {j} differs from member 0 in config or normalisation")
    stacked = SocialLstm(first.config, first.normalisation, sum(m.members for m in models))
    with torch.no_grad():
        for name, param in stacked.named_parameters():
            parts: list[torch.Tensor] = [dict(m.named_parameters())[name] for m in models]
            param.copy_(torch.cat(parts, dim=0))
    stacked.eval()
    return stacked


def unstack_members(model: SocialLstm) -> list[SocialLstm]:
    """The members of a stacked model as single-member models."""
    out = []
    for j in range(model.members):
        single = SocialLstm(model.config, model.normalisation, 1)
        with torch.no_grad():
            for name, param in single.named_parameters():
                param.copy_(dict(model.named_parameters())[name][j : j + 1])
        single.eval()
        out.append(single)
    return out


def train_ensemble(
    train_samples: Sequence[Sample],
    val_samples: Sequence[Sample],
    config: LstmConfig | None = None,
    seed: int = 0,
    members: int = ENSEMBLE_MEMBERS,
    train_config: TrainConfig = DEFAULT_TRAIN,
    progress: TrainingProgress | None = None,
) -> tuple[SocialLstm, list[TrainingMetrics]]:
    """Train `members` social LSTMs with seeds member_seeds(seed, members) on the
    same data (each early-stopped on `val_samples`) and stack them. Returns the
    stacked model and each member's metrics. `progress` reports every member's
    run in turn."""
    if members < 2:
        raise ValueError(f"an ensemble needs at least 2 members, got {members}")
    config = config or LstmConfig()
    if not train_samples or not val_samples:
        raise ValueError("train_ensemble needs training and validation samples")
    train_batch = batch_from_samples(train_samples, config.inputs)
    val_batch = batch_from_samples(val_samples, config.inputs)
    norm = Normalisation.fit(train_batch)
    fingerprint = sample_fingerprint(train_samples)
    runs = train_members(
        MemberRuns(
            train_batch,
            val_batch,
            config,
            member_seeds(seed, members),
            [f"ensemble {j + 1}/{members}" for j in range(members)],
            train_config,
            norm,
            fingerprint,
        ),
        progress=progress,
    )
    trained = [model for model, _ in runs]
    metrics = [m for _, m in runs]
    return stack_members(trained), metrics


@dataclass(frozen=True, eq=False)
class MemberRuns:
    """An ensemble's member runs: one per seed, each named by its label, on the
    same labelled batches, config, schedule, normalisation and data
    fingerprint."""

    train_batch: AgentBatch
    val_batch: AgentBatch
    config: LstmConfig
    seeds: Sequence[int]
    labels: Sequence[str]
    train_config: TrainConfig
    normalisation: Normalisation
    fingerprint: str

    def jobs(self) -> list[dict[str, Any]]:
        """train_lstm_on_batches' arguments per run, in seed order."""
        shared = {
            "train_batch": self.train_batch,
            "val_batch": self.val_batch,
            "config": self.config,
            "train_config": self.train_config,
            "fingerprint": self.fingerprint,
            "normalisation": self.normalisation,
        }
        pairs = zip(self.seeds, self.labels, strict=True)
        return [{**shared, "seed": seed, "label": label} for seed, label in pairs]


def train_members(
    runs: MemberRuns, workers: int = 1, progress: TrainingProgress | None = None
) -> list[tuple[SocialLstm, TrainingMetrics]]:
    """The runs' members (module docstring), in seed order. With workers > 1
    they train side by side on spawned processes and `progress` is not told
    their epochs (a process cannot report into it); with one, in turn."""
    if workers <= 1 or len(runs.seeds) <= 1:
        return [train_lstm_on_batches(**job, progress=progress) for job in runs.jobs()]
    with member_pool(min(workers, len(runs.seeds))) as pool:
        return [f.result() for f in submit_members(pool, runs)]


def member_pool(workers: int) -> ProcessPoolExecutor:
    """Processes to train members on (spawned: see predictors.processes)."""
    return ProcessPoolExecutor(workers, mp_context=SPAWN)


def submit_members(
    pool: Executor, runs: MemberRuns
) -> list[Future[tuple[SocialLstm, TrainingMetrics]]]:
    """The runs submitted to `pool` (a `member_pool`), one future per seed in
    seed order, so that they can train while the caller works."""
    return [pool.submit(_train_member, job) for job in runs.jobs()]


def stop_members(pool: ProcessPoolExecutor) -> None:
    """Stop a `member_pool` at once: members not started are cancelled and the
    running ones killed (for a run that ends before it wants them)."""
    processes = list((pool._processes or {}).values())  # no public way before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()


def _train_member(job: dict[str, Any]) -> tuple[SocialLstm, TrainingMetrics]:
    return train_lstm_on_batches(**job)
