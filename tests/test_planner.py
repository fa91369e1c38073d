"""The planning-based predictor: constructed cases, DPP, fallback, shapes."""

import dataclasses

import numpy as np
import pytest
from plan_cases import (
    CAR_LENGTH_M,
    CURVED,
    LIMIT_MPS,
    PARALLEL,
    STRAIGHT,
    Mover,
    make_sample,
    speeds_mps,
)

from predictors.planning.config import (
    SAFETY,
    CostWeights,
    PlannerConfig,
    QpSolver,
    default_weights,
)
from predictors.planning.features import PlanRequest, feature_terms
from predictors.planning.idm import IdmConfig, desired_gap_m, idm_rollout
from predictors.planning.planner import PlanningPredictor, PlanStatus
from predictors.planning.qp import SOLVED, PlanQp
from predictors.planning.scene import NeighbourModel, neighbour_models
from replay.geometry import ReferencePath
from service.bench.planner import bench_planner, bench_requests

STOP_S_M = 108.0
STOP_PATH = ReferencePath.from_polyline(
    "stop", np.array([[0.0, 0.0], [400.0, 0.0]]), LIMIT_MPS, stop_s_m=(STOP_S_M,)
)
DT = 0.1


@pytest.fixture(scope="module")
def predictor() -> PlanningPredictor:
    return PlanningPredictor()


# ---- the problem -------------------------------------------------------------------


@pytest.mark.parametrize("slots", [1, 20])
def test_problem_is_dpp_and_names_its_objects(slots: int) -> None:
    qp = PlanQp(slots, PlannerConfig())
    assert qp.problem.is_dpp()
    assert all(p.name().endswith("_param") for p in qp.problem.parameters())
    assert {v.name() for v in qp.problem.variables()} == {"s_var", "v_var", "a_var", "j_var"}
    assert qp.s_var.shape == (slots, 30)


def test_qp_optimum_is_the_mean_of_the_max_ent_gaussian(predictor: PlanningPredictor) -> None:
    """With no constraint binding, the QP's optimum solves the Gaussian's normal
    equations Q x = q built independently from the feature terms."""
    lead = 30.0 + 5.0 * DT * np.arange(31)
    requests = [
        PlanRequest(STRAIGHT, 10.0, 0.0, 6.0, 0.5),
        PlanRequest(
            STRAIGHT,
            10.0,
            0.0,
            8.0,
            0.0,
            CAR_LENGTH_M,
            ahead_s_m=lead[None],
            ahead_valid=np.ones((1, 31), bool),
            ahead_length_m=np.array([CAR_LENGTH_M]),
        ),
    ]
    out = predictor.plan(requests)
    assert out.status == (PlanStatus.OPTIMAL, PlanStatus.OPTIMAL)
    terms = feature_terms(requests, predictor.config)
    x = out.s_m - 10.0
    w = predictor.weights.effective_theta[None, :, None] * terms.laplace_mask(x)
    ops = terms.full_operators()
    q_mat = np.einsum("bkti,bkt,bktj->bij", ops, w, ops)
    q_vec = np.einsum("bkti,bkt->bi", ops, w * terms.target_m)
    assert terms.mask[1, SAFETY].any()  # the follower's hinge is in play
    np.testing.assert_allclose(x, np.linalg.solve(q_mat, q_vec[..., None])[..., 0], atol=0.03)


# ---- constructed cases ---------------------------------------------------------------

FREE_ROAD = {"below_limit": 6.0, "above_limit": 13.5, "at_rest": 0.0}


