"""Training the social LSTM by negative log-likelihood (paper, Appendix B).

Adam on minibatches in a seeded order, gradient-norm clipping, per-epoch
validation (NLL and ADE / FDE of the mean, metres), early stopping on the
validation ADE with patience; the returned model holds the weights of the best
validation epoch. Progress goes to an optional `TrainingProgress` (drawn as a
bar with ETA by service.console; predictors never print). For a fixed seed the
result is deterministic on CPU (same machine, same torch thread count): the
seed fixes the initialisation and the data order, torch's global RNG is
restored afterwards, and no other randomness is used.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Final, Protocol

import torch

from predictors.lstm.batch import AgentBatch, batch_from_samples
from predictors.lstm.social_lstm import LstmConfig, Normalisation, SocialLstm
from replay.samples import sample_fingerprint
from replay.types import Sample

EVAL_CHUNK: Final = 2048


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings. `QUICK_TRAIN` is the --quick preset.

    max_steps: a budget of optimiser steps (None: none). A run trains for
    `epochs(n)` epochs, max_epochs or the fewest that reach max_steps on n
    samples, so a small training split gets as many steps as a large one
    within the same time.

    torch_threads: torch's intra-op threads while training (restored afterwards),
    0 to leave torch's setting. One by default: this model's tensors are small,
    and on a busy 2-core machine two threads ran 4-6x slower than one.
    Determinism holds for a fixed seed and thread count.
    """

    max_epochs: int = 60
    patience_epochs: int = 8
    batch_size: int = 64
    learning_rate: float = 2e-3
    weight_decay: float = 0.0
    grad_clip_norm: float = 5.0
    min_improvement_m: float = 1e-3
    lr_decay_per_epoch: float = 0.95
    torch_threads: int = 1
    max_steps: int | None = None

    def __post_init__(self) -> None:
        for name in ("max_epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.patience_epochs < 1:
            raise ValueError(
                f"TrainConfig.patience_epochs must be >= 1, got {self.patience_epochs}"
            )
        for name in ("learning_rate", "grad_clip_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.weight_decay < 0 or self.min_improvement_m < 0:
            raise ValueError("TrainConfig.weight_decay and min_improvement_m must be >= 0")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"TrainConfig.max_steps must be >= 1 or None, got {self.max_steps}")
        if self.torch_threads < 0:
            raise ValueError(f"TrainConfig.torch_threads must be >= 0, got {self.torch_threads}")
        if not 0 < self.lr_decay_per_epoch <= 1:
            raise ValueError(
                f"TrainConfig.lr_decay_per_epoch must be in (0, 1], got {self.lr_decay_per_epoch}"
            )

    def batches_per_epoch(self, n_samples: int) -> int:
        return math.ceil(n_samples / self.batch_size)

    def epochs(self, n_samples: int) -> int:
        """The epochs a run on `n_samples` trains for at most (class docstring)."""
        if self.max_steps is None:
            return self.max_epochs
        return min(self.max_epochs, math.ceil(self.max_steps / self.batches_per_epoch(n_samples)))


DEFAULT_TRAIN: Final = TrainConfig()
# Small batches and a budget of 5 000 steps: about 95 s on the 2 569 samples of
# experiment I's quick split (AMD EPYC, one thread), where 25 epochs of 128 (500
# steps) left the model far from converged (validation ADE 0.79 m against
# 0.42 m) and below the planner.
QUICK_TRAIN: Final = TrainConfig(max_epochs=60, patience_epochs=8, batch_size=32, max_steps=5000)


@dataclass(frozen=True)
class EpochMetrics:
    """One epoch: mean training NLL per sample (nats, summed over the F steps),
    validation NLL, ADE and FDE of the mean (metres), wall time."""

    epoch: int
    train_nll: float
    val_nll: float
    val_ade_m: float
    val_fde_m: float
    seconds: float


@dataclass(frozen=True)
class TrainingMetrics:
    """The outcome of one training run; the `best_*` values are those of the
    epoch whose weights the model holds."""

    seed: int
    train_samples: int
    val_samples: int
    data_fingerprint: str
    epochs: tuple[EpochMetrics, ...]
    best_epoch: int
    stopped_early: bool
    seconds: float
    train_config: TrainConfig = DEFAULT_TRAIN

    @property
    def best(self) -> EpochMetrics:
        return self.epochs[self.best_epoch]

    @property
    def best_val_ade_m(self) -> float:
        return self.best.val_ade_m

    @property
    def best_val_fde_m(self) -> float:
        return self.best.val_fde_m

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, with the best epoch's validation metrics at the top level."""
        out = asdict(self)
        out["epochs"] = [asdict(e) for e in self.epochs]
        out.update(
            best_val_ade_m=self.best_val_ade_m,
            best_val_fde_m=self.best_val_fde_m,
            best_val_nll=self.best.val_nll,
        )
        return out


@dataclass(frozen=True)
class Evaluation:
    nll: float
    ade_m: float
    fde_m: float


def evaluate(model: SocialLstm, batch: AgentBatch) -> Evaluation:
    """Mean NLL per sample and ADE / FDE of the mean on a labelled batch (member 0
    for M = 1, the mixture mean for M > 1)."""
    if batch.future_m is None:
        raise ValueError("evaluate needs a batch with labels")
    nll_sum = ade_sum = fde_sum = 0.0
    with torch.inference_mode():
        for start in range(0, len(batch), EVAL_CHUNK):
            part = batch.select(slice(start, start + EVAL_CHUNK))
            assert part.future_m is not None
            out = model(part)
            nll_sum += float(out.nll(part.future_m).mean(0).sum())
            err = torch.linalg.vector_norm(out.mean_m.mean(0) - part.future_m, dim=-1)
            ade_sum += float(err.mean(1).sum())
            fde_sum += float(err[:, -1].sum())
    n = len(batch)
    return Evaluation(nll_sum / n, ade_sum / n, fde_sum / n)


class TrainingProgress(Protocol):
    """Where a training run reports, in this order: `start` once, `batch` after
    every optimiser step, `epoch` after every validation, `stop` once at the end
    (also when training raises). One object may report several runs in turn (an
    ensemble's members). service.console.Console.training() draws it."""

    def start(self, label: str, max_epochs: int, batches_per_epoch: int) -> None: ...

    def batch(self, epoch: int, done: int, total: int, mean_loss: float) -> None: ...

    def epoch(self, metrics: EpochMetrics, best: bool) -> None: ...

    def stop(self) -> None: ...


def train_lstm(
    train_samples: Sequence[Sample],
    val_samples: Sequence[Sample],
    config: LstmConfig | None = None,
    seed: int = 0,
    train_config: TrainConfig = DEFAULT_TRAIN,
    progress: TrainingProgress | None = None,
) -> tuple[SocialLstm, TrainingMetrics]:
    """Train one social LSTM on `train_samples`, early-stopped on `val_samples`.

    progress: where to report epochs and batches (None or False: nowhere).
    Returns the model (best validation epoch's weights, eval mode) and metrics.
    """
    config = config or LstmConfig()
    if not train_samples or not val_samples:
        raise ValueError("train_lstm needs training and validation samples")
    train_batch = batch_from_samples(train_samples, config.inputs)
    val_batch = batch_from_samples(val_samples, config.inputs)
    return train_lstm_on_batches(
        train_batch,
        val_batch,
        config,
        seed,
        train_config,
        progress,
        fingerprint=sample_fingerprint(train_samples),
    )


def train_lstm_on_batches(
    train_batch: AgentBatch,
    val_batch: AgentBatch,
    config: LstmConfig,
    seed: int,
    train_config: TrainConfig = DEFAULT_TRAIN,
    progress: TrainingProgress | None = None,
    fingerprint: str = "",
    normalisation: Normalisation | None = None,
    label: str = "lstm",
) -> tuple[SocialLstm, TrainingMetrics]:
    """`train_lstm` on prebuilt labelled batches (built with config.inputs), so
    that several runs (an ensemble's members) build them once. The
    normalisation is fitted on `train_batch` unless given."""
    if train_batch.future_m is None or val_batch.future_m is None:
        raise ValueError("training and validation batches need labels")
    if train_batch.future_m.shape[1] != config.future_frames:
        raise ValueError(
            f"labels have {train_batch.future_m.shape[1]} steps, config.future_frames is "
            f"{config.future_frames}"
        )
    tc = train_config
    norm = normalisation or Normalisation.fit(train_batch)
    # `or`: older callers pass False for "no progress"
    sink: TrainingProgress = progress or _Silent()
    sink.start(label, tc.epochs(len(train_batch)), tc.batches_per_epoch(len(train_batch)))
    start_time = time.perf_counter()
    previous_threads = torch.get_num_threads()
    if tc.torch_threads:
        torch.set_num_threads(tc.torch_threads)
    try:
        with torch.random.fork_rng(devices=[]):
            model, epochs, best_epoch = _fit(train_batch, val_batch, config, norm, seed, tc, sink)
    finally:
        torch.set_num_threads(previous_threads)
        sink.stop()
    result = TrainingMetrics(
        seed=seed,
        train_samples=len(train_batch),
        val_samples=len(val_batch),
        data_fingerprint=fingerprint,
        epochs=tuple(epochs),
        best_epoch=best_epoch,
        stopped_early=len(epochs) < tc.epochs(len(train_batch)),
        seconds=time.perf_counter() - start_time,
        train_config=tc,
    )
    return model, result


def _fit(
    train_batch: AgentBatch,
    val_batch: AgentBatch,
    config: LstmConfig,
    norm: Normalisation,
    seed: int,
    tc: TrainConfig,
    progress: TrainingProgress,
) -> tuple[SocialLstm, list[EpochMetrics], int]:
    """The training loop (inside the caller's forked RNG): returns the model with
    the best epoch's weights, every epoch's metrics and the best epoch."""
    torch.manual_seed(seed)
    model = SocialLstm(config, norm)
    generator = torch.Generator().manual_seed(seed)
    optimiser = torch.optim.Adam(
        model.parameters(), lr=tc.learning_rate, weight_decay=tc.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimiser, tc.lr_decay_per_epoch)
    epochs: list[EpochMetrics] = []
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    best_ade, best_epoch, stale = math.inf, 0, 0
    n = len(train_batch)
    n_batches = tc.batches_per_epoch(n)
    for epoch in range(tc.epochs(n)):
        t0 = time.perf_counter()
        model.train()
        order = torch.randperm(n, generator=generator).numpy()
        total = 0.0
        for j in range(n_batches):
            part = train_batch.select(order[j * tc.batch_size : (j + 1) * tc.batch_size])
            assert part.future_m is not None
            loss = model(part).nll(part.future_m).mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip_norm)
            optimiser.step()
            total += float(loss.detach()) * len(part)
            progress.batch(epoch, j + 1, n_batches, total / min((j + 1) * tc.batch_size, n))
        scheduler.step()
        model.eval()
        val = evaluate(model, val_batch)
        metrics = EpochMetrics(
            epoch, total / n, val.nll, val.ade_m, val.fde_m, time.perf_counter() - t0
        )
        epochs.append(metrics)
        improved = val.ade_m < best_ade - tc.min_improvement_m
        if improved or not math.isfinite(best_ade):
            best_ade, best_epoch, stale = val.ade_m, epoch, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
        progress.epoch(metrics, improved)
        if stale >= tc.patience_epochs:
            break
    model.load_state_dict(best_state)
    model.eval()
    return model, epochs, best_epoch


class _Silent:
    """A TrainingProgress that reports nowhere."""

    def start(self, label: str, max_epochs: int, batches_per_epoch: int) -> None:
        pass

    def batch(self, epoch: int, done: int, total: int, mean_loss: float) -> None:
        pass

    def epoch(self, metrics: EpochMetrics, best: bool) -> None:
        pass

    def stop(self) -> None:
        pass
