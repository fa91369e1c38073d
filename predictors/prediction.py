"""The prediction type every predictor returns, and the displacement metrics.

A prediction is, per agent and future step, a Gaussian over the world position:
mean, per-axis standard deviation and the x-y correlation (zero unless a model
predicts it). World frame, metres, float64: absolute map coordinates of a few
kilometres need more than float32's seven digits to keep millimetres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from replay.arrays import FloatArray
from replay.types import Sample

LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True, eq=False)
class Prediction:
    """B agents, F future steps (FRAME_PERIOD_S apart, the first one frame after
    the current frame).

    mean_xy_m (B, F, 2) world position; std_xy_m (B, F, 2) per-axis standard
    deviation (> 0); rho (B, F) correlation of x and y in (-1, 1), or None for
    independent axes. `predictor` names what made it (for logs and tables).
    """

    mean_xy_m: FloatArray
    std_xy_m: FloatArray
    rho: FloatArray | None = None
    predictor: str = ""

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean_xy_m, dtype=np.float64)
        std = np.asarray(self.std_xy_m, dtype=np.float64)
        object.__setattr__(self, "mean_xy_m", mean)
        object.__setattr__(self, "std_xy_m", std)
        if mean.ndim != 3 or mean.shape[-1] != 2:
            raise ValueError(f"Prediction.mean_xy_m must be (B, F, 2), got {mean.shape}")
        if std.shape != mean.shape:
            raise ValueError(f"Prediction.std_xy_m has shape {std.shape}, want {mean.shape}")
        if not np.all(std > 0):
            raise ValueError("Prediction.std_xy_m must be > 0 everywhere")
        if self.rho is not None:
            rho = np.asarray(self.rho, dtype=np.float64)
            object.__setattr__(self, "rho", rho)
            if rho.shape != mean.shape[:2]:
                raise ValueError(f"Prediction.rho has shape {rho.shape}, want {mean.shape[:2]}")
            if not np.all(np.abs(rho) < 1):
                raise ValueError("Prediction.rho must lie in (-1, 1)")

    def __len__(self) -> int:
        return int(self.mean_xy_m.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Prediction):
            return NotImplemented
        same_rho = (self.rho is None and other.rho is None) or (
            self.rho is not None and other.rho is not None and np.array_equal(self.rho, other.rho)
        )
        return (
            self.predictor == other.predictor
            and np.array_equal(self.mean_xy_m, other.mean_xy_m)
            and np.array_equal(self.std_xy_m, other.std_xy_m)
            and same_rho
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def steps(self) -> int:
        return int(self.mean_xy_m.shape[1])

    @property
    def final_xy_m(self) -> FloatArray:
        """(B, 2) mean position at the last step."""
        return self.mean_xy_m[:, -1]

    @property
    def correlation(self) -> FloatArray:
        """(B, F) rho, zeros where the prediction has none."""
        return np.zeros(self.mean_xy_m.shape[:2]) if self.rho is None else self.rho

    def covariance_m2(self) -> FloatArray:
        """(B, F, 2, 2) covariance of each step's position."""
        sx, sy = self.std_xy_m[..., 0], self.std_xy_m[..., 1]
        cxy = self.correlation * sx * sy
        return np.stack([np.stack([sx**2, cxy], -1), np.stack([cxy, sy**2], -1)], -2)

    def log_density(self, truth_xy_m: FloatArray) -> FloatArray:
        """(B, F) log density (1/m^2, natural log) of the (B, F', 2) observed
        positions under each step's Gaussian, F' <= F: a prefix of the future may
        be scored (the online detector sees the first m steps)."""
        truth = np.asarray(truth_xy_m, dtype=np.float64)
        if truth.ndim != 3 or truth.shape[0] != len(self) or truth.shape[1] > self.steps:
            raise ValueError(
                f"truth must be (B={len(self)}, F'<={self.steps}, 2), got {truth.shape}"
            )
        n = truth.shape[1]
        z = (truth - self.mean_xy_m[:, :n]) / self.std_xy_m[:, :n]
        rho = self.correlation[:, :n]
        one_minus = 1.0 - rho**2
        quad = (z[..., 0] ** 2 - 2 * rho * z[..., 0] * z[..., 1] + z[..., 1] ** 2) / one_minus
        log_det = 2 * np.log(self.std_xy_m[:, :n]).sum(-1) + np.log(one_minus)
        return -0.5 * (quad + log_det) - LOG_2PI

    def select(self, index: slice | Sequence[int] | np.ndarray) -> Prediction:
        """The prediction of a subset of agents (rows of every array)."""
        return Prediction(
            self.mean_xy_m[index],
            self.std_xy_m[index],
            None if self.rho is None else self.rho[index],
            self.predictor,
        )


def concat_predictions(predictions: Sequence[Prediction]) -> Prediction:
    """Stack predictions of disjoint agent sets (same predictor, same F) along B."""
    if not predictions:
        raise ValueError("concat_predictions needs at least one prediction")
    any_rho = any(p.rho is not None for p in predictions)
    return Prediction(
        np.concatenate([p.mean_xy_m for p in predictions]),
        np.concatenate([p.std_xy_m for p in predictions]),
        np.concatenate([p.correlation for p in predictions]) if any_rho else None,
        predictions[0].predictor,
    )