@pytest.mark.parametrize("v0", FREE_ROAD.values(), ids=list(FREE_ROAD))
def test_free_road_agent_converges_to_the_speed_limit(
    predictor: PlanningPredictor, v0: float
) -> None:
    out = predictor.plan_samples([make_sample(Mover(STRAIGHT, 50.0, v0))])
    assert out.status == (PlanStatus.OPTIMAL,)
    v = speeds_mps(50.0, out.s_m[0])
    gap = np.abs(v - LIMIT_MPS)
    assert gap[-1] < 0.5 * abs(v0 - LIMIT_MPS)
    assert np.all(np.diff(gap[: len(gap) // 2]) < 0)  # closes in steadily at first
    assert gap[-1] < 2.0 if v0 == 0.0 else gap[-1] < 0.6


def test_stop_line_within_reach_is_never_passed(predictor: PlanningPredictor) -> None:
    out = predictor.plan_samples([make_sample(Mover(STOP_PATH, 100.0, 5.0))])
    assert out.status == (PlanStatus.OPTIMAL,)
    s = out.s_m[0]
    v = speeds_mps(100.0, s)
    assert np.all(s <= STOP_S_M + 1e-3)
    assert STOP_S_M - s[-1] < 0.5  # it reaches the line ...
    assert v[-1] < 1.5 and np.all(np.diff(v) < 0)  # ... braking all the way
    assert np.all(v >= -1e-3)


def test_agent_already_stopped_at_the_line_goes_on(predictor: PlanningPredictor) -> None:
    """The documented rule: an agent seen at rest within stop_zone_m before the line has
    made its stop and may pass it."""
    out = predictor.plan_samples([make_sample(Mover(STOP_PATH, STOP_S_M - 1.0, 0.0))])
    assert out.s_m[0, -1] > STOP_S_M + 5.0
    moving = predictor.plan_samples([make_sample(Mover(STOP_PATH, STOP_S_M - 1.0, 3.0))])
    assert np.all(moving.s_m[0] <= STOP_S_M + 1e-3)  # still rolling: it must stop


def test_agent_starting_from_a_stop_older_than_its_history_goes_on(
    predictor: PlanningPredictor,
) -> None:
    """Speeding up at 1.5 m/s^2 and at 2 m/s now, it was at rest 1.33 s ago,
    before its 1 s history, 1.33 m behind where it is: within stop_zone_m of the
    line when it is 1 m from it (it made its stop), not when it is 2.9 m from it
    (its standstill lies 4.2 m before the line: it has not stopped there yet)."""
    started = Mover(STOP_PATH, STOP_S_M - 1.0, 2.0, a0_mps2=1.5)
    assert np.all(np.diff(started.s_at(np.linspace(-0.9, 0.0, 10))) > 0)  # never at rest
    out = predictor.plan_samples([make_sample(started)])
    assert out.s_m[0, -1] > STOP_S_M + 3.0
    farther = Mover(STOP_PATH, STOP_S_M - 2.9, 2.0, a0_mps2=1.5)
    out = predictor.plan_samples([make_sample(farther)])
    assert np.all(out.s_m[0] <= STOP_S_M + 1e-3)


def test_follower_keeps_its_distance_behind_a_slow_leader(predictor: PlanningPredictor) -> None:
    leader = Mover(STRAIGHT, 75.0, 5.0)
    follower = Mover(STRAIGHT, 50.0, 9.0)
    out = predictor.plan_samples([make_sample(follower, (leader,)), make_sample(follower)])
    s, s_free = out.s_m
    v = speeds_mps(50.0, s)
    lead_s = leader.s_at(DT * np.arange(1, 31))
    gap = lead_s - CAR_LENGTH_M - s
    wanted = desired_gap_m(v, v - leader.v0_mps, IdmConfig())
    assert np.all(gap >= 0.8 * wanted)
    assert v[-1] < 7.0 and np.all(np.diff(v) < 0)  # slows towards the leader's speed
    assert s_free[-1] - s[-1] > 5.0


def test_prediction_follows_a_curved_path_with_decaying_offset(
    predictor: PlanningPredictor,
) -> None:
    d0 = 0.6
    out = predictor.plan_samples([make_sample(Mover(CURVED, 40.0, 8.0, d0_m=d0))])
    s, d = CURVED.project(out.mean_xy_m[0], out.s_m[0])
    np.testing.assert_allclose(s, out.s_m[0], atol=1e-6)
    times = DT * np.arange(1, 31)
    np.testing.assert_allclose(d, d0 * np.exp(-times / PlannerConfig().lateral_decay_s), atol=1e-6)


# ---- neighbours ---------------------------------------------------------------------


def test_neighbours_are_predicted_by_distance_and_relation(predictor: PlanningPredictor) -> None:
    target = Mover(STRAIGHT, 50.0, 8.0)
    far = Mover(STRAIGHT, 140.0, 8.0)  # the farthest: constant speed
    leader = Mover(STRAIGHT, 65.0, 6.0)  # directly ahead of the target: IDM
    alone = Mover(PARALLEL, 90.0, 8.0)  # another lane, nobody near: the learned cost
    sample = make_sample(target, (far, leader, alone))
    models = neighbour_models(sample, predictor.config)
    assert list(models.values()) == [
        NeighbourModel.CONSTANT_SPEED,
        NeighbourModel.IDM,
        NeighbourModel.COST,
    ]
    with_leader = predictor.requests([sample])[0]
    assert with_leader.ahead_s_m.shape[0] == 2  # far and leader share the corridor
    np.testing.assert_allclose(with_leader.ahead_s_m[:, 0], [140.0, 65.0], atol=1e-6)


# ---- fallback -----------------------------------------------------------------------


def _free(s0: float, v0: float) -> PlanRequest:
    return PlanRequest(STRAIGHT, s0, 0.0, v0)


def test_infeasible_agent_falls_back_to_idm_alone(predictor: PlanningPredictor) -> None:
    """A stop line behind the agent (a stale line from a caller) makes x_1 <= stop - s0 < 0
    and v >= 0 contradict: the solver says infeasible. In a stacked batch only that
    agent falls back; its prediction is its IDM roll-out (which holds it there)."""
    good = [_free(10.0 + 10 * i, 5.0 + i) for i in range(6)]
    bad = PlanRequest(STRAIGHT, 50.0, 0.0, 5.0, stop_s_m=40.0)
    requests = good[:3] + [bad] + good[3:]
    out = predictor.plan(requests)
    assert out.status[3] == PlanStatus.FALLBACK_IDM and out.solver_status[3] == "infeasible"
    assert all(st == PlanStatus.OPTIMAL for i, st in enumerate(out.status) if i != 3)
    idm = feature_terms([bad], predictor.config).idm_s_m[0]
    np.testing.assert_allclose(out.s_m[3], 50.0 + idm)
    assert np.all(np.isfinite(out.mean_xy_m)) and np.all(out.std_xy_m > 0)


def test_iteration_limit_gives_the_idm_fallback() -> None:
    limited = PlanningPredictor(PlannerConfig(max_iter=1))
    requests = [_free(10.0, 6.0), _free(30.0, 12.0)]
    out = limited.plan(requests)
    assert out.status == (PlanStatus.FALLBACK_IDM, PlanStatus.FALLBACK_IDM)
    assert out.solver_status == ("user_limit", "user_limit")
    idm = feature_terms(requests, limited.config).idm_s_m
    np.testing.assert_allclose(out.s_m, np.array([[10.0], [30.0]]) + idm)
    assert np.all(np.diff(out.s_m, axis=1) >= 0)


def test_a_stack_short_of_its_iteration_cap_is_solved_agent_by_agent(
    predictor: PlanningPredictor,
) -> None:
    """One iteration cannot solve the stack: each agent is then solved alone,
    to the plans the stacked solve gives when it converges."""
    requests = [_free(10.0 + 10 * i, 5.0 + i) for i in range(6)]
    capped = PlanningPredictor(PlannerConfig(stack_max_iter=1))
    single = capped.single_qp
    solved_alone: list[int] = []
    solve = single.solve

    def counted(terms, theta):  # type: ignore[no-untyped-def]
        solved_alone.append(len(terms))
        return solve(terms, theta)

    single.solve = counted  # type: ignore[method-assign]
    out, reference = capped.plan(requests), predictor.plan(requests)
    assert solved_alone == [1] * 6
    assert out.status == (PlanStatus.OPTIMAL,) * 6
    np.testing.assert_allclose(out.s_m, reference.s_m, atol=1e-3)


@pytest.mark.parametrize("rescue", [True, False], ids=["clarabel", "no-rescue"])
def test_an_agent_osqp_cannot_solve_is_rescued_by_clarabel(
    predictor: PlanningPredictor, rescue: bool
) -> None:
    """A tolerance OSQP cannot reach in its iterations fails every OSQP solve;
    the rescue solver (Clarabel) then plans each agent as the default planner
    does, and without one each falls back to its IDM roll-out."""
    requests = [_free(10.0, 6.0), _free(30.0, 12.0)]
    config = PlannerConfig(eps=1e-14, max_iter=50, rescue_solver=None)
    if rescue:
        config = dataclasses.replace(config, rescue_solver=QpSolver.CLARABEL)
    out = PlanningPredictor(config).plan(requests)
    if rescue:
        assert out.status == (PlanStatus.OPTIMAL,) * 2
        np.testing.assert_allclose(out.s_m, predictor.plan(requests).s_m, atol=1e-3)
    else:
        assert out.status == (PlanStatus.FALLBACK_IDM,) * 2
        assert out.solver_status == ("user_limit", "user_limit")


# ---- outputs ------------------------------------------------------------------------


def test_prediction_shapes_and_uncertainty(predictor: PlanningPredictor) -> None:
    samples = [
        make_sample(Mover(STRAIGHT, 50.0, 6.0)),
        make_sample(Mover(CURVED, 30.0, 8.0)),
        make_sample(Mover(STRAIGHT, 20.0, 9.0), (Mover(STRAIGHT, 40.0, 6.0),)),
    ]
    out = predictor.plan_samples(samples)
    assert len(out) == 3
    assert out.mean_xy_m.shape == out.std_xy_m.shape == (3, 30, 2)
    assert out.s_m.shape == out.std_s_m.shape == (3, 30)
    assert all(isinstance(st, PlanStatus) for st in out.status)
    assert out.total_time_s >= out.solve_time_s > 0
    assert np.all(np.diff(out.std_s_m, axis=1) > 0)  # uncertainty grows along the path
    lateral = predictor.weights.lateral_std_m
    # on the straight path the x std is the path std and the y std the lateral one
    np.testing.assert_allclose(out.std_xy_m[0, :, 0], out.std_s_m[0], rtol=1e-6)
    np.testing.assert_allclose(out.std_xy_m[0, :, 1], lateral, rtol=1e-6)
    total = np.hypot(out.std_xy_m[1, :, 0], out.std_xy_m[1, :, 1])
    np.testing.assert_allclose(total, np.hypot(out.std_s_m[1], lateral), rtol=1e-6)
    assert predictor.plan_samples([]).mean_xy_m.shape == (0, 30, 2)


def test_heavier_weights_mean_a_narrower_distribution() -> None:
    base = default_weights()
    sharp = dataclasses.replace(base, theta=4.0 * base.theta)
    requests = [_free(10.0, 6.0)]
    std = PlanningPredictor(weights=base).plan(requests).std_s_m
    std_sharp = PlanningPredictor(weights=sharp).plan(requests).std_s_m
    np.testing.assert_allclose(std_sharp, 0.5 * std, rtol=1e-6)  # precision scales with theta


def test_idm_follower_settles_at_the_wanted_gap() -> None:
    idm = IdmConfig()
    steps, lead_v = 600, 6.0
    lead = 40.0 + lead_v * DT * np.arange(steps + 1)
    s, v = idm_rollout(
        np.array([0.0]),
        np.array([12.0]),
        np.full((1, steps), 15.0),
        lead[None],
        np.array([np.inf]),
        DT,
        idm,
    )
    assert v[0, -1] == pytest.approx(lead_v, abs=0.05)
    gap = lead[-1] - s[0, -1]
    # equilibrium: 1 - (v/v0)^4 = (s*/gap)^2 with s* = s_min + v T_h
    expected = desired_gap_m(lead_v, 0.0, idm) / np.sqrt(1.0 - (lead_v / 15.0) ** 4)
    assert gap == pytest.approx(expected, rel=0.02)
    assert np.all(lead[1:] - s[0] > 0)


def test_requests_with_non_finite_state_are_refused() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        PlanRequest(STRAIGHT, 10.0, 0.0, float("nan"))


# ---- configuration -------------------------------------------------------------------

BAD_CONFIGS = {
    "slots": dict(slots=0),
    "stack_max_iter": dict(stack_max_iter=0),
    "rescue_solver": dict(rescue_solver="CLARABEL"),
    "dt_s": dict(dt_s=0.0),
    "corridor_half_width_m": dict(corridor_half_width_m=-1.0),
    "history_fit_frames": dict(history_fit_frames=1),
}


@pytest.mark.parametrize("field,kwargs", BAD_CONFIGS.items(), ids=list(BAD_CONFIGS))
def test_config_rejects_bad_values_by_name(field: str, kwargs: dict) -> None:
    with pytest.raises(ValueError, match=field):
        PlannerConfig(**kwargs)


def test_weights_reject_negative_theta_and_a_flat_cost() -> None:
    base = default_weights()
    with pytest.raises(ValueError, match="theta"):
        dataclasses.replace(base, theta=-base.theta)
    with pytest.raises(ValueError, match="strictly convex|one of"):
        CostWeights(np.array([0, 1.0, 0, 0, 1.0, 0]), np.ones(6), base.lateral_std_m)


def test_bench_planner_reports_its_measurements() -> None:
    report = bench_planner(agents=20, repeats=2, irl_samples=30)
    for key in (
        "per_agent_parametrised_s",
        "per_agent_rebuilt_s",
        "rebuild_speedup",
        "per_agent_stacked_s",
        "irl_fit_s",
        "irl_samples",
    ):
        assert key in report
    assert report["per_agent_rebuilt_s"] > report["per_agent_parametrised_s"] > 0


@pytest.mark.parametrize("slots", [1, 3])
def test_agents_replanned_with_a_released_stop_line_get_their_own_plan(slots: int) -> None:
    """Cars at rest 1 m before a line, planned held by it and then released
    (the same v0 and a0: only their stop bounds change), get the plans a new
    problem gives. When OSQP's workspace was updated in place, OSQP refused the
    new bounds and cvxpy went on: the second solve still held the cars at the
    line, with the status "optimal"."""
    config = PlannerConfig(slots=slots, stack_max_iter=PlannerConfig().max_iter)  # no cap
    theta = default_weights(config).effective_theta
    terms = feature_terms(bench_requests(8 * slots, 3), config)
    qp = PlanQp(slots, config)
    at_rest = np.zeros(slots)
    for group in range(8):
        moving = terms.subset(np.arange(group * slots, (group + 1) * slots))
        free = dataclasses.replace(moving, v0_mps=at_rest, a0_mps2=at_rest)
        held = dataclasses.replace(free, stop_bound_m=np.minimum(free.stop_bound_m, 1.0))
        first = qp.solve(held, theta)
        assert first.status in SOLVED and np.all(first.x_m <= 1.0 + 1e-2)
        again = qp.solve(free, theta)
        fresh = PlanQp(slots, config).solve(free, theta)
        assert again.status == fresh.status and fresh.status in SOLVED
        assert np.all(fresh.x_m[:, -1] > 5.0)  # released, they drive off
        np.testing.assert_allclose(again.x_m, fresh.x_m, atol=1e-3)
