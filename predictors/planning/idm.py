"""Intelligent driver model (Treiber, Hennecke, Helbing 2000; Kesting et al. 2010) along a path.

For an agent at speed v behind an obstacle at bumper gap g closing at dv = v - v_obstacle:

    s*(v, dv) = s_min + max(0, v * T_h + v * dv / (2 sqrt(a_max * b)))      desired gap
    a        = a_max * (1 - (v / v_lim)^delta - (s* / g)^2)                 acceleration

Used three ways by the planner: the roll-out of a lead-lag neighbour, the
fallback prediction when the QP solver fails, and the reference speeds at
which the planner's IDM-headway feature evaluates s* (planner docstring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from replay.arrays import FloatArray

_MIN_GAP_FLOOR_M = 0.1  # gaps are floored here so (s*/g)^2 stays finite


@dataclass(frozen=True)
class IdmConfig:
    """IDM parameters (Treiber's typical city values). `stop_gap_m` is the s_min used
    for a stop line, which is approached like a standing obstacle."""

    max_accel_mps2: float = 1.5
    comfort_decel_mps2: float = 2.0
    time_headway_s: float = 1.5
    min_gap_m: float = 2.0
    stop_gap_m: float = 0.3
    delta: float = 4.0

    def __post_init__(self) -> None:
        for name in ("max_accel_mps2", "comfort_decel_mps2", "time_headway_s", "delta"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IdmConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("min_gap_m", "stop_gap_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"IdmConfig.{name} must be >= 0, got {getattr(self, name)}")


def desired_gap_m(
    speed_mps: FloatArray,
    closing_mps: FloatArray,
    config: IdmConfig,
    min_gap_m: float | None = None,
) -> FloatArray:
    """s*(v, dv), elementwise; `min_gap_m` overrides config.min_gap_m."""
    s_min = config.min_gap_m if min_gap_m is None else min_gap_m
    brake = 2.0 * np.sqrt(config.max_accel_mps2 * config.comfort_decel_mps2)
    dynamic = speed_mps * config.time_headway_s + speed_mps * closing_mps / brake
    return s_min + np.maximum(dynamic, 0.0)


def desired_gap_slope_s(
    speed_mps: FloatArray, leader_speed_mps: FloatArray, config: IdmConfig
) -> FloatArray:
    """d s*(v, v - v_lead) / d v at fixed leader speed, elementwise (0 where the max
    clamps s* to s_min)."""
    brake = 2.0 * np.sqrt(config.max_accel_mps2 * config.comfort_decel_mps2)
    dynamic = speed_mps * config.time_headway_s + speed_mps * (speed_mps - leader_speed_mps) / brake
    slope = config.time_headway_s + (2.0 * speed_mps - leader_speed_mps) / brake
    return np.where(dynamic > 0.0, slope, 0.0)


def idm_rollout(
    s0_m: FloatArray,
    v0_mps: FloatArray,
    speed_limit_mps: FloatArray,
    obstacle_s_m: FloatArray,
    stop_s_m: FloatArray,
    dt_s: float,
    config: IdmConfig,
) -> tuple[FloatArray, FloatArray]:
    """Roll B agents forward T steps along their paths.

    s0_m, v0_mps (B,); speed_limit_mps (B, T) the desired speed at each step;
    obstacle_s_m (B, T + 1) the arc length the agent's centre may reach behind the
    vehicle ahead (its centre minus both half lengths) now and at every future
    step, +inf where there is none; stop_s_m (B,) the stop line the agent must
    stop at, +inf where none. Returns s_m, v_mps (B, T) at steps 1..T.

    Ballistic update: v' = max(v + a dt, 0), s' = s + (v + v') dt / 2, then s' is
    held behind the stop line and the obstacle (never moving backwards), and the
    speed is cut to what the held step implies.
    """
    s = np.asarray(s0_m, dtype=np.float64).copy()
    v = np.maximum(np.asarray(v0_mps, dtype=np.float64), 0.0)
    limit = np.maximum(np.asarray(speed_limit_mps, dtype=np.float64), 1e-3)
    obstacle = np.asarray(obstacle_s_m, dtype=np.float64)
    stop = np.asarray(stop_s_m, dtype=np.float64)
    steps = limit.shape[1]
    obstacle_v = np.zeros_like(obstacle)
    finite = np.isfinite(obstacle)
    both = finite[:, 1:] & finite[:, :-1]
    obstacle_v[:, :-1] = np.where(
        both, np.diff(np.where(finite, obstacle, 0.0), axis=1) / dt_s, 0.0
    )
    obstacle_v[:, -1] = obstacle_v[:, -2] if steps > 0 else 0.0
    out_s = np.empty((len(s), steps))
    out_v = np.empty((len(s), steps))
    for t in range(steps):
        free = (v / limit[:, t]) ** config.delta
        interaction = np.zeros_like(v)
        for bound, bound_v, s_min in (
            (obstacle[:, t], obstacle_v[:, t], config.min_gap_m),
            (stop, np.zeros_like(v), config.stop_gap_m),
        ):
            gap = np.maximum(bound - s, _MIN_GAP_FLOOR_M)
            ratio = desired_gap_m(v, v - bound_v, config, s_min) / gap
            interaction = np.maximum(interaction, np.where(np.isfinite(bound), ratio**2, 0.0))
        accel = config.max_accel_mps2 * (1.0 - free - interaction)
        v_next = np.maximum(v + accel * dt_s, 0.0)
        s_next = s + 0.5 * (v + v_next) * dt_s
        held = np.maximum(np.minimum(s_next, np.minimum(stop, obstacle[:, t + 1])), s)
        v_next = np.where(held < s_next, np.maximum(2.0 * (held - s) / dt_s - v, 0.0), v_next)
        s, v = held, v_next
        out_s[:, t], out_v[:, t] = s, v
    return out_s, out_v
