"""The end-to-end predictor: a social LSTM (paper, Appendix B).

Per target, in its local frame (predictors.lstm.batch; default: centred on the
target's current position, world axes, as the paper):

1. motion encoder, weights shared by the target and its neighbours: each
   agent's H-step history as per-step features (position relative to the
   agent's own last position / position_scale_m, step displacement /
   step_scale_m) -> Linear + ReLU -> LSTM; the hidden state after the last
   step encodes the agent's motion; a step that is not valid (a neighbour that
   entered late) leaves the LSTM state unchanged. For the target, "relative to
   its own last position" is exactly the paper's target-centred coordinates;
   for a neighbour its position relative to the target enters at pooling. In
   the default centred frame these features do not depend on the target, so
   the batch encodes each agent of a frame once (predictors.lstm.batch), which is
   what makes a 50-agent frame one small forward pass.
2. social pooling: for each neighbour, an MLP of (its current position
   relative to the target, its last step, its hidden state) -> ReLU, then a
   max over the neighbours (the Social-GAN form of social pooling: no grid,
   permutation invariant). Neighbours are those within
   BatchConfig.neighbour_radius_m (30 m) of the target, the nearest
   BatchConfig.max_neighbours (16); none -> zeros.
3. path encoder: the reference path ahead (P points every path_step_m) ->
   MLP.
4. head: [target hidden, pooled, path] -> MLP -> per future step t the
   Gaussian (mu_x, mu_y, sigma_x, sigma_y), sigma = softplus(.) *
   position_scale_m + min_std_m (the floor); with `correlated=True` a fifth
   output rho = 0.95 tanh(.) (an option; the default is the paper's 4 x L).

Loss: negative log-likelihood of the target's future, summed over the F steps
(paper: Loss = -sum_xi sum_t log P(x_t, y_t | mu^t, sigma^t)), averaged over
the batch.

The network has a leading member axis (predictors.lstm.stacked), so an ensemble of
M members runs in one forward pass; a single model is M = 1. There is no
dropout or batch norm: train and eval mode compute the same function, and
inference is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from predictors.lstm.batch import AgentBatch, BatchConfig, Frame, batch_from_samples
from predictors.lstm.stacked import StackedLinear, StackedLstm
from predictors.prediction import EnsemblePrediction, Prediction, Predictor, concat_predictions
from replay.types import FUTURE_FRAMES, HISTORY_FRAMES, Sample, Source

MOTION_FEATURES: Final = 4  # relative x, y; step dx, dy
NEIGHBOUR_FEATURES: Final = 4  # current x, y relative to the target; last step dx, dy
RHO_LIMIT: Final = 0.95
PREDICT_CHUNK: Final = 1024
LOG_2PI: Final = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class LstmConfig:
    """Architecture and inputs of the social LSTM. Defaults run and are the
    paper's form: the centred frame with world axes (not rotation invariant: the
    model sees absolute headings, as the paper's did; inputs.frame =
    Frame.PATH_ALIGNED is the rotation-invariant option) and independent
    per-axis Gaussians (correlated=True adds rho)."""

    inputs: BatchConfig = field(default_factory=BatchConfig)
    history_frames: int = HISTORY_FRAMES
    future_frames: int = FUTURE_FRAMES
    embedding_size: int = 32
    hidden_size: int = 64
    pooling_size: int = 64
    path_size: int = 64
    head_size: int = 128
    correlated: bool = False
    min_std_m: float = 0.05

    def __post_init__(self) -> None:
        if isinstance(self.inputs, dict):  # from a model file's JSON
            object.__setattr__(self, "inputs", BatchConfig(**self.inputs))
        if not isinstance(self.inputs, BatchConfig):
            raise TypeError(f"LstmConfig.inputs must be a BatchConfig, got {self.inputs!r}")
        if self.history_frames < 2:
            raise ValueError(f"LstmConfig.history_frames must be >= 2, got {self.history_frames}")
        for name in (
            "future_frames",
            "embedding_size",
            "hidden_size",
            "pooling_size",
            "path_size",
            "head_size",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"LstmConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.min_std_m > 0:
            raise ValueError(f"LstmConfig.min_std_m must be > 0, got {self.min_std_m}")

    @property
    def outputs_per_step(self) -> int:
        return 5 if self.correlated else 4


@dataclass(frozen=True)
class Normalisation:
    """Input and output scales, fitted on the training set (`fit`) and stored
    with the model: positions (inputs, path, outputs) are divided by
    position_scale_m, step displacements by step_scale_m."""

    position_scale_m: float = 10.0
    step_scale_m: float = 1.0

    def __post_init__(self) -> None:
        for name in ("position_scale_m", "step_scale_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"Normalisation.{name} must be finite and > 0, got {value}")

    @classmethod
    def fit(cls, batch: AgentBatch) -> Normalisation:
        """RMS of the labels' coordinates (at least 1 m) and of the target
        history's step displacements (at least 0.1 m)."""
        if batch.future_m is None:
            raise ValueError("Normalisation.fit needs a batch with labels")
        position = float(torch.sqrt(torch.mean(batch.future_m.double() ** 2)))
        steps = torch.diff(batch.target_history_m.double(), dim=1)
        step = float(torch.sqrt(torch.mean(steps**2)))
        return cls(position_scale_m=max(position, 1.0), step_scale_m=max(step, 0.1))


