"""Maximum-entropy IRL of the planner's cost weights (paper eq. irl_formulation).

For a demonstration x (T,) (arc length travelled along the path, as the planner's
decision variable) the cost is C(x) = sum_k theta_k / scale_k f_k(x), with
f_k(x) = sum_t m_kt ((A_k x)_t - b_kt)^2 (predictors/planning/features.py). beta is folded
into theta (beta = 1), so theta's absolute size is learned too and sets the
predictive spread. C is quadratic, C(x) = x'Qx - 2q'x + c with

    Q = sum_k theta_k / scale_k A_k' diag(m_k) A_k,
    q = sum_k theta_k / scale_k A_k' diag(m_k) b_k,

so the partition function is a Gaussian integral and the max-ent likelihood
P(x) = exp(-C(x)) / int exp(-C) is exactly N(x; mu = Q^-1 q, (2Q)^-1):

    log P(x) = -(x - mu)' Q (x - mu) + 1/2 log det(2Q) - T/2 log(2 pi).

The safety hinge is the one non-quadratic term: its active set is fixed at the
demonstration (a Laplace approximation about it), so its quadratic counts where
the demonstration is within the safety distance. (Fixing it at the mode, the
planner's optimum, instead gave the same recovered weights within 1 % on
tests/test_irl.py's recovery data, at the cost of an active-set iteration per
evaluation.) The constraints (v >= 0, stop
line) are left out of the integral. theta = exp(phi) stays positive; phi is
fitted by L-BFGS-B (scipy; value and gradient by torch float64 autodiff) on the
mean log-likelihood plus a weak Gaussian prior on phi (std log_theta_prior_std
about log init_theta).
scale_k is the mean of f_k over the demonstrations (1 where a feature never
fires), so theta = 1 weighs each feature by its typical value.

Reference features (speed limits, goal, stop lines, IDM gaps, neighbours'
predicted s) come from each Sample through the planner's own iterative
predictions, neighbours planned with `neighbour_weights` (the defaults unless
given). Weights are saved as JSON with metadata; nothing is pickled.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Final

import numpy as np
import torch
from scipy.optimize import OptimizeResult, minimize

from predictors.planning.config import FEATURE_NAMES, CostWeights, PlannerConfig
from predictors.planning.features import FeatureTerms, feature_terms, lateral_offsets_m
from predictors.planning.planner import PlanningPredictor
from replay.arrays import FloatArray
from replay.files import atomic_write_text
from replay.samples import sample_fingerprint
from replay.types import Sample

WEIGHTS_FORMAT: Final = "hybrid-predict/planner-weights"
WEIGHTS_VERSION: Final = 1
MIN_LATERAL_STD_M: Final = 0.05


@dataclass(frozen=True)
class IrlConfig:
    """How theta is fitted. At most max_iter L-BFGS-B iterations, stopping once the
    objective (mean negative log-likelihood per sample plus prior) improves by less
    than tolerance relative to its size; the prior on log theta has std
    log_theta_prior_std about log init_theta."""

    planner: PlannerConfig = field(default_factory=PlannerConfig)
    max_iter: int = 100
    tolerance: float = 1e-7
    init_theta: float = 1.0
    log_theta_prior_std: float = 5.0
    min_feature_scale: float = 1e-9

    def __post_init__(self) -> None:
        if self.max_iter < 1:
            raise ValueError(f"IrlConfig.max_iter must be >= 1, got {self.max_iter}")
        for name in ("tolerance", "init_theta", "log_theta_prior_std", "min_feature_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IrlConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class Demonstrations:
    """N demonstrations: terms (their features' targets and masks), x_m (N, T) the
    arc length travelled, d_residual_m (N, T) the lateral offset less its predicted
    decay."""

    terms: FeatureTerms
    x_m: FloatArray
    d_residual_m: FloatArray

    def __len__(self) -> int:
        return int(self.x_m.shape[0])


@dataclass(frozen=True, eq=False)
class IrlResult:
    """weights (theta, feature_scale, lateral std); log_likelihood_trace (I + 1,) the
    mean log-likelihood per sample at the start and after each L-BFGS-B iteration; fit_time_s the
    optimisation, feature_time_s the reference features and neighbour predictions;
    data_fingerprint of the training samples."""

    weights: CostWeights
    log_likelihood_trace: FloatArray
    fit_time_s: float
    feature_time_s: float
    num_samples: int
    data_fingerprint: str
    config: IrlConfig

    @property
    def theta(self) -> FloatArray:
        return self.weights.theta

    @property
    def feature_scale(self) -> FloatArray:
        return self.weights.feature_scale

    @property
    def training_log_likelihood(self) -> float:
        """Mean log-likelihood per sample at the fitted theta."""
        return float(self.log_likelihood_trace[-1])

    def metadata(self) -> dict[str, object]:
        return {
            "irl_config": _jsonable(self.config),
            "data_fingerprint": self.data_fingerprint,
            "num_samples": self.num_samples,
            "training_log_likelihood": self.training_log_likelihood,
            "fit_time_s": self.fit_time_s,
            "feature_time_s": self.feature_time_s,
        }

    def save(self, path: Path) -> None:
        save_weights(path, self.weights, self.metadata())


# ---- data -----------------------------------------------------------------------


def demonstrations(
    samples: Sequence[Sample], config: PlannerConfig, neighbour_weights: CostWeights | None = None
) -> Demonstrations:
    """Each sample's target as a demonstration: its request (neighbours predicted
    by the planner with `neighbour_weights`), its future projected on its path."""
    predictor = PlanningPredictor(config, neighbour_weights)
    requests = predictor.requests(samples)
    terms = feature_terms(requests, config)
    steps = config.horizon_steps
    x = np.empty((len(samples), steps))
    d_res = np.empty((len(samples), steps))
    for i, (sample, request) in enumerate(zip(samples, requests)):
        if sample.future_xy_m.shape[0] != steps:
            raise ValueError(
                f"sample {sample.target}@{sample.frame_id}: {sample.future_xy_m.shape[0]} future "
                f"frames, the planner predicts {steps}"
            )
        track = np.concatenate([sample.history_xy_m, sample.future_xy_m])
        s, d = sample.reference_path.project_trajectory(track)
        h = sample.history_xy_m.shape[0]
        x[i] = s[h:] - request.s0_m
        d_res[i] = d[h:] - lateral_offsets_m(request.d0_m, config)
    return Demonstrations(terms, x, d_res)


# ---- likelihood ------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GaussianTerms:
    """The demonstrations' quadratic pieces, independent of theta, in torch float64,
    feature axis last so that theta enters by one matrix product: gram (N, T, T, K)
    A_k' diag(m_k) A_k, linear (N, T, K) A_k' diag(m_k) b_k (the hinge's mask at the
    demonstration), x (N, T), scale (K,)."""

    gram: torch.Tensor
    linear: torch.Tensor
    x: torch.Tensor
    scale: torch.Tensor

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, scale: FloatArray) -> GaussianTerms:
        terms = demos.terms
        mask = terms.laplace_mask(demos.x_m).astype(np.float64)
        ops = terms.full_operators()
        gram = np.einsum("nkti,nkt,nktj->nijk", ops, mask, ops, optimize=True)
        linear = np.einsum("nkti,nkt->nik", ops, mask * terms.target_m, optimize=True)
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
        return cls(t(gram), t(linear), t(demos.x_m), t(scale))


def log_likelihood(log_theta: torch.Tensor, data: GaussianTerms) -> torch.Tensor:
    """(N,) max-ent log-likelihood of each demonstration (module docstring) for
    theta = exp(log_theta) (K,) on the scaled features."""
    w = torch.exp(log_theta) / data.scale
    q_mat = data.gram @ w
    q_vec = data.linear @ w
    # solve/slogdet rather than cholesky: torch's batched cholesky backward is slow on CPU
    mu = torch.linalg.solve(q_mat, q_vec)
    r = (data.x - mu).unsqueeze(-1)
    quad = (r.transpose(-1, -2) @ q_mat @ r).reshape(-1)
    steps = data.x.shape[1]
    half_logdet_2q = 0.5 * (torch.linalg.slogdet(q_mat)[1] + steps * math.log(2.0))
    return -quad + half_logdet_2q - 0.5 * steps * math.log(2.0 * math.pi)


def sample_about_plan(
    terms: FeatureTerms, x_plan_m: FloatArray, effective_theta: FloatArray, rng: np.random.Generator
) -> FloatArray:
    """(N, T) one draw per agent from the max-ent Gaussian about its plan x_plan_m
    (N, T): N(x*, Lambda(x*)^-1), the hinge's active set at the plan (tests and the
    benchmark make demonstrations with it)."""
    chol = np.linalg.cholesky(terms.precision(effective_theta, x_plan_m))  # Lambda = L L'
    z = rng.standard_normal(x_plan_m.shape)
    return x_plan_m + np.linalg.solve(np.swapaxes(chol, 1, 2), z[..., None])[..., 0]


# ---- fitting ---------------------------------------------------------------------


def fit_irl(
    samples: Sequence[Sample],
    config: IrlConfig = IrlConfig(),
    neighbour_weights: CostWeights | None = None,
) -> IrlResult:
    """Fit theta on training samples (module docstring)."""
    if not samples:
        raise ValueError("fit_irl needs at least one sample")
    start = time.perf_counter()
    demos = demonstrations(samples, config.planner, neighbour_weights)
    feature_time = time.perf_counter() - start
    return fit_demonstrations(demos, config, sample_fingerprint(samples), feature_time)


def fit_demonstrations(
    demos: Demonstrations,
    config: IrlConfig = IrlConfig(),
    fingerprint: str = "",
    feature_time_s: float = 0.0,
) -> IrlResult:
    """Fit theta on demonstrations whose features are already built."""
    start = time.perf_counter()
    raw = demos.terms.features(demos.x_m).mean(axis=0)
    scale = np.where(raw > config.min_feature_scale, raw, 1.0)
    data = GaussianTerms.from_demonstrations(demos, scale)
    with _single_thread():
        phi, trace = _maximise(data, config)
    theta = np.exp(phi)
    lateral = np.maximum(np.sqrt(np.mean(demos.d_residual_m**2, axis=0)), MIN_LATERAL_STD_M)
    return IrlResult(
        weights=CostWeights(theta, scale, lateral),
        log_likelihood_trace=np.array(trace),
        fit_time_s=time.perf_counter() - start,
        feature_time_s=feature_time_s,
        num_samples=len(demos),
        data_fingerprint=fingerprint,
        config=config,
    )


@contextmanager
def _single_thread() -> Iterator[None]:
    """torch's intra-op threads slow the likelihood's small batched solves (3x on 2
    cores): run them on one, then restore the caller's setting."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _maximise(data: GaussianTerms, config: IrlConfig) -> tuple[FloatArray, list[float]]:
    """log theta at the maximum of the mean log-likelihood plus prior, and the trace."""
    n = data.x.shape[0]
    prior_mean = math.log(config.init_theta)
    mean_ll: dict[bytes, float] = {}  # mean log-likelihood at each evaluated phi

    def value_and_grad(phi_np: FloatArray) -> tuple[float, FloatArray]:
        phi = torch.tensor(phi_np, dtype=torch.float64, requires_grad=True)
        ll = log_likelihood(phi, data)
        prior = 0.5 * torch.sum((phi - prior_mean) ** 2) / config.log_theta_prior_std**2
        loss = -(ll.sum() - prior) / n
        (grad,) = torch.autograd.grad(loss, phi)
        mean_ll[phi_np.tobytes()] = float(ll.detach().mean())
        return float(loss.detach()), grad.numpy()

    phi0 = np.full(len(FEATURE_NAMES), prior_mean)
    value_and_grad(phi0)
    trace = [mean_ll[phi0.tobytes()]]

    def record(intermediate_result: OptimizeResult) -> None:
        key = np.asarray(intermediate_result.x, dtype=np.float64).tobytes()
        if key in mean_ll:
            trace.append(mean_ll[key])

    res = minimize(
        value_and_grad,
        phi0,
        jac=True,
        method="L-BFGS-B",
        callback=record,
        options={"maxiter": config.max_iter, "ftol": config.tolerance, "gtol": 1e-9},
    )
    if res.x.tobytes() not in mean_ll:
        value_and_grad(res.x)
    if trace[-1] != mean_ll[res.x.tobytes()]:
        trace.append(mean_ll[res.x.tobytes()])
    return res.x, trace


