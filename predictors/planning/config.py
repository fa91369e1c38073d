"""Configuration and cost weights of the planning-based predictor (paper Appendix A).

The cost of a future xi of T steps is C(xi) = sum_k theta_k / scale_k * f_k(xi) with
the features named in FEATURE_NAMES (definitions in predictors/planning/features.py).
`CostWeights` holds theta (learned on features divided by a per-feature scale,
so that theta = 1 weighs every feature like the training data's typical value of
it), the scale, and the lateral std of the predictions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Final

import numpy as np

from predictors.planning.idm import IdmConfig
from replay.arrays import FloatArray
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES

FEATURE_NAMES: Final = ("speed", "idm_headway", "acceleration", "jerk", "safety", "goal")
SPEED, IDM_HEADWAY, ACCELERATION, JERK, SAFETY, GOAL = range(len(FEATURE_NAMES))
NUM_FEATURES: Final = len(FEATURE_NAMES)


class QpSolver(str, Enum):
    """cvxpy back ends for the planning QP. OSQP (ADMM) is the fast one for the
    stacked problem; Clarabel (interior point) is the accurate one."""

    OSQP = "OSQP"
    CLARABEL = "CLARABEL"


@dataclass(frozen=True)
class PlannerConfig:
    """How the planner builds, solves and falls back. Defaults run as they are.

    horizon_steps x dt_s: the predicted future (30 x 0.1 s). slots: agents per
    stacked QP; chunks with fewer than stack_min_agents agents are solved one at a
    time with the one-agent problem (a stacked solve costs about five single ones,
    padded slots included, in plan_bench). Solver limits: max_iter,
    time_limit_s (per solve, 0 = none: offline results must not depend on how
    loaded the machine is; the service sets one), eps (OSQP absolute and
    relative tolerance). stack_max_iter caps a stacked solve's iterations
    (at most max_iter): the stacked problem is separable, so it converges only
    once its hardest agent does, and a stack that has not converged by then is
    solved agent by agent instead. rescue_solver (None: none) solves an agent
    whose single solve failed before it falls back to the IDM roll-out.
    Scene: corridor_half_width_m (|d| on a path below which another agent counts as
    in that path's lane), lead_lag_gap_m (a neighbour with an agent directly ahead
    or behind within this gap is rolled out by IDM), idm_active_gap_ratio (the
    IDM-headway feature is on where the IDM roll-out's gap is below this multiple
    of s*), safety_gap_m + safety_headway_s * v (the bumper gap below which the
    safety hinge is active). Stop lines: an agent is released from a stop line once
    it has been within stop_zone_m before it at or below stopped_speed_mps (seen
    in its history, or a start from rest there before it: features.stop_to_respect).
    lateral_decay_s: the lateral offset decays as d0 * exp(-t / lateral_decay_s).
    history_fit_frames: frames of history fitted (quadratic in time) for v0, a0;
    max_abs_accel_mps2 clips that a0.
    """

    horizon_steps: int = FUTURE_FRAMES
    dt_s: float = FRAME_PERIOD_S
    slots: int = 20
    stack_min_agents: int = 5
    solver: QpSolver = QpSolver.OSQP
    max_iter: int = 4000
    stack_max_iter: int = 200
    rescue_solver: QpSolver | None = QpSolver.CLARABEL
    time_limit_s: float = 0.0
    eps: float = 1e-6
    corridor_half_width_m: float = 2.0
    lead_lag_gap_m: float = 30.0
    idm_active_gap_ratio: float = 2.0
    safety_gap_m: float = 2.0
    safety_headway_s: float = 0.5
    stop_zone_m: float = 3.0
    stopped_speed_mps: float = 0.5
    lateral_decay_s: float = 1.5
    history_fit_frames: int = 10
    max_abs_accel_mps2: float = 4.0
    idm: IdmConfig = field(default_factory=IdmConfig)

    def __post_init__(self) -> None:
        for name in ("horizon_steps", "slots", "stack_min_agents", "max_iter", "stack_max_iter"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"PlannerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.history_fit_frames < 2:
            raise ValueError(
                f"PlannerConfig.history_fit_frames must be >= 2, got {self.history_fit_frames}"
            )
        positive = (
            "dt_s",
            "eps",
            "corridor_half_width_m",
            "lead_lag_gap_m",
            "idm_active_gap_ratio",
            "lateral_decay_s",
            "max_abs_accel_mps2",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"PlannerConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("time_limit_s", "safety_gap_m", "safety_headway_s", "stop_zone_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PlannerConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.stopped_speed_mps >= 0:
            raise ValueError(
                f"PlannerConfig.stopped_speed_mps must be >= 0, got {self.stopped_speed_mps}"
            )
        if not isinstance(self.solver, QpSolver):
            raise ValueError(f"PlannerConfig.solver must be a QpSolver, got {self.solver!r}")
        if self.rescue_solver is not None and not isinstance(self.rescue_solver, QpSolver):
            raise ValueError(
                "PlannerConfig.rescue_solver must be a QpSolver or None, "
                f"got {self.rescue_solver!r}"
            )

    @property
    def times_s(self) -> FloatArray:
        """(T,) times of the predicted steps, dt .. T dt."""
        return self.dt_s * np.arange(1, self.horizon_steps + 1, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class CostWeights:
    """theta (K,) >= 0 weights of the scaled features f_k / feature_scale_k (K =
    len(FEATURE_NAMES), in that order); feature_scale (K,) > 0; lateral_std_m (T,)
    the std of the lateral offset about its predicted decay at each step.

    beta of the max-ent model is folded into theta's scale (beta = 1): the
    predictive distribution is P(xi) ~ exp(-C(xi)) with C as in the module docstring.
    """

    theta: FloatArray
    feature_scale: FloatArray
    lateral_std_m: FloatArray

    def __post_init__(self) -> None:
        k = NUM_FEATURES
        for name, shape in (("theta", (k,)), ("feature_scale", (k,))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(
                    f"CostWeights.{name} must be {shape}, got {np.shape(getattr(self, name))}"
                )
        if np.ndim(self.lateral_std_m) != 1:
            raise ValueError(
                f"CostWeights.lateral_std_m must be (T,), got {np.shape(self.lateral_std_m)}"
            )
        if not (np.all(np.isfinite(self.theta)) and np.all(self.theta >= 0)):
            raise ValueError(f"CostWeights.theta must be finite and >= 0, got {self.theta}")
        if not np.all(self.feature_scale > 0):
            raise ValueError(f"CostWeights.feature_scale must be > 0, got {self.feature_scale}")
        if not np.all(self.lateral_std_m > 0):
            raise ValueError(f"CostWeights.lateral_std_m must be > 0, got {self.lateral_std_m}")
        # speed, acceleration, jerk and goal terms each make the cost strictly convex
        if not np.sum(self.theta[[SPEED, ACCELERATION, JERK, GOAL]]) > 0:
            raise ValueError(
                "CostWeights.theta: one of speed, acceleration, jerk, goal must be > 0, "
                f"got {self.theta}"
            )

    @property
    def effective_theta(self) -> FloatArray:
        """(K,) the weights of the unscaled features: theta / feature_scale."""
        return self.theta / self.feature_scale

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CostWeights):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f), getattr(other, f))
            for f in ("theta", "feature_scale", "lateral_std_m")
        )

    __hash__ = None  # type: ignore[assignment]


# Hand-set weights, per unscaled feature unit, for a planner that runs before any
# IRL fit: (m/s)^-2, m^-2, (m/s^2)^-2, (m/s^3)^-2, m^-2, m^-2. Their ratios give the
# behaviour of the constructed cases in tests/test_planner.py; their absolute scale
# the predictive std (about 0.7 m along the path at 3 s on a free road).
DEFAULT_THETA: Final = (0.1, 0.2, 0.2, 0.005, 2.0, 0.05)
DEFAULT_LATERAL_STD_M: Final = 0.3


def default_weights(config: PlannerConfig | None = None) -> CostWeights:
    """The hand-set weights above, unit scales, DEFAULT_LATERAL_STD_M at every step."""
    steps = (config or PlannerConfig()).horizon_steps
    return CostWeights(
        theta=np.array(DEFAULT_THETA),
        feature_scale=np.ones(NUM_FEATURES),
        lateral_std_m=np.full(steps, DEFAULT_LATERAL_STD_M),
    )