@dataclass(frozen=True, eq=False)
class GaussianTrajectories:
    """M members, B targets, F steps, local frame, metres (tensors).

    mean_m (M, B, F, 2); std_m (M, B, F, 2); rho (M, B, F) or None.
    """

    mean_m: torch.Tensor
    std_m: torch.Tensor
    rho: torch.Tensor | None

    def nll(self, future_m: torch.Tensor) -> torch.Tensor:
        """(M, B) negative log-likelihood (nats, positions in metres) of the
        (B, F, 2) local-frame future, summed over the F steps."""
        z = (future_m.unsqueeze(0) - self.mean_m) / self.std_m
        log_std = torch.log(self.std_m).sum(-1)
        if self.rho is None:
            per_step = 0.5 * (z**2).sum(-1) + log_std + LOG_2PI
        else:
            one_minus = 1.0 - self.rho**2
            quad = (z[..., 0] ** 2 - 2 * self.rho * z[..., 0] * z[..., 1] + z[..., 1] ** 2) / (
                one_minus
            )
            per_step = 0.5 * quad + log_std + 0.5 * torch.log(one_minus) + LOG_2PI
        return per_step.sum(-1)


def _motion_features(
    motion_m: torch.Tensor, valid: torch.Tensor, norm: Normalisation
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step features (R, H, 4) of (R, H, 2) motion rows (positions relative
    to the row's last valid position) with (R, H) validity, and each row's step
    displacement at its last valid frame (R, 2) (zero if the frame before it is
    not valid)."""
    h = valid.shape[1]
    last = (h - 1) - torch.argmax(valid.flip(1).to(torch.uint8), dim=1)
    step_ok = valid[:, 1:] & valid[:, :-1]
    step = torch.where(step_ok[..., None], motion_m[:, 1:] - motion_m[:, :-1], 0.0)
    step = torch.cat([torch.zeros_like(step[:, :1]), step], dim=1)
    feats = torch.cat([motion_m / norm.position_scale_m, step / norm.step_scale_m], dim=-1)
    return feats, step.gather(1, last[:, None, None].expand(-1, 1, 2)).squeeze(1)


class SocialLstm(nn.Module, Predictor):
    """The social LSTM of the module docstring, with M members (M = 1: one model).

    forward(batch) -> GaussianTrajectories in the batch's local frame;
    predict / predict_members / predict_samples -> world-frame predictions.
    """

    name = Source.E2E

    def __init__(
        self,
        config: LstmConfig | None = None,
        normalisation: Normalisation | None = None,
        members: int = 1,
    ) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"SocialLstm needs members >= 1, got {members}")
        self.config = config or LstmConfig()
        self.normalisation = normalisation or Normalisation()
        self.members = members
        c, m = self.config, members
        self.embed = StackedLinear(m, MOTION_FEATURES, c.embedding_size)
        self.encoder = StackedLstm(m, c.embedding_size, c.hidden_size)
        self.pool = StackedLinear(m, NEIGHBOUR_FEATURES + c.hidden_size, c.pooling_size)
        self.path_in = StackedLinear(m, 2 * c.inputs.path_points, c.path_size)
        self.path_out = StackedLinear(m, c.path_size, c.path_size)
        self.head_in = StackedLinear(m, c.hidden_size + c.pooling_size + c.path_size, c.head_size)
        self.head_out = StackedLinear(m, c.head_size, c.future_frames * c.outputs_per_step)

    def forward(self, batch: AgentBatch) -> GaussianTrajectories:
        self.check_batch(batch)
        return self.forward_tensors(
            batch.motion_m,
            batch.motion_valid,
            batch.target_row,
            batch.neighbour_row,
            batch.neighbour_mask,
            batch.neighbour_offset_m,
            batch.path_ahead_m,
        )

    def check_batch(self, batch: AgentBatch) -> None:
        """ValueError unless the batch has the model's history frames, frame and
        path points."""
        c = self.config
        if batch.history_frames != c.history_frames:
            raise ValueError(
                f"batch has {batch.history_frames} history frames, the model {c.history_frames}"
            )
        if batch.frame is not c.inputs.frame:
            raise ValueError(
                f"batch is in the {batch.frame.value} frame, the model expects "
                f"{c.inputs.frame.value}"
            )
        if batch.path_ahead_m.shape[1] != c.inputs.path_points:
            raise ValueError(
                f"batch has {batch.path_ahead_m.shape[1]} path points, "
                f"the model {c.inputs.path_points}"
            )

    def forward_tensors(
        self,
        motion_m: torch.Tensor,
        motion_valid: torch.Tensor,
        target_row: torch.Tensor,
        neighbour_row: torch.Tensor,
        neighbour_mask: torch.Tensor,
        neighbour_offset_m: torch.Tensor,
        path_ahead_m: torch.Tensor,
        static: bool = False,
    ) -> GaussianTrajectories:
        """`forward` of a checked batch's tensors (AgentBatch's fields of the same
        names). static=True runs the same operations whatever the inputs hold (no
        branch on their values: what tracing, ONNX export and compilation need),
        with the same outputs."""
        c, norm, m = self.config, self.normalisation, self.members
        b = target_row.shape[0]
        # Motion encoder over the batch's rows (each agent once in the centred frame).
        feats, last_step = _motion_features(motion_m, motion_valid, norm)
        emb = functional.relu(self.embed.shared(feats))
        hidden = self.encoder(emb, motion_valid, static)  # (M, R, Hd)
        target_hidden = hidden[:, target_row]  # (M, B, Hd)
        # Social pooling: MLP of (offset, last step, hidden) per neighbour, max over slots.
        nb_state = torch.cat(
            [
                neighbour_offset_m / norm.position_scale_m,
                last_step[neighbour_row] / norm.step_scale_m,
            ],
            dim=-1,
        )  # (B, K, 4)
        pool_in = torch.cat([nb_state.expand(m, -1, -1, -1), hidden[:, neighbour_row]], dim=-1)
        # Post-ReLU features are >= 0, so zeroing unused slots makes the max a masked
        # max with 0 where a target has no neighbour.
        mask = neighbour_mask[..., None]
        pooled = (functional.relu(self.pool(pool_in)) * mask).amax(dim=2)
        path = path_ahead_m.reshape(b, -1) / norm.position_scale_m
        path_code = functional.relu(self.path_out(functional.relu(self.path_in.shared(path))))
        z = torch.cat([target_hidden, pooled, path_code], dim=-1)
        out = self.head_out(functional.relu(self.head_in(z)))
        out = out.reshape(m, b, c.future_frames, c.outputs_per_step)
        mean = out[..., :2] * norm.position_scale_m
        std = functional.softplus(out[..., 2:4]) * norm.position_scale_m + c.min_std_m
        rho = RHO_LIMIT * torch.tanh(out[..., 4]) if c.correlated else None
        return GaussianTrajectories(mean, std, rho)

    # ---- world-frame predictions ----------------------------------------------

    def _run(self, batch: AgentBatch) -> GaussianTrajectories:
        with torch.inference_mode():
            return self(batch)

    def predict_members(self, batch: AgentBatch) -> EnsemblePrediction:
        """Every member's Gaussian per step, world frame, in one forward pass."""
        out = self._run(batch)
        mean_local = out.mean_m.double().numpy()  # (M, B, F, 2)
        std_local = out.std_m.double().numpy()
        rho_local = None if out.rho is None else out.rho.double().numpy()
        rot = batch.rotation  # (B, 2, 2)
        origin = batch.origin_xy_m[None, :, None]
        if self.config.inputs.frame is Frame.CENTRED:  # identity rotation
            mean, std, rho = mean_local + origin, std_local, rho_local
        else:
            mean = np.einsum("mbtj,bij->mbti", mean_local, rot) + origin
            cov = _covariance(std_local, rho_local)
            cov = np.einsum("bij,mbtjk,blk->mbtil", rot, cov, rot)
            std, rho = _std_rho(cov)
        return EnsemblePrediction(mean, std, rho, predictor=self.name)

    def predict(self, batch: AgentBatch) -> Prediction:
        """The prediction per target, world frame: the model's Gaussians for
        M = 1, the moment-matched mixture of the members' for M > 1."""
        members = self.predict_members(batch)
        return members.member(0) if self.members == 1 else members.mixture()

    def _sample_batches(self, samples: Sequence[Sample]) -> list[AgentBatch]:
        if not samples:
            raise ValueError("no samples to predict")
        return [
            batch_from_samples(samples[i : i + PREDICT_CHUNK], self.config.inputs, False)
            for i in range(0, len(samples), PREDICT_CHUNK)
        ]

    def predict_samples(self, samples: Sequence[Sample]) -> Prediction:
        """`predict` of each sample's target (row i = samples[i]), in chunks."""
        return concat_predictions([self.predict(b) for b in self._sample_batches(samples)])

    def predict_members_samples(self, samples: Sequence[Sample]) -> EnsemblePrediction:
        """`predict_members` of each sample's target (agent i = samples[i])."""
        parts = [self.predict_members(b) for b in self._sample_batches(samples)]
        rho = None if parts[0].rho is None else np.concatenate([p.rho for p in parts], axis=1)
        return EnsemblePrediction(
            np.concatenate([p.mean_xy_m for p in parts], axis=1),
            np.concatenate([p.std_xy_m for p in parts], axis=1),
            rho,
            self.name,
        )


def _covariance(std: np.ndarray, rho: np.ndarray | None) -> np.ndarray:
    """(..., 2, 2) from (..., 2) std and (...) rho."""
    sx, sy = std[..., 0], std[..., 1]
    cxy = np.zeros_like(sx) if rho is None else rho * sx * sy
    return np.stack([np.stack([sx**2, cxy], -1), np.stack([cxy, sy**2], -1)], -2)


def _std_rho(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 2) std and (...) rho of (..., 2, 2) covariances (rho clipped to +-0.999)."""
    std = np.sqrt(np.stack([cov[..., 0, 0], cov[..., 1, 1]], -1))
    rho = np.clip(cov[..., 0, 1] / (std[..., 0] * std[..., 1]), -0.999, 0.999)
    return std, rho


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