# ---- weights files ---------------------------------------------------------------


def _jsonable(obj: object) -> object:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def save_weights(
    path: Path, weights: CostWeights, metadata: Mapping[str, object] | None = None
) -> None:
    """Write weights as JSON: format, version, feature names, theta, feature_scale,
    lateral_std_m, and metadata (config, data fingerprint, training log-likelihood)."""
    doc = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "feature_names": list(FEATURE_NAMES),
        "theta": weights.theta.tolist(),
        "feature_scale": weights.feature_scale.tolist(),
        "lateral_std_m": weights.lateral_std_m.tolist(),
        "metadata": _jsonable(dict(metadata or {})),
    }
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")


def load_weights(path: Path) -> tuple[CostWeights, dict[str, object]]:
    """Read a weights file written by `save_weights`: (weights, metadata)."""
    doc = json.loads(Path(path).read_text())
    if not isinstance(doc, dict) or doc.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{path}: not a planner weights file (format {doc.get('format')!r})")
    if doc.get("version") != WEIGHTS_VERSION:
        raise ValueError(f"{path}: weights version {doc.get('version')!r}, want {WEIGHTS_VERSION}")
    if tuple(doc.get("feature_names", ())) != FEATURE_NAMES:
        raise ValueError(f"{path}: features {doc.get('feature_names')}, want {list(FEATURE_NAMES)}")
    weights = CostWeights(
        theta=np.asarray(doc["theta"], dtype=np.float64),
        feature_scale=np.asarray(doc["feature_scale"], dtype=np.float64),
        lateral_std_m=np.asarray(doc["lateral_std_m"], dtype=np.float64),
    )
    return weights, dict(doc.get("metadata", {}))
