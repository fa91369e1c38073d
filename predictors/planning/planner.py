"""The planning-based predictor (the paper's Appendix A).

Each agent's future is planned along its reference path: the decision variable
is x (T,), the arc length travelled at steps 1..T, and the prediction minimises
C(x) = sum_k w_k f_k(x) over the features of predictors/planning/features.py
(speed vs limit, IDM headway, acceleration^2, jerk^2, a squared-hinge safety
surrogate, goal) subject to v >= 0 and not passing a stop line the agent must
still stop at, by the parametrised cvxpy QP of predictors/planning/qp.py.

Outputs. Positions are path.point(s0 + x_t, d_t) with the lateral offset decaying
back to the path, d_t = d0 exp(-t / lateral_decay_s). Uncertainty is the max-ent
distribution P(x) ~ exp(-C(x)) (beta folded into theta): for the quadratic cost
(the hinge's active set fixed at the plan: a Laplace approximation) a Gaussian
with precision Lambda = Hessian of C; the std along the path is
sqrt(diag(Lambda^-1)) (the truncation by the constraints is ignored, so it is
conservative near a stop line); the lateral std is CostWeights.lateral_std_m
(fitted on training residuals of d by predictors/planning/irl.py). Both are rotated into
x/y by the path heading at each predicted point; the x/y correlation is dropped
(the wire carries per-axis stds).

Fallback. Where the solver fails (infeasible, numerical trouble, iteration or
time limit, or a solution that breaks a constraint) the agent's prediction is
its IDM roll-out along the path behind the nearest agent ahead and the stop
line, flagged PlanStatus.FALLBACK_IDM; `plan_samples` and `plan` never raise
for a solver failure. A stacked solve that fails, or does not converge within
PlannerConfig.stack_max_iter iterations, is retried agent by agent: the
stacked problem is separable, so one hard agent would otherwise take its 19
slot-mates down with it, or hold them to the iteration limit. An agent whose
own solve fails too is solved by PlannerConfig.rescue_solver (Clarabel,
interior point: slower, but it converges where OSQP's ADMM stalls) before the
IDM roll-out.

Entry points: `predict_samples(samples)` (the Predictor interface; its detailed
form `plan_samples` also gives arc lengths, statuses and solve times; the
neighbours are predicted first, predictors/planning/scene.py) and
`plan(requests)`, which takes PlanRequests (raw Frenet state, path, agents
ahead, stop line) from a caller that has no Samples (the streaming service).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Final

import numpy as np

from predictors.planning.config import (
    FEATURE_NAMES,
    CostWeights,
    PlannerConfig,
    QpSolver,
    default_weights,
)
from predictors.planning.features import (
    FeatureTerms,
    PlanRequest,
    feature_terms,
    lateral_offsets_m,
)
from predictors.planning.qp import PlanQp, QpResult
from predictors.planning.scene import target_requests
from predictors.prediction import Prediction, Predictor
from replay.arrays import FloatArray
from replay.types import Sample, Source

__all__ = [
    "FEATURE_NAMES",
    "CostWeights",
    "PlanPrediction",
    "PlanRequest",
    "PlanStatus",
    "PlannerConfig",
    "PlanningPredictor",
    "QpSolver",
    "default_weights",
]

MIN_STD_M: Final = 1e-3  # floor of a published planner std (PlanPrediction.prediction)


class PlanStatus(str, Enum):
    """How an agent's prediction was made: OPTIMAL, the QP's solution;
    OPTIMAL_INACCURATE, a solution the solver returned short of its tolerance that
    honours the constraints; FALLBACK_IDM, the solver failed and the prediction is
    the IDM roll-out along the path."""

    OPTIMAL = "optimal"
    OPTIMAL_INACCURATE = "optimal_inaccurate"
    FALLBACK_IDM = "fallback_idm"


@dataclass(frozen=True, eq=False)
class PlanPrediction:
    """Predictions of B agents over T steps.

    mean_xy_m (B, T, 2) world positions; std_xy_m (B, T, 2) per-axis stds; s_m (B, T)
    arc length on each agent's path; std_s_m (B, T) its std; status (B,);
    solver_status (B,) the solver's own word per agent (cvxpy status, or the
    error); solve_time_s the time spent in QP solves; total_time_s the whole call.
    """

    mean_xy_m: FloatArray
    std_xy_m: FloatArray
    s_m: FloatArray
    std_s_m: FloatArray
    status: tuple[PlanStatus, ...]
    solver_status: tuple[str, ...]
    solve_time_s: float
    total_time_s: float

    def __len__(self) -> int:
        return int(self.mean_xy_m.shape[0])

    def prediction(self) -> Prediction:
        """The plans as a Prediction, stds floored at MIN_STD_M (a plan pinned by
        its constraints can have a zero marginal std at a step)."""
        std_xy_m = np.maximum(self.std_xy_m, MIN_STD_M)
        return Prediction(self.mean_xy_m, std_xy_m, predictor=Source.PLAN)


class PlanningPredictor(Predictor):
    """Plans agents' futures with the learned cost (module docstring). The QPs (one
    of `config.slots` agents, one of a single agent) are built on first use and
    kept; cvxpy compiles each on its first solve (about a second for the stacked
    one), every later solve only maps new parameter values."""

    name = Source.PLAN

    def __init__(
        self, config: PlannerConfig | None = None, weights: CostWeights | None = None
    ) -> None:
        config = PlannerConfig() if config is None else config
        self.config = config
        self.weights = default_weights(config) if weights is None else weights
        if self.weights.lateral_std_m.shape != (config.horizon_steps,):
            raise ValueError(
                f"weights.lateral_std_m is {self.weights.lateral_std_m.shape}, "
                f"want ({config.horizon_steps},)"
            )

    @functools.cached_property
    def single_qp(self) -> PlanQp:
        return PlanQp(1, self.config)

    @functools.cached_property
    def stacked_qp(self) -> PlanQp:
        return PlanQp(self.config.slots, self.config) if self.config.slots > 1 else self.single_qp

    @functools.cached_property
    def rescue_qp(self) -> PlanQp | None:
        rescue = self.config.rescue_solver
        if rescue is None or rescue is self.config.solver:
            return None
        return PlanQp(1, dataclasses.replace(self.config, solver=rescue))

    # ---- public ---------------------------------------------------------------

    def predict_samples(self, samples: Sequence[Sample]) -> Prediction:
        """Each sample's target planned (`plan_samples`), as a Prediction."""
        plan = self.plan_samples(samples)
        return plan.prediction()

    def plan_samples(self, samples: Sequence[Sample]) -> PlanPrediction:
        """Plan each sample's target, its neighbours predicted first."""
        start = time.perf_counter()
        requests = self.requests(samples)
        out = self.plan(requests)
        return dataclasses.replace(out, total_time_s=time.perf_counter() - start)

    def requests(self, samples: Sequence[Sample]) -> list[PlanRequest]:
        """The targets' PlanRequests, neighbours predicted (predictors/planning/scene.py)."""
        return target_requests(samples, self.config, self._plan_x)

    def plan(self, requests: Sequence[PlanRequest]) -> PlanPrediction:
        """Plan each request (raw Frenet state on its path)."""
        start = time.perf_counter()
        terms = feature_terms(list(requests), self.config)
        x, status, solver_status, solve_time = self.solve(terms)
        std_s = self.std_along_path_m(terms, x)
        xy, std_xy = self._to_world(list(requests), x, std_s)
        s = np.array([r.s0_m for r in requests]).reshape(-1, 1) + x
        return PlanPrediction(
            mean_xy_m=xy,
            std_xy_m=std_xy,
            s_m=s,
            std_s_m=std_s,
            status=status,
            solver_status=solver_status,
            solve_time_s=solve_time,
            total_time_s=time.perf_counter() - start,
        )

    def solve(
        self, terms: FeatureTerms
    ) -> tuple[FloatArray, tuple[PlanStatus, ...], tuple[str, ...], float]:
        """Arc lengths travelled x (B, T), statuses, solver statuses and solve time for
        B agents' terms: chunks of `slots` solved stacked (or one by one when small),
        a failed stack retried one by one, a failed single solve retried by the
        rescue solver, failures replaced by the IDM roll-out."""
        b, steps = len(terms), self.config.horizon_steps
        x = np.full((b, steps), np.nan)
        solver_status = [""] * b
        solve_time = 0.0
        for lo in range(0, b, self.config.slots):
            pending = np.arange(lo, min(lo + self.config.slots, b))
            if len(pending) >= self.config.stack_min_agents and self.config.slots > 1:
                res = self._solve_rows(self.stacked_qp, pending, terms)
                solve_time += res.solve_time_s
                for i, row in zip(pending, res.x_m):
                    x[i], solver_status[i] = row, res.status
                pending = pending[~res.solved]
            for i in pending:
                for qp in (self.single_qp, self.rescue_qp):
                    if qp is None:
                        continue
                    res = self._solve_rows(qp, np.array([i]), terms)
                    solve_time += res.solve_time_s
                    x[i], solver_status[i] = res.x_m[0], res.status
                    if res.solved[0]:
                        break
        failed = ~np.all(np.isfinite(x), axis=1)
        x[failed] = terms.idm_s_m[failed]
        status = tuple(
            PlanStatus.FALLBACK_IDM
            if failed[i]
            else PlanStatus.OPTIMAL
            if solver_status[i] == "optimal"
            else PlanStatus.OPTIMAL_INACCURATE
            for i in range(b)
        )
        return x, status, tuple(solver_status), solve_time

    def std_along_path_m(self, terms: FeatureTerms, x_m: FloatArray) -> FloatArray:
        """(B, T) marginal std of the max-ent Gaussian along the path at plans x_m (B, T)."""
        if len(terms) == 0:
            return np.zeros((0, self.config.horizon_steps))
        precision = terms.precision(self.weights.effective_theta, x_m)
        cov = np.linalg.inv(precision)
        return np.sqrt(np.diagonal(cov, axis1=1, axis2=2))

    # ---- internals ------------------------------------------------------------

    def _plan_x(self, requests: list[PlanRequest]) -> FloatArray:
        return self.solve(feature_terms(requests, self.config))[0]

    def _solve_rows(self, qp: PlanQp, rows: np.ndarray, terms: FeatureTerms) -> QpResult:
        return qp.solve(terms.subset(rows), self.weights.effective_theta)

    def _to_world(
        self, requests: list[PlanRequest], x_m: FloatArray, std_s_m: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        b, steps = x_m.shape
        xy = np.empty((b, steps, 2))
        std = np.empty((b, steps, 2))
        sd2 = self.weights.lateral_std_m**2
        for i, r in enumerate(requests):
            s = r.s0_m + x_m[i]
            xy[i] = r.path.point(s, lateral_offsets_m(r.d0_m, self.config))
            heading = r.path.heading_rad(s)
            c2, s2 = np.cos(heading) ** 2, np.sin(heading) ** 2
            ss2 = std_s_m[i] ** 2
            std[i, :, 0] = np.sqrt(c2 * ss2 + s2 * sd2)
            std[i, :, 1] = np.sqrt(s2 * ss2 + c2 * sd2)
        return xy, std
