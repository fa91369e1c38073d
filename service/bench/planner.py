"""Planner benchmarks: parametrised vs rebuilt cvxpy problem,
the stacked solve, and the IRL fit, measured in one run on this machine.

The agents are constructed in the run itself (seeded): a mix of free-road agents,
followers of a slower leader and agents approaching a stop line, on a curved
path. The IRL demonstrations are drawn from the max-ent Gaussian about the
max-ent distribution for known weights, as in tests/test_irl.py.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from statistics import median

import numpy as np

from predictors.planning.config import CostWeights, PlannerConfig, QpSolver, default_weights
from predictors.planning.features import FeatureTerms, PlanRequest, feature_terms
from predictors.planning.irl import Demonstrations, IrlConfig, fit_demonstrations, sample_about_plan
from predictors.planning.planner import PlanningPredictor
from predictors.planning.qp import PlanQp
from replay.geometry import ReferencePath

_PATH = ReferencePath.from_polyline(
    "bench",
    np.array([[0.0, 0.0], [120.0, 0.0], [200.0, 40.0], [240.0, 120.0]]),
    12.0,
    stop_s_m=(260.0,),
)


def bench_requests(count: int, seed: int = 0) -> list[PlanRequest]:
    """`count` agents: free road, behind a slower leader, or before the stop line."""
    rng = np.random.default_rng(seed)
    steps = np.arange(31, dtype=np.float64) * 0.1
    out = []
    for i in range(count):
        v0 = float(rng.uniform(3.0, 13.0))
        if i % 3 == 0:
            out.append(PlanRequest(_PATH, float(rng.uniform(20, 150)), 0.0, v0, 0.0, 4.5))
        elif i % 3 == 1:
            s0, lead_v = float(rng.uniform(20, 150)), max(v0 - float(rng.uniform(0, 4)), 0.0)
            lead = s0 + 4.5 + float(rng.uniform(2, 14)) + lead_v * steps
            out.append(
                PlanRequest(
                    _PATH,
                    s0,
                    0.0,
                    v0,
                    0.0,
                    4.5,
                    ahead_s_m=lead[None],
                    ahead_valid=np.ones((1, 31), bool),
                    ahead_length_m=np.array([4.5]),
                )
            )
        else:
            s0 = 260.0 - float(rng.uniform(8, 40))
            out.append(PlanRequest(_PATH, s0, 0.0, v0, 0.0, 4.5, stop_s_m=260.0))
    return out


def _per_agent_s(
    qp_for: PlanQp | Callable[[], PlanQp], terms: FeatureTerms, weights: CostWeights, repeats: int
) -> float:
    """Median over repeats of the mean wall time of one-agent solves."""
    rounds = []
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(len(terms)):
            qp = qp_for() if callable(qp_for) else qp_for
            qp.solve(terms.subset(np.arange(i, i + 1)), weights.effective_theta)
        rounds.append((time.perf_counter() - start) / len(terms))
    return median(rounds)


def demonstrations_from_planner(
    requests: list[PlanRequest], weights: CostWeights, config: PlannerConfig, seed: int = 0
) -> Demonstrations:
    """Futures drawn from the max-ent Gaussian about the planner's optimum
    (irl.sample_about_plan), for the agents whose optimum binds no constraint."""
    terms = feature_terms(requests, config)
    x_opt = PlanningPredictor(config, weights).solve(terms)[0]
    keep = np.flatnonzero(np.all(x_opt < terms.stop_bound_m - 1e-3, axis=1))
    terms, x_opt = terms.subset(keep), x_opt[keep]
    x = sample_about_plan(terms, x_opt, weights.effective_theta, np.random.default_rng(seed))
    return Demonstrations(terms, x, np.zeros_like(x))


def bench_planner(
    agents: int = 20, repeats: int = 10, irl_samples: int = 600, seed: int = 0
) -> dict[str, float]:
    """Seconds (and ratios) measured in one run:

    per_agent_parametrised_s   one agent, the DPP problem built once, re-solved
    per_agent_rebuilt_s        one agent, a new problem built (and compiled) per solve
    rebuild_speedup            their ratio
    per_agent_stacked_s        `agents` agents in one stacked solve, per agent (OSQP)
    per_agent_stacked_clarabel_s   the same with Clarabel
    irl_fit_s                  fit_demonstrations on irl_samples demonstrations
    irl_max_rel_error          max_k |theta_k fitted / true - 1| on those
    """
    config = PlannerConfig()
    weights = default_weights(config)
    requests = bench_requests(agents, seed)
    terms = feature_terms(requests, config)
    single = PlanQp(1, config)
    single.solve(terms.subset(np.arange(1)), weights.effective_theta)  # compile once
    parametrised = _per_agent_s(single, terms, weights, repeats)
    rebuilt = _per_agent_s(lambda: PlanQp(1, config), terms, weights, max(repeats // 5, 1))
    report = {
        "agents": float(agents),
        "per_agent_parametrised_s": parametrised,
        "per_agent_rebuilt_s": rebuilt,
        "rebuild_speedup": rebuilt / parametrised,
    }
    # a new batch of agents per stacked solve
    theta = weights.effective_theta
    batches = feature_terms(bench_requests(agents * (repeats + 1), seed + 2), config)
    for name, solver in (("", QpSolver.OSQP), ("_clarabel", QpSolver.CLARABEL)):
        stacked = PlanQp(agents, PlannerConfig(slots=agents, solver=solver))
        times = [
            stacked.solve(
                batches.subset(np.arange(i * agents, (i + 1) * agents)), theta
            ).solve_time_s
            for i in range(repeats + 1)
        ]
        report[f"per_agent_stacked{name}_s"] = median(times[1:]) / agents  # [0] compiles
    demos = demonstrations_from_planner(
        bench_requests(irl_samples, seed + 1), weights, config, seed
    )
    fit = fit_demonstrations(demos, IrlConfig(planner=config))
    report["irl_samples"] = float(len(demos))
    report["irl_fit_s"] = fit.fit_time_s
    report["irl_max_rel_error"] = float(
        np.max(np.abs(fit.weights.effective_theta / weights.effective_theta - 1.0))
    )
    return report