class Predictor(Protocol):
    """The one interface of the three predictors (the social LSTM, the planner
    and the constant-velocity Kalman filter), which each subclass explicitly:
    predict each sample's target from its history, scene and reference path.
    The service's online forms take what it has instead of Samples
    (SocialLstm.predict(batch), PlanningPredictor.plan(requests),
    CvKalman.predict(state)) and return the same Prediction."""

    name: str

    def predict_samples(self, samples: Sequence[Sample]) -> Prediction:
        """The prediction of each sample's target, one row per sample, world frame."""
        ...


def _mean_of(pred: Prediction | FloatArray) -> FloatArray:
    return pred.mean_xy_m if isinstance(pred, Prediction) else np.asarray(pred, dtype=np.float64)


def displacement_m(pred: Prediction | FloatArray, truth_xy_m: FloatArray) -> FloatArray:
    """(B, F) Euclidean distance between the predicted mean and the (B, F, 2) truth."""
    mean = _mean_of(pred)
    truth = np.asarray(truth_xy_m, dtype=np.float64)
    if mean.shape != truth.shape or mean.ndim != 3:
        raise ValueError(f"prediction {mean.shape} and truth {truth.shape} must both be (B, F, 2)")
    return np.hypot(*(mean - truth).transpose(2, 0, 1))


def ade_m(pred: Prediction | FloatArray, truth_xy_m: FloatArray) -> FloatArray:
    """(B,) average displacement error of the mean over the F steps."""
    return displacement_m(pred, truth_xy_m).mean(axis=1)


def fde_m(pred: Prediction | FloatArray, truth_xy_m: FloatArray) -> FloatArray:
    """(B,) final displacement error of the mean (the last step)."""
    return displacement_m(pred, truth_xy_m)[:, -1]


def disagreement_m2(final_xy_m: FloatArray) -> FloatArray:
    """(B,) ensemble disagreement E = max(var x_F, var y_F) (paper, Ensemble
    Disagreement) of the members' (M, B, 2) most likely final positions; the
    variance over the M members is the population variance (ddof = 0)."""
    final = np.asarray(final_xy_m, dtype=np.float64)
    if final.ndim != 3 or final.shape[-1] != 2:
        raise ValueError(f"final_xy_m must be (M, B, 2), got {final.shape}")
    return final.var(axis=0).max(axis=-1)


@dataclass(frozen=True, eq=False)
class EnsemblePrediction:
    """M members' predictions of the same B agents, F steps, world frame.

    mean_xy_m (M, B, F, 2); std_xy_m (M, B, F, 2); rho (M, B, F) or None.
    """

    mean_xy_m: FloatArray
    std_xy_m: FloatArray
    rho: FloatArray | None = None
    predictor: str = ""

    def __post_init__(self) -> None:
        if self.mean_xy_m.ndim != 4 or self.mean_xy_m.shape[-1] != 2:
            raise ValueError(f"mean_xy_m must be (M, B, F, 2), got {self.mean_xy_m.shape}")
        if self.std_xy_m.shape != self.mean_xy_m.shape:
            raise ValueError(f"std_xy_m has shape {self.std_xy_m.shape}")
        if self.rho is not None and self.rho.shape != self.mean_xy_m.shape[:3]:
            raise ValueError(f"rho has shape {self.rho.shape}")

    @property
    def members(self) -> int:
        return int(self.mean_xy_m.shape[0])

    def __len__(self) -> int:
        return int(self.mean_xy_m.shape[1])

    @property
    def final_xy_m(self) -> FloatArray:
        """(M, B, 2) each member's most likely final position (its mean at step F)."""
        return self.mean_xy_m[:, :, -1]

    @property
    def disagreement_m2(self) -> FloatArray:
        """(B,) max(var x_F, var y_F) over the members (see `disagreement_m2`)."""
        return disagreement_m2(self.final_xy_m)

    def member(self, j: int) -> Prediction:
        return Prediction(
            self.mean_xy_m[j],
            self.std_xy_m[j],
            None if self.rho is None else self.rho[j],
            self.predictor if self.members == 1 else f"{self.predictor}[{j}]",
        )

    def mixture(self) -> Prediction:
        """The equal-weight mixture of the members, moment-matched per step:
        mean = average mean, covariance = average (Sigma_j + mu_j mu_j^T) - mean
        mean^T (Lakshminarayanan et al. 2017)."""
        mu = self.mean_xy_m
        sx, sy = self.std_xy_m[..., 0], self.std_xy_m[..., 1]
        rho = np.zeros_like(sx) if self.rho is None else self.rho
        mean = mu.mean(axis=0)
        dev = mu - mean[None]
        var_x = (sx**2 + dev[..., 0] ** 2).mean(axis=0)
        var_y = (sy**2 + dev[..., 1] ** 2).mean(axis=0)
        cov_xy = (rho * sx * sy + dev[..., 0] * dev[..., 1]).mean(axis=0)
        std = np.sqrt(np.stack([var_x, var_y], -1))
        mix_rho = np.clip(cov_xy / (std[..., 0] * std[..., 1]), -0.999, 0.999)
        return Prediction(mean, std, mix_rho, predictor=self.predictor)
