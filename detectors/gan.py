"""The GAN detector (paper, "Generative Modeling of the Training Distribution",
fig. GAN_model): a generator of target histories trained against a
discriminator of histories on the training histories only; at test time the
discriminator's "fake" logit is the score, and "fake" means switch.

Inputs. Only the target's H-frame history h, as the paper does (not the scene),
in the target's local frame with +x along its current heading
(features.LocalFrame.HEADING, the default). Why that frame: the discriminator is
meant to notice *unusual motion* (too fast, too sharp a turn, hard braking,
jitter); in world axes most of a history's variation is its direction of
travel, which on a roundabout or a set of maps covers the whole circle, and the
discriminator spends its capacity on direction. Rotated to the heading,
in-distribution histories form one compact family (forward motion of varying
speed, acceleration and curvature) and what is left to notice is the motion
itself. On tests/motion_samples.py data (random headings) the heading frame
separated tight turns from held-out normal histories with AUC 1.0 and hard
braking with 0.90-0.96, the world-axes frame with 0.82-0.90 and 0.68-0.79.
`frame` selects CENTRED (world axes; directions never seen in training then
count as unusual too) or PATH_ALIGNED instead.

Networks (small MLPs; the history is only 10 x 2 numbers).
- Generator: noise z ~ N(0, I) (noise_size) -> MLP -> the H-1 step
  displacements, in units standardised on the training steps; the history is
  their reverse cumulative sum, so it ends at the origin like a real one.
- Discriminator: features of a history = its H-1 positions before the origin
  and its H-1 velocities (step / FRAME_PERIOD_S), standardised per feature with
  the training mean and std (kept in the model), -> MLP -> one logit, large =
  "real". The same feature function sees real and generated histories.

Training: the standard non-saturating GAN loss (D: BCE on real vs fake;
G: -log D(G(z))), Adam (beta1 = 0.5), one D step and one G step per
minibatch of real histories, a fixed number of epochs, no early stopping.

The fake class. A discriminator trained to equilibrium says ~0.5 wherever
the generator matches the data and is *unconstrained* where neither real nor
generated histories lie, which is exactly where out-of-distribution inputs
are. Measured with the plain GAN: histories at 20-30 m/s (training 2-14 m/s)
scored as *more* real than held-out normal ones (AUC 0.1), because D's trend
inside the data ("faster looks real") extrapolates. So a share
`background_share` of every fake batch is drawn from a wide reference
distribution of histories instead of the generator: standardised steps from a
Gaussian with the training steps' correlation, `background_spread` times as
wide. D then estimates p_data / (p_data + (1 - b) p_G + b p_background): about
constant where the generator covers the data, "fake" where only the wide
reference reaches. Both parts matter: with the reference alone (no generated
fakes) hard braking went undetected (AUC 0.5), since the reference is too
coarse to mark subtle shape changes; with the generator alone fast motion went
undetected. Only training histories are used (their mean, std, correlation).

Stability, what this module chose:
- one-sided label smoothing (real target 0.9, fake 0);
- spectral normalisation of every discriminator layer (Lipschitz D: bounded
  logits, a smooth score away from the data). Without it D is sharper on the
  synthetic families above, but on the generated quick-preset data its score
  ranked the constant-velocity predictor's failures *below* normal samples
  (AUC 0.2, against 0.5-0.6 with it);
- the score is the discriminator averaged over training (an exponential moving
  average of its weights, `ema_decay`) rather than its last state, which damps
  the oscillation of adversarial training;
- a generator whose initial outputs are wider than the data (`initial_spread`),
  so that early fakes surround the real histories rather than sit at their mean;
- small networks and a fixed, short schedule.
The losses settle within a few epochs and then stay flat (D(real) ~0.49,
D(fake) ~0.41 with the reference in the fake class).
Deterministic on CPU for a fixed seed and thread count (seeded initialisation,
data order and noise; torch's global RNG is restored afterwards).

Threshold: base.false_alarm_threshold over the training histories' scores.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np
import torch
from torch import nn
from torch.nn import functional
from torch.nn.utils.parametrizations import spectral_norm

from detectors.base import Decisions, DetectorInputs, at_prediction_time, false_alarm_threshold
from detectors.features import (
    LocalFrame,
    TorchThreads,
    check_fitted,
    fit_scale,
    local_histories,
    mark_loaded,
    parse_frame,
    progress_line,
    progress_stream,
    read_detector_file,
    save_detector,
    score_in_chunks,
)
from predictors.lstm.model_io import check_state_dict
from replay.arrays import BoolArray, FloatArray
from replay.samples import sample_fingerprint
from replay.types import FRAME_PERIOD_S, HISTORY_FRAMES

FILE_FORMAT: Final = "hybrid-predict/gan-detector"


@dataclass(frozen=True)
class GanConfig:
    """Architecture and training of the GAN detector (module docstring).

    epochs: fixed number of passes over the training histories;
    real_label: one-sided label smoothing (1.0 for none);
    initial_spread: scale of the generator's initial outputs in standardised
    units (1 = as wide as the data);
    ema_decay: per-step decay of the discriminator's weight average used for
    scoring (0 = the last weights);
    background_share: share of each fake batch drawn from the wide reference
    (0 = the plain GAN); background_spread: its width relative to the data;
    position_floor_m / velocity_floor_mps: smallest feature scales;
    epochs = 20 is sized for the quick experiment's 8000 training samples
    (about 1300 optimisation steps); use more on much smaller sets;
    torch_threads: torch's intra-op threads while training and scoring
    (restored afterwards), 0 to leave torch's setting.
    """

    frame: LocalFrame = LocalFrame.HEADING
    history_frames: int = HISTORY_FRAMES
    noise_size: int = 16
    generator_size: int = 64
    discriminator_size: int = 64
    epochs: int = 20
    batch_size: int = 128
    learning_rate: float = 1e-3
    beta1: float = 0.5
    real_label: float = 0.9
    spectral_norm: bool = True
    initial_spread: float = 3.0
    ema_decay: float = 0.99
    background_share: float = 0.25
    background_spread: float = 3.0
    position_floor_m: float = 0.05
    velocity_floor_mps: float = 0.1
    torch_threads: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", parse_frame(self.frame, "GanConfig.frame"))
        if self.history_frames < 3:
            raise ValueError(f"GanConfig.history_frames must be >= 3, got {self.history_frames}")
        for name in ("noise_size", "generator_size", "discriminator_size", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"GanConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "learning_rate",
            "initial_spread",
            "background_spread",
            "position_floor_m",
            "velocity_floor_mps",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"GanConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.beta1 < 1 or not 0 <= self.ema_decay < 1:
            raise ValueError("GanConfig.beta1 and ema_decay must lie in [0, 1)")
        if not 0 <= self.background_share < 1:
            raise ValueError(
                f"GanConfig.background_share must lie in [0, 1), got {self.background_share}"
            )
        if not 0.5 < self.real_label <= 1:
            raise ValueError(f"GanConfig.real_label must lie in (0.5, 1], got {self.real_label}")
        if self.torch_threads < 0:
            raise ValueError(f"GanConfig.torch_threads must be >= 0, got {self.torch_threads}")

    @property
    def feature_size(self) -> int:
        return 4 * (self.history_frames - 1)


def history_features(history_m: torch.Tensor) -> torch.Tensor:
    """(B, 4 (H-1)) unstandardised discriminator features of (B, H, 2) local
    histories: the H-1 positions before the origin, then the H-1 velocities."""
    velocity = (history_m[:, 1:] - history_m[:, :-1]) / FRAME_PERIOD_S
    return torch.cat([history_m[:, :-1].flatten(1), velocity.flatten(1)], dim=1)


class Generator(nn.Module):
    """noise (B, noise_size) -> (B, H, 2) local history ending at the origin."""

    step_mean: torch.Tensor
    step_std: torch.Tensor

    def __init__(self, config: GanConfig) -> None:
        super().__init__()
        self.config = config
        steps = config.history_frames - 1
        width = config.generator_size
        self.net = nn.Sequential(
            nn.Linear(config.noise_size, width),
            nn.LeakyReLU(0.2),
            nn.Linear(width, width),
            nn.LeakyReLU(0.2),
            nn.Linear(width, 2 * steps),
        )
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        with torch.no_grad():  # wider than the data at first (module docstring)
            nn.init.normal_(last.weight, 0.0, config.initial_spread / math.sqrt(width))
            last.bias.zero_()
        self.register_buffer("step_mean", torch.zeros(steps, 2))
        self.register_buffer("step_std", torch.ones(steps, 2))

    def forward(self, noise: torch.Tensor) -> torch.Tensor:
        return self.history(self.net(noise).view(len(noise), -1, 2))

    def history(self, standard_steps: torch.Tensor) -> torch.Tensor:
        """(B, H, 2) histories of (B, H-1, 2) standardised step displacements."""
        steps = standard_steps * self.step_std + self.step_mean
        # positions relative to the last one: p_k = -(step_k + ... + step_{H-2})
        before = -torch.flip(torch.cumsum(torch.flip(steps, [1]), 1), [1])
        return torch.cat([before, torch.zeros_like(steps[:, :1])], dim=1)


class Discriminator(nn.Module):
    """(B, H, 2) local histories -> (B,) logit, large = real."""

    feature_mean: torch.Tensor
    feature_std: torch.Tensor

    def __init__(self, config: GanConfig) -> None:
        super().__init__()
        width = config.discriminator_size
        layers: list[nn.Module] = []
        sizes = [config.feature_size, width, width, 1]
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            linear = nn.Linear(a, b)
            layers.append(spectral_norm(linear) if config.spectral_norm else linear)
            if i < len(sizes) - 2:
                layers.append(nn.LeakyReLU(0.2))
        self.net = nn.Sequential(*layers)
        self.register_buffer("feature_mean", torch.zeros(config.feature_size))
        self.register_buffer("feature_std", torch.ones(config.feature_size))

    def forward(self, history_m: torch.Tensor) -> torch.Tensor:
        x = (history_features(history_m) - self.feature_mean) / self.feature_std
        return self.net(x).squeeze(-1)


@dataclass(frozen=True)
class GanEpoch:
    """One epoch's means: discriminator and generator losses, D's probability of
    "real" on real histories and on the fake batches (generated plus the wide
    reference), wall time."""

    epoch: int
    d_loss: float
    g_loss: float
    d_real: float
    d_fake: float
    seconds: float


@dataclass
class GanReport:
    """What fitting did: epochs, seconds, samples, the threshold and the
    training score spread."""

    seed: int = 0
    train_samples: int = 0
    epochs: list[GanEpoch] = field(default_factory=list)
    seconds: float = 0.0
    threshold: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "train_samples": self.train_samples,
            "epochs": [e.__dict__ for e in self.epochs],
            "seconds": self.seconds,
            "threshold": self.threshold,
        }


class GanDetector:
    """Discriminator "fake" logit as the score (module docstring)."""

    name = "gan"

    def __init__(
        self, config: GanConfig | None = None, seed: int = 0, progress: bool | TextIO = False
    ) -> None:
        self.config = config or GanConfig()
        self.seed = seed
        self.progress = progress
        self.generator = Generator(self.config)
        self.discriminator = Discriminator(self.config)
        self.threshold = math.nan
        self.report = GanReport(seed=seed)
        self.fitted = False
        self.data_fingerprint = ""

    # ---- inputs -----------------------------------------------------------

    def histories(self, inputs: DetectorInputs) -> torch.Tensor:
        """(B, H, 2) float32 local histories of the inputs' targets."""
        xy = local_histories(
            inputs.samples, self.config.frame, "GanDetector", self.config.history_frames
        )
        return torch.from_numpy(xy.astype(np.float32))

    # ---- fit --------------------------------------------------------------

    def fit(self, train: DetectorInputs, switch: BoolArray) -> None:
        """Train the GAN on every training history, then set the threshold from
        the training scores and `switch` (base.false_alarm_threshold)."""
        sw = np.asarray(switch)
        if sw.shape != (len(train),) or sw.dtype != np.bool_:
            raise ValueError(
                f"GanDetector.fit: switch must be a ({len(train)},) bool array, "
                f"got {sw.dtype} {sw.shape}"
            )
        history = self.histories(train)
        if len(history) < 2 or sw.all():
            raise ValueError(
                f"GanDetector.fit needs at least 2 training samples, some of them good, got "
                f"{len(history)} ({int(sw.sum())} switch cases)"
            )
        start = time.perf_counter()
        with TorchThreads(self.config.torch_threads), torch.random.fork_rng(devices=[]):
            self._train(history)
        self.threshold = false_alarm_threshold(self._score(history), sw)
        self.data_fingerprint = sample_fingerprint(train.samples)
        self.fitted = True
        self.report.train_samples = len(history)
        self.report.seconds = time.perf_counter() - start
        self.report.threshold = self.threshold
        progress_line(
            progress_stream(self.progress),
            f"gan fitted on {len(history)} histories in {self.report.seconds:.1f} s, "
            f"threshold {self.threshold:.3f}",
        )

    def _train(self, history: torch.Tensor) -> None:
        cfg = self.config
        torch.manual_seed(self.seed)
        self.generator = gen = Generator(cfg)
        self.discriminator = disc = Discriminator(cfg)
        steps = (history[:, 1:] - history[:, :-1]).double().numpy().reshape(len(history), -1)
        step_mean, step_std = fit_scale(steps, cfg.position_floor_m * FRAME_PERIOD_S)
        gen.step_mean.copy_(torch.from_numpy(step_mean.reshape(-1, 2)))
        gen.step_std.copy_(torch.from_numpy(step_std.reshape(-1, 2)))
        chol = torch.from_numpy(_background_factor((steps - step_mean) / step_std))
        h1 = cfg.history_frames - 1
        floors = np.r_[
            np.full(2 * h1, cfg.position_floor_m), np.full(2 * h1, cfg.velocity_floor_mps)
        ]
        mean, std = fit_scale(history_features(history).double().numpy())
        disc.feature_mean.copy_(torch.from_numpy(mean))
        disc.feature_std.copy_(torch.from_numpy(np.maximum(std, floors)))
        ema = copy.deepcopy(disc)
        for p in ema.parameters():
            p.requires_grad_(False)

        generator = torch.Generator().manual_seed(self.seed)
        opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.learning_rate, betas=(cfg.beta1, 0.999))
        opt_g = torch.optim.Adam(gen.parameters(), lr=cfg.learning_rate, betas=(cfg.beta1, 0.999))
        stream = progress_stream(self.progress)
        n = len(history)
        n_batches = math.ceil(n / cfg.batch_size)
        self.report.epochs = []
        gen.train()
        disc.train()
        for epoch in range(cfg.epochs):
            t0 = time.perf_counter()
            order = torch.randperm(n, generator=generator)
            sums = np.zeros(4)
            for j in range(n_batches):
                real = history[order[j * cfg.batch_size : (j + 1) * cfg.batch_size]]
                b = len(real)
                noise = torch.randn(b, cfg.noise_size, generator=generator)
                fake = gen(noise)
                real_logit = disc(real)
                shown = fake.detach()
                k = int(round(cfg.background_share * b))
                if k:
                    z = torch.randn(k, chol.shape[0], generator=generator) @ chol.T
                    wide = gen.history(cfg.background_spread * z.view(k, -1, 2))
                    shown = torch.cat([shown[: b - k], wide])
                fake_logit = disc(shown)
                d_loss = functional.binary_cross_entropy_with_logits(
                    real_logit, torch.full_like(real_logit, cfg.real_label)
                ) + functional.binary_cross_entropy_with_logits(
                    fake_logit, torch.zeros_like(fake_logit)
                )
                opt_d.zero_grad(set_to_none=True)
                d_loss.backward()
                opt_d.step()
                g_logit = disc(fake)
                g_loss = functional.softplus(-g_logit).mean()  # non-saturating: -log D(G(z))
                opt_g.zero_grad(set_to_none=True)
                g_loss.backward()
                opt_g.step()
                _ema_update(ema, disc, cfg.ema_decay)
                sums += b * np.array(
                    [
                        float(d_loss.detach()),
                        float(g_loss.detach()),
                        float(torch.sigmoid(real_logit.detach()).mean()),
                        float(torch.sigmoid(fake_logit.detach()).mean()),
                    ]
                )
            d_loss_m, g_loss_m, d_real, d_fake = (sums / n).tolist()
            m = GanEpoch(epoch, d_loss_m, g_loss_m, d_real, d_fake, time.perf_counter() - t0)
            self.report.epochs.append(m)
            progress_line(
                stream,
                f"gan epoch {epoch + 1}/{cfg.epochs} d loss {m.d_loss:.3f} g loss {m.g_loss:.3f} "
                f"D(real) {m.d_real:.3f} D(fake) {m.d_fake:.3f} ({m.seconds:.1f} s)",
            )
        if cfg.ema_decay > 0:
            if cfg.spectral_norm:  # power iterations for the averaged weights' own norm
                ema.train()
                with torch.no_grad():
                    for _ in range(20):
                        ema(history[: cfg.batch_size])
            disc = ema
        self.discriminator = disc
        self.generator.eval()
        self.discriminator.eval()

    # ---- decide -----------------------------------------------------------

    def _score(self, history: torch.Tensor) -> FloatArray:
        self.discriminator.eval()
        return score_in_chunks(
            lambda rows: -self.discriminator(rows), history, self.config.torch_threads
        )

    def score(self, inputs: DetectorInputs) -> FloatArray:
        """(B,) the discriminator's "fake" logit of each target's history."""
        check_fitted(self)
        return self._score(self.histories(inputs))

    def decide(self, inputs: DetectorInputs) -> Decisions:
        return at_prediction_time(self.score(inputs), self.threshold)

    def sample_histories(self, n: int, seed: int = 0) -> FloatArray:
        """(n, H, 2) generated local histories (for inspection)."""
        check_fitted(self)
        noise = torch.randn(
            n, self.config.noise_size, generator=torch.Generator().manual_seed(seed)
        )
        with torch.inference_mode():
            return self.generator(noise).double().numpy()

    # ---- files ------------------------------------------------------------

    def _state_dict(self) -> dict[str, torch.Tensor]:
        """Both networks' weights, keyed "generator.*" and "discriminator.*"."""
        state = {f"generator.{k}": v for k, v in self.generator.state_dict().items()}
        state |= {f"discriminator.{k}": v for k, v in self.discriminator.state_dict().items()}
        return state

    def save(self, path: Path | str, data_fingerprint: str | None = None) -> None:
        """Weights and metadata (config, threshold, training report, the training
        data's fingerprint: `data_fingerprint` if given, else that of the
        samples `fit` saw) atomically (features.save_detector)."""
        save_detector(self, path, FILE_FORMAT, self._state_dict(), data_fingerprint)

    @classmethod
    def load(cls, path: Path | str) -> GanDetector:
        """A fitted detector from a file written by `save` (ModelFileError if the
        file does not fit this code)."""
        file = read_detector_file(path, FILE_FORMAT, GanConfig)
        det = cls(file.config, seed=file.seed)
        check_state_dict(file.source, file.state, det._state_dict())
        state = file.state
        det.generator.load_state_dict(
            {k[len("generator.") :]: v for k, v in state.items() if k.startswith("generator.")}
        )
        det.discriminator.load_state_dict(
            {
                k[len("discriminator.") :]: v
                for k, v in state.items()
                if k.startswith("discriminator.")
            }
        )
        det.generator.eval()
        det.discriminator.eval()
        mark_loaded(det, file)
        report = file.report
        det.report = GanReport(
            seed=det.seed,
            train_samples=int(report.get("train_samples", 0)),
            epochs=[GanEpoch(**e) for e in report.get("epochs", [])],
            seconds=float(report.get("seconds", 0.0)),
            threshold=det.threshold,
        )
        return det


def _ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    """ema <- decay ema + (1 - decay) model, parameters and buffers (spectral
    norm's power-iteration vectors are copied, not averaged)."""
    with torch.no_grad():
        for e, p in zip(ema.parameters(), model.parameters()):
            e.mul_(decay).add_(p.detach(), alpha=1.0 - decay)
        for eb, b in zip(ema.buffers(), model.buffers()):
            eb.copy_(b)


def _background_factor(standard_steps: FloatArray) -> FloatArray:
    """(D, D) float32 Cholesky factor of the correlation of the (N, D)
    standardised training steps (a small ridge keeps it positive definite)."""
    d = standard_steps.shape[1]
    corr = np.corrcoef(standard_steps, rowvar=False) if len(standard_steps) > 2 else np.eye(d)
    corr = np.nan_to_num(np.atleast_2d(corr)) + 1e-3 * np.eye(d)
    return np.linalg.cholesky(corr).astype(np.float32)
