"""The planner's features (paper Appendix A) as quadratic terms in Frenet s.

An agent on its reference path is at s0 now with speed v0 and acceleration a0.
Its future is x (T,), the arc length travelled at steps t = 1..T (x_t = s_t - s0,
so x_0 = 0), T = 30 steps of dt = 0.1 s. With E the (T, T) backward
difference (E x)_t = (x_t - x_{t-1}) / dt, x_0 = 0:

    v = E x                                  speed
    a = E^2 x - e_1 v0 / dt                  acceleration (v_0 = v0)
    j = E^3 x - E e_1 v0 / dt - e_1 a0 / dt  jerk (a_0 = a0)

Each feature k is f_k(x) = sum_t m_kt ((A_k x)_t - b_kt)^2 with a mask m_kt in {0, 1}:

    speed        A = E,   b = v_ref,t, the speed of the reference motion: the speed
                 limit along the path, capped by sqrt(2 b_comf (stop - x)) when a
                 stop line is within reach, so that the reference comes to rest there
    idm_headway  the headway to the nearest agent in the corridor ahead (its centre
                 minus both half lengths, minus x_t) against the IDM desired gap
                 s*(v_t) (predictors/planning/idm.py), s* linearised in v about the agent's
                 IDM roll-out speeds vbar_t: s*(v) ~ s*(vbar) + c_t (v - vbar), so
                 A = I + diag(c) E and b = s_lead,t - s*(vbar_t) + c_t vbar_t; on
                 where the roll-out's gap < idm_active_gap_ratio * s*
    acceleration A = E^2, b = e_1 v0 / dt (so the residual is a)
    jerk         A = E^3, b = E e_1 v0 / dt + e_1 a0 / dt (so the residual is j)
    safety       the paper's exp(-dx^2/l^2 - dy^2/w^2) is not convex; its convex
                 surrogate along the path is the squared hinge
                 sum_t m_t max(0, x_t - b_t)^2, b_t = s_lead,t - safety_gap -
                 safety_headway * v_t^IDM: a penalty on closing in on the nearest
                 agent in the corridor ahead beyond a safety distance
    goal         A = I,   b = the reference motion's position: the speed-limit point
                 s0 + int v_lim dt, or, when a stop line lies within reach of it over
                 the horizon, the approach to that line ending at the line itself

A_k is the same for every agent except for the IDM row (FeatureTerms.slope_s).
All targets come from the request (PlanRequest below), so the
cost is sum_k w_k f_k(x), quadratic but for the hinge; the planner minimises it
subject to x_0 = 0 with v_0, a_0 given (built into A, b), v >= 0 and x_t <= the
stop line the agent must still stop at.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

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
)
from predictors.planning.idm import desired_gap_m, desired_gap_slope_s, idm_rollout
from replay.arrays import BoolArray, FloatArray
from replay.geometry import ReferencePath
from replay.types import FUTURE_FRAMES


def _empty_ahead() -> FloatArray:
    return np.zeros((0, FUTURE_FRAMES + 1))


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """One agent to plan for, in Frenet coordinates of its own reference path: the
    raw-array entry point of the planner (the streaming service fills these from
    its tracks without building Samples). T = horizon steps, M agents ahead.

    s0_m, d0_m: arc length and lateral offset now; v0_mps, a0_mps2 along the path;
    length_m the agent's length (0 where unknown). ahead_s_m (M, T + 1): predicted
    centre arc length on `path` of other agents in the agent's corridor ahead, now
    (column 0) and at steps 1..T; ahead_valid (M, T + 1) where each is in the
    corridor; ahead_length_m (M,). stop_s_m: the stop line the agent must still
    stop at (see `stop_to_respect`), None where none.
    """

    path: ReferencePath
    s0_m: float
    d0_m: float
    v0_mps: float
    a0_mps2: float = 0.0
    length_m: float = 0.0
    ahead_s_m: FloatArray = field(default_factory=_empty_ahead)
    ahead_valid: BoolArray = field(default_factory=lambda: np.zeros((0, FUTURE_FRAMES + 1), bool))
    ahead_length_m: FloatArray = field(default_factory=lambda: np.zeros(0))
    stop_s_m: float | None = None

    def __post_init__(self) -> None:
        m = self.ahead_s_m.shape[0]
        if self.ahead_s_m.ndim != 2 or self.ahead_valid.shape != self.ahead_s_m.shape:
            raise ValueError(
                f"PlanRequest: ahead_s_m {self.ahead_s_m.shape} and ahead_valid "
                f"{self.ahead_valid.shape} must both be (M, T + 1)"
            )
        if self.ahead_length_m.shape != (m,):
            raise ValueError(f"PlanRequest: ahead_length_m must be ({m},)")
        state = (self.s0_m, self.d0_m, self.v0_mps, self.a0_mps2, self.length_m)
        if not np.all(np.isfinite(state)):
            raise ValueError(f"PlanRequest: non-finite state (s0, d0, v0, a0, length) {state}")
        if not np.all(np.isfinite(self.ahead_s_m[self.ahead_valid])):
            raise ValueError("PlanRequest: non-finite ahead_s_m where ahead_valid")
        if self.stop_s_m is not None and not np.isfinite(self.stop_s_m):
            raise ValueError(f"PlanRequest: stop_s_m must be finite or None, got {self.stop_s_m}")


@dataclass(frozen=True)
class FrenetState:
    """An agent's state on a path, from its history: s0_m, d0_m, v0_mps, a0_mps2 now;
    s_history_m, speed_history_mps, t_history_s (H',) over its valid history
    frames (t: seconds, 0 now)."""

    s0_m: float
    d0_m: float
    v0_mps: float
    a0_mps2: float
    s_history_m: FloatArray
    speed_history_mps: FloatArray
    t_history_s: FloatArray


def frenet_state(
    path: ReferencePath, xy_m: FloatArray, valid: BoolArray | None, config: PlannerConfig
) -> FrenetState:
    """State of an agent with history xy_m (H, 2) (valid (H,), the last frame valid)
    on `path`. v0 and a0 come from a least-squares quadratic in time through the
    last `history_fit_frames` valid frames (a line through 2 or 3 frames, a0 = 0;
    v0 = 0 from a single frame); v0 is floored at 0 (no reversing along the path)
    and a0 clipped to +-max_abs_accel_mps2."""
    mask = np.ones(len(xy_m), bool) if valid is None else np.asarray(valid, bool)
    idx = np.flatnonzero(mask)
    s, d = path.project_trajectory(xy_m[idx])
    t = (idx - (len(xy_m) - 1)) * config.dt_s
    fit = slice(max(len(idx) - config.history_fit_frames, 0), None)
    v0, a0 = 0.0, 0.0
    if len(idx) >= 4:
        c2, c1, _ = np.polyfit(t[fit], s[fit], 2)
        v0, a0 = float(c1), float(2.0 * c2)
    elif len(idx) >= 2:
        v0 = float(np.polyfit(t[fit], s[fit], 1)[0])
    a0 = float(np.clip(a0, -config.max_abs_accel_mps2, config.max_abs_accel_mps2))
    speed = np.gradient(s, t) if len(idx) >= 2 else np.zeros(1)
    return FrenetState(float(s[-1]), float(d[-1]), max(v0, 0.0), a0, s, speed, t.astype(np.float64))


def stop_to_respect(path: ReferencePath, state: FrenetState, config: PlannerConfig) -> float | None:
    """The stop line an agent must still stop at: the first at or ahead of s0, unless
    the agent has already made its stop there, i.e. some history frame found it
    within stop_zone_m before the line at or below stopped_speed_mps, or its
    history is a start from a standstill within that zone that lies before the
    history (`_started_from_rest_in`); it is then free to go and the next line
    (if any) counts. Without the second case a car that waited at the line for
    more than the history's second was held there again by its plan as it drove
    off: on the generated intersection (seed-7, 8 and 9 one-minute scenes,
    models trained on the roundabout, in process) the plan-only ADE was 1.016,
    1.240 and 0.927 m, and is 0.898, 1.097 and 0.778 with it."""
    stop = path.next_stop_s_m(state.s0_m)
    if stop is None or stop - state.s0_m > config.stop_zone_m:
        return stop
    zone = stop - config.stop_zone_m
    s, v = state.s_history_m, state.speed_history_mps
    if np.any((s >= zone) & (v <= config.stopped_speed_mps)) or _started_from_rest_in(state, zone):
        return path.next_stop_s_m(stop + 1e-6)
    return stop


# a history speeding up by less than this is no start (noise on a rolling agent)
START_ACCEL_MPS2: Final = 0.1


def _started_from_rest_in(state: FrenetState, zone_start_m: float) -> bool:
    """Whether the history is a start from rest at or past zone_start_m that
    began before the history did: speeding up (its speeds' least-squares
    slope a over the history above START_ACCEL_MPS2), and the constant-acceleration
    standstill behind its first frame, s_first - v_first^2 / (2 a), within the
    zone. A 1 s history does not reach back to a stop that lasted until more
    than a second ago."""
    t, v = state.t_history_s, state.speed_history_mps
    if len(t) < 3:
        return False
    accel = float(np.polyfit(t, v, 1)[0])
    if not accel > START_ACCEL_MPS2:
        return False
    rest_m = state.s_history_m[0] - max(float(v[0]), 0.0) ** 2 / (2.0 * accel)
    return bool(rest_m >= zone_start_m)


def difference_operators(steps: int, dt_s: float) -> FloatArray:
    """(K, T, T) the linear maps A_k of the module docstring, in FEATURE_NAMES order."""
    eye = np.eye(steps)
    e = (eye - np.eye(steps, k=-1)) / dt_s
    ops = np.empty((NUM_FEATURES, steps, steps))
    ops[SPEED], ops[ACCELERATION], ops[JERK] = e, e @ e, e @ e @ e
    ops[IDM_HEADWAY] = ops[SAFETY] = ops[GOAL] = eye
    return ops


@dataclass(frozen=True, eq=False)
class FeatureTerms:
    """The quadratic terms of B agents, K features, T steps, arc lengths relative to
    each agent's s0. operators (K, T, T) the A_k shared by all agents; slope_s (B, T)
    the IDM row's c (A_idm = I + diag(c) E, E = operators[SPEED]); target_m (B, K, T)
    the b_k (in each feature's own unit); mask (B, K, T); stop_bound_m (B, T) the
    bound on x (+inf where none); idm_s_m (B, T) the IDM roll-out (the fallback);
    v0_mps, a0_mps2 (B,) the initial state."""

    operators: FloatArray
    slope_s: FloatArray
    target_m: FloatArray
    mask: BoolArray
    stop_bound_m: FloatArray
    idm_s_m: FloatArray
    v0_mps: FloatArray
    a0_mps2: FloatArray

    def __len__(self) -> int:
        return int(self.target_m.shape[0])

    def full_operators(self) -> FloatArray:
        """(B, K, T, T) every agent's A_k."""
        ops = np.broadcast_to(self.operators, (len(self), *self.operators.shape)).copy()
        ops[:, IDM_HEADWAY] += self.slope_s[:, :, None] * self.operators[SPEED][None]
        return ops

    def residuals(self, x_m: FloatArray) -> FloatArray:
        """(B, K, T) A_k x - b_k, masked; the safety row is the hinge max(0, x - b)."""
        r = np.einsum("bkts,bs->bkt", self.full_operators(), x_m) - self.target_m
        r[:, SAFETY] = np.maximum(r[:, SAFETY], 0.0)
        return np.where(self.mask, r, 0.0)

    def features(self, x_m: FloatArray) -> FloatArray:
        """(B, K) f_k(x) for futures x_m (B, T)."""
        return np.sum(self.residuals(x_m) ** 2, axis=-1)

    def laplace_mask(self, x_m: FloatArray) -> BoolArray:
        """(B, K, T) the mask with the safety hinge's active set fixed at x_m (B, T):
        the quadratic whose Gaussian is the Laplace approximation at x."""
        mask = self.mask.copy()
        mask[:, SAFETY] &= x_m > self.target_m[:, SAFETY]
        return mask

    def precision(self, effective_theta: FloatArray, x_m: FloatArray) -> FloatArray:
        """(B, T, T) Hessian of C(x) = sum_k w_k f_k(x), hinge active set at x_m: the
        precision of the max-ent Gaussian P(x) ~ exp(-C(x)) there."""
        weight = effective_theta[None, :, None] * self.laplace_mask(x_m)
        ops = self.full_operators()
        return 2.0 * np.einsum("bkti,bkt,bktj->bij", ops, weight, ops)

    def subset(self, rows: np.ndarray) -> FeatureTerms:
        return FeatureTerms(
            self.operators,
            self.slope_s[rows],
            self.target_m[rows],
            self.mask[rows],
            self.stop_bound_m[rows],
            self.idm_s_m[rows],
            self.v0_mps[rows],
            self.a0_mps2[rows],
        )


def _limit_rollout(
    path: ReferencePath, s0_m: float, times_s: FloatArray, dt_s: float
) -> FloatArray:
    """(T,) speed limit along s0 + int v_lim dt (one fixed-point pass)."""
    first = path.speed_limit_at(s0_m + path.speed_limit_at(s0_m) * times_s)
    return path.speed_limit_at(s0_m + np.cumsum(first) * dt_s)


def _reference_motion(
    limit_mps: FloatArray, stop_rel_m: FloatArray, dt_s: float, decel_mps2: float
) -> tuple[FloatArray, FloatArray]:
    """(B, T) positions and speeds of the goal's reference motion: at the speed limit
    (B, T), capped by sqrt(2 b (stop - x)) where a stop line (B,) (relative, +inf
    where none) is within reach, so that it comes to rest at the line."""
    x = np.zeros(limit_mps.shape[0])
    pos, speed = np.empty_like(limit_mps), np.empty_like(limit_mps)
    for t in range(limit_mps.shape[1]):
        room = np.maximum(stop_rel_m - x, 0.0)
        speed[:, t] = np.minimum(limit_mps[:, t], np.sqrt(2.0 * decel_mps2 * room))
        x = np.minimum(x + speed[:, t] * dt_s, stop_rel_m)
        pos[:, t] = x
    return pos, speed


def _track_speed_mps(s_m: FloatArray, valid: BoolArray, dt_s: float) -> FloatArray:
    """(M, N) speeds of tracks s_m (M, N) from their valid points only: central
    differences, one-sided at the ends of a valid run, 0 for an isolated point."""
    s = np.where(valid, s_m, 0.0)
    fwd = np.zeros_like(s)
    fwd_ok = np.zeros_like(valid)
    fwd[:, :-1], fwd_ok[:, :-1] = (s[:, 1:] - s[:, :-1]) / dt_s, valid[:, 1:] & valid[:, :-1]
    bwd = np.zeros_like(s)
    bwd_ok = np.zeros_like(valid)
    bwd[:, 1:], bwd_ok[:, 1:] = fwd[:, :-1], fwd_ok[:, :-1]
    both = fwd_ok & bwd_ok
    return np.where(both, 0.5 * (fwd + bwd), np.where(fwd_ok, fwd, np.where(bwd_ok, bwd, 0.0)))


def _nearest_ahead(request: PlanRequest, steps: int, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """(T + 1,) relative arc length the agent's centre may reach behind the nearest
    agent ahead (+inf where none), and (T + 1,) that agent's speed."""
    if request.ahead_s_m.shape[0] == 0:
        return np.full(steps + 1, np.inf), np.zeros(steps + 1)
    if request.ahead_s_m.shape[1] != steps + 1:
        raise ValueError(
            f"PlanRequest.ahead_s_m has {request.ahead_s_m.shape[1]} columns, want {steps + 1}"
        )
    half = 0.5 * (request.ahead_length_m + request.length_m)
    bound = np.where(request.ahead_valid, request.ahead_s_m - half[:, None] - request.s0_m, np.inf)
    speed = _track_speed_mps(request.ahead_s_m, request.ahead_valid, dt_s)
    nearest = np.argmin(bound, axis=0)
    cols = np.arange(steps + 1)
    return bound[nearest, cols], speed[nearest, cols]


def feature_terms(requests: list[PlanRequest], config: PlannerConfig) -> FeatureTerms:
    """Targets and masks of every feature for each request (module docstring)."""
    steps, dt = config.horizon_steps, config.dt_s
    times = config.times_s
    b = len(requests)
    target = np.zeros((b, NUM_FEATURES, steps))
    mask = np.zeros((b, NUM_FEATURES, steps), bool)
    mask[:, [SPEED, ACCELERATION, JERK, GOAL]] = True
    limit = np.empty((b, steps))
    stop_rel = np.full(b, np.inf)
    lead = np.empty((b, steps + 1))
    lead_v = np.empty((b, steps + 1))
    v0 = np.array([r.v0_mps for r in requests], dtype=np.float64).reshape(b)
    a0 = np.array([r.a0_mps2 for r in requests], dtype=np.float64).reshape(b)
    for i, r in enumerate(requests):
        limit[i] = _limit_rollout(r.path, r.s0_m, times, dt)
        if r.stop_s_m is not None:
            stop_rel[i] = r.stop_s_m - r.s0_m
        lead[i], lead_v[i] = _nearest_ahead(r, steps, dt)
    within_reach = stop_rel <= np.sum(limit, axis=1) * dt
    target[:, GOAL], target[:, SPEED] = _reference_motion(
        limit, np.where(within_reach, stop_rel, np.inf), dt, config.idm.comfort_decel_mps2
    )
    target[:, ACCELERATION, 0] = v0 / dt
    target[:, JERK, 0] = v0 / dt**2 + a0 / dt
    if steps > 1:
        target[:, JERK, 1] = -v0 / dt**2
    idm_s, idm_v = idm_rollout(np.zeros(b), v0, limit, lead, stop_rel, dt, config.idm)
    has_lead = np.isfinite(lead[:, 1:])
    lead_future = np.where(has_lead, lead[:, 1:], 0.0)
    s_star = desired_gap_m(idm_v, idm_v - lead_v[:, 1:], config.idm)
    slope = np.where(has_lead, desired_gap_slope_s(idm_v, lead_v[:, 1:], config.idm), 0.0)
    target[:, IDM_HEADWAY] = np.where(has_lead, lead_future - s_star + slope * idm_v, 0.0)
    mask[:, IDM_HEADWAY] = has_lead & (lead_future - idm_s < config.idm_active_gap_ratio * s_star)
    safety = config.safety_gap_m + config.safety_headway_s * idm_v
    target[:, SAFETY] = np.where(has_lead, lead_future - safety, 0.0)
    mask[:, SAFETY] = has_lead
    return FeatureTerms(
        operators=difference_operators(steps, dt),
        slope_s=slope,
        target_m=target,
        mask=mask,
        stop_bound_m=np.broadcast_to(stop_rel[:, None], (b, steps)).copy(),
        idm_s_m=idm_s,
        v0_mps=v0,
        a0_mps2=a0,
    )


def lateral_offsets_m(d0_m: float, config: PlannerConfig) -> FloatArray:
    """(T,) predicted lateral offset: d0 * exp(-t / lateral_decay_s), back to the path."""
    return d0_m * np.exp(-config.times_s / config.lateral_decay_s)
