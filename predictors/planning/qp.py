"""The planning QP in cvxpy: built once from Parameters (DPP), re-solved with new values.

S agents are stacked in one problem (fixed slots; unused ones padded). The
decision variable s_var (S, T) is the arc length each agent travels at steps
1..T (x of predictors/planning/features.py; x_0 = 0). Speed, acceleration and jerk
are its finite differences, carried as auxiliary variables tied to it by
equality constraints, one difference at a time, with the known v_0, a_0:

    dt v_1 = x_1,   dt v_t = x_t - x_{t-1}
    dt a_1 = v_1 - v_0,   dt a_t = v_t - v_{t-1}
    dt j_1 = a_1 - a_0,   dt j_t = a_t - a_{t-1}

so v = E x, a = E^2 x - e_1 v0 / dt, j = E^3 x - ... exactly as in the feature
definitions; the chained form has O(1) coefficients where E^3 has 1 / dt^3, and
OSQP needs about a third of the iterations on it. With w_ikt = theta_k / scale_k
* m_ikt and the features' targets b_ikt:

    minimise   sum_{i,t} w^v (v_it - b^v_it)^2 + w^a a_it^2 + w^j j_it^2 + w^g (x_it - b^g_it)^2
             + sum_{i,t} (r_it x_it + r_it c_it v_it - r_it b^idm_it)^2   r = sqrt(w^idm)
             + sum_{i,t} max(0, r_it x_it - r_it b^s_it)^2                r = sqrt(w^safety)
    subject to the differences above, v >= 0, x_it <= u_it (stop line)

with c the IDM row's slope; this is sum_k w_k f_k(x). Quadratic terms are written
w * square(var) - 2 (w b) * var (their constant dropped). Parameters, (S, T) unless
noted: `{speed,acceleration,jerk,goal}_weight_param` = w,
`{speed,goal}_linear_param` = w * b, `idm_headway_root_weight_param` = r,
`idm_headway_root_slope_param` = r * c, `idm_headway_offset_param` = r * b,
`safety_root_weight_param` = r, `safety_offset_param` = r * b,
`stop_bound_param` = u (NO_STOP_BOUND_M where there is no line),
`initial_speed_param`, `initial_accel_param` (S,). Every product is a parameter
times a parameter-free expression, so the problem is DPP: cvxpy compiles it
once and a solve only maps new parameter values into the solver's matrices.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Final

import cvxpy as cp
import numpy as np

from predictors.planning.config import (
    ACCELERATION,
    GOAL,
    IDM_HEADWAY,
    JERK,
    NUM_FEATURES,
    SAFETY,
    SPEED,
    PlannerConfig,
    QpSolver,
)
from predictors.planning.features import FeatureTerms
from replay.arrays import BoolArray, FloatArray

NO_STOP_BOUND_M: Final = 1e4  # finite stand-in for "no stop line": OSQP wants finite data
SOLVED: Final = ("optimal", "optimal_inaccurate")
_FEASIBILITY_TOL_M: Final = 1e-2
_PAD_WEIGHT: Final = 1.0


@dataclass(frozen=True, eq=False)
class QpResult:
    """x_m (n, T) the solution, NaN in rows with none; status the cvxpy status
    string ("solver_error: ..." when the solver raised); solve_time_s the wall time
    of `problem.solve` (parameter mapping included)."""

    x_m: FloatArray
    status: str
    solve_time_s: float

    @property
    def solved(self) -> BoolArray:
        """(n,) bool: the rows that hold a solution."""
        return np.all(np.isfinite(self.x_m), axis=1)


class PlanQp:
    """The stacked QP for `slots` agents (module docstring)."""

    def __init__(self, slots: int, config: PlannerConfig) -> None:
        steps, dt = config.horizon_steps, config.dt_s
        self.slots, self.steps, self.config = slots, steps, config
        shape = (slots, steps)
        self.s_var = cp.Variable(shape, name="s_var")
        self.v_var = cp.Variable(shape, name="v_var")
        self.a_var = cp.Variable(shape, name="a_var")
        self.j_var = cp.Variable(shape, name="j_var")
        self.initial_speed_param = cp.Parameter(slots, name="initial_speed_param")
        self.initial_accel_param = cp.Parameter(slots, name="initial_accel_param")
        s, v, a, j = self.s_var, self.v_var, self.a_var, self.j_var
        chain = [
            dt * v[:, 0] == s[:, 0],
            dt * v[:, 1:] == s[:, 1:] - s[:, :-1],
            dt * a[:, 0] == v[:, 0] - self.initial_speed_param,
            dt * a[:, 1:] == v[:, 1:] - v[:, :-1],
            dt * j[:, 0] == a[:, 0] - self.initial_accel_param,
            dt * j[:, 1:] == a[:, 1:] - a[:, :-1],
        ]
        variable = {SPEED: v, ACCELERATION: a, JERK: j, GOAL: s}
        names = {SPEED: "speed", ACCELERATION: "acceleration", JERK: "jerk", GOAL: "goal"}
        self.weight_param = {
            k: cp.Parameter(shape, nonneg=True, name=f"{names[k]}_weight_param") for k in variable
        }
        self.linear_param = {
            k: cp.Parameter(shape, name=f"{names[k]}_linear_param") for k in (SPEED, GOAL)
        }
        self.idm_root_weight_param = cp.Parameter(
            shape, nonneg=True, name="idm_headway_root_weight_param"
        )
        self.idm_root_slope_param = cp.Parameter(shape, name="idm_headway_root_slope_param")
        self.idm_offset_param = cp.Parameter(shape, name="idm_headway_offset_param")
        self.safety_root_weight_param = cp.Parameter(
            shape, nonneg=True, name="safety_root_weight_param"
        )
        self.safety_offset_param = cp.Parameter(shape, name="safety_offset_param")
        self.stop_bound_param = cp.Parameter(shape, name="stop_bound_param")
        headway = (
            cp.multiply(self.idm_root_weight_param, s)
            + cp.multiply(self.idm_root_slope_param, v)
            - self.idm_offset_param
        )
        hinge = cp.pos(cp.multiply(self.safety_root_weight_param, s) - self.safety_offset_param)
        objective = cp.sum_squares(headway) + cp.sum_squares(hinge)
        for k, var in variable.items():
            objective = objective + cp.sum(cp.multiply(self.weight_param[k], cp.square(var)))
            if k in self.linear_param:
                objective = objective - 2 * cp.sum(cp.multiply(self.linear_param[k], var))
        constraints = [*chain, v >= 0, s <= self.stop_bound_param]
        self.problem = cp.Problem(cp.Minimize(objective), constraints)

    def _solver_kwargs(self) -> dict[str, object]:
        c = self.config
        # a stacked solve stops at stack_max_iter (PlannerConfig: its agents are
        # then solved one at a time)
        max_iter = min(c.max_iter, c.stack_max_iter) if self.slots > 1 else c.max_iter
        kw: dict[str, object] = {"max_iter": max_iter}
        if c.time_limit_s > 0:
            kw["time_limit"] = c.time_limit_s
        if c.solver is QpSolver.OSQP:
            # Every solve sets OSQP up anew (warm_start=False), so that a plan is the
            # solution of its own problem whatever was solved before. With warm_start
            # cvxpy updates the workspace in place, sending only the vectors that
            # changed; when only the upper bounds u did (an agent re-planned with the
            # same v0 and a0 and another stop bound: a car waiting at a line that
            # is released), OSQP checks them against its stored, rescaled lower
            # bounds, refuses the update ("ERROR in osqp_update_data_vec: Problem
            # data validation") and cvxpy ignores the refusal: the solve used the
            # old stop line, and returned "optimal" (test_planner). Cost: none
            # measurable on a 20-agent stack (26.1 against 27.0 ms median), 4.4
            # against 3.6 ms for one agent (AMD EPYC, 2 cores).
            kw.update(
                warm_start=False,
                eps_abs=c.eps,
                eps_rel=c.eps,
                polishing=False,
                adaptive_rho_interval=25,
            )
        return kw

    def _set_parameters(self, terms: FeatureTerms, effective_theta: FloatArray) -> FloatArray:
        """Parameter values for n = len(terms) agents, the other slots padded (a
        well-posed problem whose solution is standing still); returns u (S, T)."""
        n, shape = len(terms), (self.slots, self.steps)
        w = np.zeros((self.slots, NUM_FEATURES, self.steps))
        b = np.zeros_like(w)
        w[n:, [SPEED, ACCELERATION, JERK, GOAL]] = _PAD_WEIGHT
        w[:n] = effective_theta[None, :, None] * terms.mask
        b[:n] = terms.target_m
        c, u = np.zeros(shape), np.full(shape, NO_STOP_BOUND_M)
        c[:n] = terms.slope_s
        u[:n] = np.minimum(terms.stop_bound_m, NO_STOP_BOUND_M)
        v0, a0 = np.zeros(self.slots), np.zeros(self.slots)
        v0[:n], a0[:n] = terms.v0_mps, terms.a0_mps2
        for k, param in self.weight_param.items():
            param.value = w[:, k]
        for k, param in self.linear_param.items():
            param.value = w[:, k] * b[:, k]
        root = np.sqrt(w[:, IDM_HEADWAY])
        self.idm_root_weight_param.value = root
        self.idm_root_slope_param.value = root * c
        self.idm_offset_param.value = root * b[:, IDM_HEADWAY]
        root = np.sqrt(w[:, SAFETY])
        self.safety_root_weight_param.value = root
        self.safety_offset_param.value = root * b[:, SAFETY]
        self.stop_bound_param.value = u
        self.initial_speed_param.value = v0
        self.initial_accel_param.value = a0
        return u

    def solve(self, terms: FeatureTerms, effective_theta: FloatArray) -> QpResult:
        """Plan the n <= slots agents of `terms` with weights effective_theta (K,) on
        the unscaled features. Returns x for the n agents."""
        n = len(terms)
        if not 0 < n <= self.slots or terms.target_m.shape[2] != self.steps:
            raise ValueError(
                f"PlanQp({self.slots}, T={self.steps}) cannot take {terms.target_m.shape}"
            )
        u = self._set_parameters(terms, effective_theta)
        start = time.perf_counter()
        try:
            with warnings.catch_warnings():  # "may be inaccurate": the status says so
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=self.config.solver.value, **self._solver_kwargs())
            status = str(self.problem.status)
        except (cp.SolverError, ArithmeticError, ValueError) as err:
            status = f"solver_error: {err}"
        elapsed = time.perf_counter() - start
        x = self.s_var.value
        if x is None or status not in SOLVED:
            return QpResult(np.full((n, self.steps), np.nan), status, elapsed)
        x = np.array(x[:n])
        # an inaccurate solution is kept only where it honours the constraints
        step = np.diff(x, axis=1, prepend=0.0)
        violated = np.any(step < -_FEASIBILITY_TOL_M, axis=1) | np.any(
            x > u[:n] + _FEASIBILITY_TOL_M, axis=1
        )
        if np.any(violated):
            x[violated] = np.nan
            status = "constraint_violation" if np.all(violated) else status
        return QpResult(x, status, elapsed)
