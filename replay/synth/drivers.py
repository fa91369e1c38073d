"""Driver and vehicle parameters, and the car-following maths, vectorised over vehicles.

Longitudinal control is the Intelligent Driver Model (Treiber, Hennecke, Helbing
2000): with speed v, desired speed v0, gap s to a leader driving at v_l,

    s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a b))),   dv = v - v_l
    a_idm     = a (1 - (v / v0)^delta - (s* / s)^2),

taking the most restrictive of several leaders (the largest (s*/s)^2); above
its desired speed a driver slows as in the IIDM (Treiber and Kesting 2013), at
most at b. The desired speed is not a constant: the driver looks ahead along
the route and keeps the speed from which every upcoming speed target can be
reached braking gently, at b_plan (a fraction of b),

    v0(s) = min over s' in [s, s + LOOKAHEAD_M] of sqrt(V(s')^2 + 2 b_plan (s' - s)),
    V(s') = min(f v_limit(s'), sqrt(a_lat / |kappa(s')|)) (1 + x(t)),

with f the driver's speed factor, a_lat their lateral acceleration limit and x a
slow drift of the speed they want; where a target ahead needs more, the driver
brakes at the constant deceleration that reaches it (`anticipation_mps2`).
Humans do not apply a command at once: it reaches the car after a reaction
delay and a first-order lag, with an Ornstein-Uhlenbeck error in the pedal (see
`simulate.py`); that, not output noise, is where the jerk of real driving comes
from. A Gipps-style bound (`safe_speed_mps`), the reflex that overrides all of
it, keeps a follower able to stop behind a leader that brakes hard.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Final

import numpy as np

from replay.arrays import FloatArray, IntArray

IDM_DELTA: Final = 4.0
LOOKAHEAD_M: Final = 60.0
MAX_BRAKE_MPS2: Final = 3.8  # |a| stays within 4 m/s^2 in every generated file
MIN_DESIRED_SPEED_MPS: Final = 0.5
MIN_GAP_M: Final = 0.1


def _check_range(owner: str, name: str, lo_hi: tuple[float, float], lower: float = 0.0) -> None:
    lo, hi = lo_hi
    if not (lower <= lo <= hi):
        raise ValueError(
            f"{owner}.{name} must be an interval with {lower} <= low <= high, got {lo_hi}"
        )


@dataclass(frozen=True)
class DriverConfig:
    """Distributions of per-driver parameters: truncated normals N(mean, std)
    clipped to [low, high], except where a field says otherwise.

    speed factor f: desired speed = f x local limit. time headway T (s),
    accel a (m/s^2), comfortable deceleration b (m/s^2), min gap s0 (m): IDM.
    stop deceleration (m/s^2): braking for a line starts once stopping on it
    takes this much (at most b), and then holds the deceleration that needs.
    lateral acceleration limit (m/s^2) in curves. reaction delay: whole 0.1 s
    steps, uniform. lag: the time constant of the first-order response (s),
    uniform. pedal noise: OU process, std (m/s^2) and correlation time (s).
    speed drift: the desired speed wanders as v0 (1 + x), x an OU process with
    this std (uniform per driver) and correlation time (s): nobody holds a speed.
    wander: lateral offset along the path, a sum of sinusoids in arc length, total
    amplitude (m) uniform and wavelengths (m) uniform.
    Trucks (a `truck_share` of vehicles, 8-12 m long; the simulator keeps them
    off routes too tight for them) scale accel, lateral acceleration and speed
    factor by the truck factors and lengthen the headway.
    """

    speed_factor: tuple[float, float, float, float] = (0.86, 0.07, 0.72, 1.02)
    headway_s: tuple[float, float, float, float] = (1.3, 0.3, 0.8, 2.2)
    accel_mps2: tuple[float, float, float, float] = (1.5, 0.3, 0.9, 2.4)
    comfort_decel_mps2: tuple[float, float, float, float] = (1.7, 0.3, 1.1, 2.6)
    stop_decel_mps2: tuple[float, float, float, float] = (1.0, 0.25, 0.5, 1.6)
    min_gap_m: tuple[float, float, float, float] = (2.0, 0.4, 1.2, 3.0)
    lateral_accel_mps2: tuple[float, float, float, float] = (2.0, 0.3, 1.5, 2.7)
    reaction_steps: tuple[int, int] = (2, 4)
    lag_s: tuple[float, float] = (0.25, 0.5)
    pedal_noise_mps2: tuple[float, float] = (0.1, 0.3)
    pedal_noise_corr_s: float = 0.6
    speed_drift: tuple[float, float] = (0.02, 0.06)
    speed_drift_corr_s: float = 8.0
    wander_amplitude_m: tuple[float, float] = (0.05, 0.3)
    wander_wavelength_m: tuple[float, float] = (25.0, 90.0)
    truck_share: float = 0.05
    truck_length_m: tuple[float, float] = (8.0, 12.0)
    truck_width_m: tuple[float, float] = (2.3, 2.55)
    truck_accel_factor: float = 0.6
    truck_speed_factor: float = 0.92
    truck_lateral_factor: float = 0.75
    truck_headway_s: float = 0.4
    car_length_m: tuple[float, float, float, float] = (4.6, 0.35, 3.8, 5.4)
    car_width_m: tuple[float, float, float, float] = (1.85, 0.08, 1.6, 2.05)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple) and len(value) == 4:
                mean, std, lo, hi = value
                if not (std >= 0 and 0 < lo <= mean <= hi):
                    raise ValueError(
                        f"DriverConfig.{f.name} must be (mean, std >= 0, low, high) with "
                        f"0 < low <= mean <= high, got {value}"
                    )
            elif isinstance(value, tuple):
                _check_range("DriverConfig", f.name, value)
        if self.reaction_steps[0] < 0 or self.reaction_steps[1] > MAX_REACTION_STEPS:
            raise ValueError(
                f"DriverConfig.reaction_steps must lie in [0, {MAX_REACTION_STEPS}], "
                f"got {self.reaction_steps}"
            )
        if self.lag_s[0] <= 0:
            raise ValueError(f"DriverConfig.lag_s must be > 0, got {self.lag_s}")
        if not 0 <= self.truck_share <= 1:
            raise ValueError(f"DriverConfig.truck_share must be in [0, 1], got {self.truck_share}")
        for name in ("pedal_noise_corr_s", "speed_drift_corr_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DriverConfig.{name} must be > 0, got {getattr(self, name)}")


MAX_REACTION_STEPS: Final = 8
WANDER_TERMS: Final = 3


@dataclass(frozen=True, eq=False)
class Drivers:
    """Parameters of N vehicles, one array each, (N,) unless stated.

    is_truck (bool), length_m, width_m, speed_factor, headway_s, accel_mps2,
    comfort_decel_mps2, min_gap_m, lateral_accel_mps2, reaction_steps (int),
    lag_s, pedal_noise_mps2, speed_drift, wander_amp_m / wander_wavenumber_radpm /
    wander_phase_rad (N, WANDER_TERMS); and the scenario-specific ones filled in
    by the caller: critical_gap_s, approach_speed_mps (speed at a yield line),
    dwell_s (time stopped at a stop line).
    """

    is_truck: np.ndarray
    length_m: FloatArray
    width_m: FloatArray
    speed_factor: FloatArray
    headway_s: FloatArray
    accel_mps2: FloatArray
    comfort_decel_mps2: FloatArray
    min_gap_m: FloatArray
    lateral_accel_mps2: FloatArray
    reaction_steps: IntArray
    lag_s: FloatArray
    pedal_noise_mps2: FloatArray
    speed_drift: FloatArray
    wander_amp_m: FloatArray
    wander_wavenumber_radpm: FloatArray
    wander_phase_rad: FloatArray
    critical_gap_s: FloatArray
    approach_speed_mps: FloatArray
    dwell_s: FloatArray
    stop_decel_mps2: FloatArray

    def __len__(self) -> int:
        return int(self.length_m.shape[0])


def _truncnorm(
    rng: np.random.Generator, spec: tuple[float, float, float, float], n: int
) -> FloatArray:
    mean, std, lo, hi = spec
    return np.clip(rng.normal(mean, std, n), lo, hi)


def sample_drivers(
    config: DriverConfig,
    rng: np.random.Generator,
    n: int,
    critical_gap_s: tuple[float, float, float, float],
    approach_speed_mps: tuple[float, float],
    dwell_s: tuple[float, float],
    truck_allowed: np.ndarray | None = None,
) -> Drivers:
    """Draw n drivers (always in the same order from `rng`, so a seed fixes them).
    truck_allowed (n,) bool: where False the vehicle is a car whatever the draw."""
    truck = rng.random(n) < config.truck_share
    if truck_allowed is not None:
        truck &= truck_allowed
    car_len = _truncnorm(rng, config.car_length_m, n)
    car_wid = _truncnorm(rng, config.car_width_m, n)
    truck_len = rng.uniform(*config.truck_length_m, n)
    truck_wid = rng.uniform(*config.truck_width_m, n)
    speed = _truncnorm(rng, config.speed_factor, n)
    headway = _truncnorm(rng, config.headway_s, n)
    accel = _truncnorm(rng, config.accel_mps2, n)
    decel = _truncnorm(rng, config.comfort_decel_mps2, n)
    gap = _truncnorm(rng, config.min_gap_m, n)
    lateral = _truncnorm(rng, config.lateral_accel_mps2, n)
    reaction = rng.integers(config.reaction_steps[0], config.reaction_steps[1] + 1, n)
    lag = rng.uniform(*config.lag_s, n)
    noise = rng.uniform(*config.pedal_noise_mps2, n)
    drift = rng.uniform(*config.speed_drift, n)
    amp_total = rng.uniform(*config.wander_amplitude_m, n)
    weights = rng.dirichlet(np.ones(WANDER_TERMS), n)
    wavelength = rng.uniform(*config.wander_wavelength_m, (n, WANDER_TERMS))
    phase = rng.uniform(0.0, 2 * np.pi, (n, WANDER_TERMS))
    crit = _truncnorm(rng, critical_gap_s, n)
    approach = rng.uniform(*approach_speed_mps, n)
    dwell = rng.uniform(*dwell_s, n)
    stop_decel = _truncnorm(rng, config.stop_decel_mps2, n)
    amp = amp_total[:, None] * weights * np.where(truck, 0.6, 1.0)[:, None]
    length: FloatArray = np.where(truck, truck_len, car_len)
    width: FloatArray = np.where(truck, truck_wid, car_wid)
    return Drivers(
        is_truck=truck,
        # boxes as the files write them (cm), so the simulated box is the written one
        length_m=np.round(length, 2),
        width_m=np.round(width, 2),
        speed_factor=np.where(truck, speed * config.truck_speed_factor, speed),
        headway_s=np.where(truck, headway + config.truck_headway_s, headway),
        accel_mps2=np.where(truck, accel * config.truck_accel_factor, accel),
        comfort_decel_mps2=decel,
        min_gap_m=gap,
        lateral_accel_mps2=np.where(truck, lateral * config.truck_lateral_factor, lateral),
        reaction_steps=reaction.astype(np.int64),
        lag_s=lag,
        pedal_noise_mps2=noise,
        speed_drift=drift,
        wander_amp_m=amp,
        wander_wavenumber_radpm=2 * np.pi / wavelength,
        wander_phase_rad=phase,
        critical_gap_s=crit,
        approach_speed_mps=approach,
        dwell_s=dwell,
        stop_decel_mps2=np.minimum(stop_decel, decel),
    )


# ---- the maths ----------------------------------------------------------------------


def desired_gap_m(
    speed_mps: FloatArray,
    approach_rate_mps: FloatArray,
    headway_s: FloatArray,
    accel_mps2: FloatArray,
    decel_mps2: FloatArray,
    min_gap_m: FloatArray,
) -> FloatArray:
    """IDM s*(v, dv), broadcasting (e.g. (N, 1) follower against (N, M) leaders)."""
    dyn = speed_mps * headway_s + speed_mps * approach_rate_mps / (
        2.0 * np.sqrt(accel_mps2 * decel_mps2)
    )
    return min_gap_m + np.maximum(dyn, 0.0)


def idm_accel_mps2(
    speed_mps: FloatArray,
    desired_speed_mps: FloatArray,
    accel_mps2: FloatArray,
    decel_mps2: FloatArray,
    interaction: FloatArray,
) -> FloatArray:
    """a (1 - (v/v0)^delta) - a interaction, interaction = max over leaders of
    (s*/s)^2. Above the desired speed the free-road term is the IIDM's (Treiber
    and Kesting 2013), -b (1 - (v0/v)^(a delta / b)): a driver over the speed
    it wants slows at most at its comfortable deceleration, not at a rate that
    grows without bound with v/v0."""
    v0 = np.maximum(desired_speed_mps, MIN_DESIRED_SPEED_MPS)
    ratio = speed_mps / v0
    under = accel_mps2 * (1.0 - ratio**IDM_DELTA)
    over = -decel_mps2 * (
        1.0
        - np.minimum(1.0 / np.maximum(ratio, 1e-9), 1.0) ** (accel_mps2 * IDM_DELTA / decel_mps2)
    )
    return np.where(ratio <= 1.0, under, over) - accel_mps2 * interaction


def lookahead_speed_mps(
    target_mps: FloatArray, ahead_m: FloatArray, decel_mps2: FloatArray
) -> FloatArray:
    """min over the look-ahead of sqrt(V(s')^2 + 2 b (s' - s)).

    target_mps (N, J) speed targets at distances ahead_m (N, J) (>= 0); decel (N,)."""
    reach = target_mps**2 + 2.0 * decel_mps2[:, None] * np.maximum(ahead_m, 0.0)
    return np.sqrt(reach.min(axis=1))


def anticipation_mps2(
    speed_mps: FloatArray,
    target_mps: FloatArray,
    ahead_m: FloatArray,
    plan_decel_mps2: FloatArray,
    lag_s: FloatArray,
) -> FloatArray:
    """(N,) braking for speed targets ahead (a curve, a lower limit, the speed to
    reach a yield line at), as drivers do it: the constant deceleration that
    reaches the most demanding target, need = max_j (v^2 - V_j^2) / (2 ds_j),
    with ds_j at least the distance covered while the lag passes (+ 2 m); applied
    from need = b_plan / 2, ramping to all of it at need = b_plan (so it blends
    with the free-road term instead of switching on). +inf (no bound) where no
    target needs it. Shapes as `lookahead_speed_mps`; speed, plan decel and lag (N,)."""
    v = speed_mps[:, None]
    room = np.maximum(ahead_m, 2.0 + v * lag_s[:, None])
    need = np.max(np.where(target_mps < v, (v**2 - target_mps**2) / (2.0 * room), 0.0), axis=1)
    ramp = np.clip(2.0 * need / plan_decel_mps2 - 1.0, 0.0, 1.0)
    return np.where(ramp > 0.0, -need * ramp, np.inf)


def safe_speed_mps(
    gap_m: FloatArray, leader_speed_mps: FloatArray, reaction_s: float, brake_mps2: float
) -> FloatArray:
    """The highest speed from which, reacting after `reaction_s` and braking at
    `brake_mps2`, a follower stops behind a leader braking as hard (Gipps 1981):
    v reaction + v^2 / 2B <= gap + v_l^2 / 2B."""
    bt = brake_mps2 * reaction_s
    reach = bt**2 + leader_speed_mps**2 + 2.0 * brake_mps2 * np.maximum(gap_m, 0.0)
    return -bt + np.sqrt(reach)
