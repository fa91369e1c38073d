"""Constant-velocity Kalman filter: the `cv` baseline predictor, the state
estimator for noisy histories, and an explicit-state online tracker.

Model (per agent, state x = [x, y, vx, vy] in world metres and m/s, one step
dt = FRAME_PERIOD_S):

    x_{k+1} = F x_k + w,  F = [[I, dt I], [0, I]],
    w ~ N(0, Q),          Q = accel_std^2 G G^T per axis, G = [dt^2 / 2, dt]
                          (discrete white-noise acceleration, filterpy's
                          Q_discrete_white_noise(dim=2, order_by_dim=False)),
    z_k = H x_k + v,      H = [I, 0], v ~ N(0, position_std^2 I).

Initialisation at the first observation z_0: x = [z_0, 0, 0], P = diag(
position_std^2, position_std^2, initial_speed_std^2, initial_speed_std^2);
where the observation also carries a velocity v_0 (the service's obs messages
do: INTERACTION's vx, vy), x = [z_0, v_0] with observed_speed_std^2 for the
velocity in P, so that an agent's first prediction is not one of standing
still.
The update is the standard form P' = (I - K H) P with the optimal gain K, the
same covariance as filterpy's Joseph form to rounding (the tests compare them),
in a third of the products.

Everything here is vectorised over N agents in numpy (the batched form);
`filterpy_filter` builds the identical filter as a filterpy KalmanFilter for one
agent, and the tests check the two agree.

Uses:
- `CvPredictor`: filter the history, predict F steps (mean and std);
- `CvRoutePredictor` (and the service's Kalman source, `along_paths_xy_m`):
  the same filter's prediction carried along the agent's path;
- `CvKalman.estimate`: clean current position, velocity, speed and heading of
  noisy histories (experiment III), plus the RTS-smoothed history. For this
  model the smoother leaves the last step's estimate unchanged (the smoothed
  and filtered estimates agree at the end of the window), so the current
  state is the filter's; the smoother cleans the past steps;
- `init` / `update` / `predict` on an explicit `KalmanState` for the service's
  track store (waymax-style: the state is a value, nothing is hidden).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from filterpy.kalman import KalmanFilter

from predictors.prediction import Prediction, Predictor
from replay.arrays import BoolArray, Float32Array, FloatArray, IntArray
from replay.path_bank import PathBank
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES, Sample, Source

MIN_HEADING_SPEED_MPS: Final = 0.5
_COFACTOR_SIGNS: Final = np.array([[1.0, -1.0], [-1.0, 1.0]])  # the 2x2 inverse's adjugate


@dataclass(frozen=True)
class KalmanConfig:
    """Noise levels of the constant-velocity model (module docstring).

    position_std_m: measurement noise (the 0.1 m jitter of experiment III);
    accel_std_mps2: process noise, the std of the unmodelled acceleration;
    initial_speed_std_mps: prior std of each velocity component at init;
    observed_speed_std_mps: its std at an init from an observed velocity.
    """

    frame_period_s: float = FRAME_PERIOD_S
    position_std_m: float = 0.1
    accel_std_mps2: float = 1.5
    initial_speed_std_mps: float = 15.0
    observed_speed_std_mps: float = 1.0

    def __post_init__(self) -> None:
        names = ("frame_period_s", "position_std_m", "accel_std_mps2")
        for name in (*names, "initial_speed_std_mps", "observed_speed_std_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"KalmanConfig.{name} must be > 0, got {getattr(self, name)}")

    @property
    def transition(self) -> FloatArray:
        """(4, 4) F."""
        dt = self.frame_period_s
        f = np.eye(4)
        f[0, 2] = f[1, 3] = dt
        return f

    @property
    def process_noise(self) -> FloatArray:
        """(4, 4) Q."""
        dt = self.frame_period_s
        g = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * self.accel_std_mps2**2
        q = np.zeros((4, 4))
        for axis in (0, 1):
            idx = np.ix_([axis, axis + 2], [axis, axis + 2])
            q[idx] = g
        return q

    @property
    def observation(self) -> FloatArray:
        """(2, 4) H."""
        return np.eye(2, 4)

    @property
    def observation_noise(self) -> FloatArray:
        """(2, 2) R."""
        return np.eye(2) * self.position_std_m**2

    @property
    def initial_covariance(self) -> FloatArray:
        """(4, 4) P at init."""
        return np.diag([self.position_std_m**2] * 2 + [self.initial_speed_std_mps**2] * 2)


DEFAULT_KALMAN: Final = KalmanConfig()


@dataclass(frozen=True, eq=False)
class KalmanState:
    """The filter's belief about N agents. mean (N, 4) [x, y, vx, vy];
    cov (N, 4, 4)."""

    mean: FloatArray
    cov: FloatArray

    def __post_init__(self) -> None:
        n = self.mean.shape[0]
        if self.mean.shape != (n, 4) or self.cov.shape != (n, 4, 4):
            raise ValueError(f"KalmanState: mean {self.mean.shape}, cov {self.cov.shape}")

    def __len__(self) -> int:
        return int(self.mean.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, KalmanState):
            return NotImplemented
        return np.array_equal(self.mean, other.mean) and np.array_equal(self.cov, other.cov)

    __hash__ = None  # type: ignore[assignment]

    @property
    def xy_m(self) -> FloatArray:
        """(N, 2)."""
        return self.mean[:, :2]

    @property
    def velocity_mps(self) -> FloatArray:
        """(N, 2)."""
        return self.mean[:, 2:]

    @property
    def speed_mps(self) -> FloatArray:
        """(N,)."""
        return np.hypot(self.mean[:, 2], self.mean[:, 3])

    @property
    def position_std_m(self) -> FloatArray:
        """(N, 2) marginal std of x and y."""
        return np.sqrt(np.stack([self.cov[:, 0, 0], self.cov[:, 1, 1]], -1))

    def select(self, index: slice | Sequence[int] | np.ndarray) -> KalmanState:
        return KalmanState(self.mean[index], self.cov[index])


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """Clean state of N agents from H-frame histories.

    xy_m (N, 2), velocity_mps (N, 2), speed_mps (N,), heading_rad (N,) at the
    last frame (heading: velocity direction; the fallback where slower than
    MIN_HEADING_SPEED_MPS); smoothed_xy_m / smoothed_velocity_mps (N, H, *) the
    RTS-smoothed history, NaN before an agent's first valid frame.
    """

    xy_m: FloatArray
    velocity_mps: FloatArray
    speed_mps: FloatArray
    heading_rad: FloatArray
    smoothed_xy_m: FloatArray
    smoothed_velocity_mps: FloatArray


class CvKalman:
    """The constant-velocity filter of the module docstring over N agents at once.
    Every method is a pure function of its arguments and `config`."""

    def __init__(self, config: KalmanConfig = DEFAULT_KALMAN) -> None:
        self.config = config
        self._f = config.transition
        self._q = config.process_noise
        self._r = config.observation_noise
        self._p0 = config.initial_covariance
        self._power_cache: dict[int, tuple[FloatArray, FloatArray]] = {}
        self._predict_cache: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}
        # F P F^T of every agent at once as one product: vec(F P F^T) = (F kron F) vec(P)
        self._ff_t = np.kron(self._f, self._f).T

    # ---- explicit-state online form ---------------------------------------------

    def init(
        self,
        observation_xy_m: FloatArray,
        velocity_mps: FloatArray | Float32Array | None = None,
    ) -> KalmanState:
        """The state after a first (N, 2) observation: at rest with an uncertain
        velocity, or at the observed (N, 2) velocity where it is finite."""
        z = np.asarray(observation_xy_m, dtype=np.float64).reshape(-1, 2)
        mean = np.zeros((len(z), 4))
        mean[:, :2] = z
        cov = np.empty((len(z), 4, 4))
        cov[:] = self._p0
        if velocity_mps is not None:
            v = np.asarray(velocity_mps, dtype=np.float64).reshape(-1, 2)
            known = np.isfinite(v).all(axis=1)
            mean[known, 2:] = v[known]
            var = self.config.observed_speed_std_mps**2
            cov[known, 2, 2] = cov[known, 3, 3] = var
        return KalmanState(mean, cov)

    def advance(self, state: KalmanState, steps: int = 1) -> KalmanState:
        """The prior `steps` frames later, without observations."""
        mean, cov = state.mean, state.cov
        n = len(state)
        for _ in range(steps):
            mean = mean @ self._f.T
            cov = (cov.reshape(n, 16) @ self._ff_t).reshape(n, 4, 4) + self._q
        return KalmanState(mean, cov)

    def correct(
        self, state: KalmanState, observation_xy_m: FloatArray, valid: BoolArray | None = None
    ) -> KalmanState:
        """Fold in (N, 2) observations of the current frame where `valid` (N,)."""
        z = np.asarray(observation_xy_m, dtype=np.float64).reshape(-1, 2)
        mean, cov = self._correct(state.mean, state.cov, z)
        if valid is not None:
            ok = np.asarray(valid, dtype=bool)
            mean = np.where(ok[:, None], mean, state.mean)
            cov = np.where(ok[:, None, None], cov, state.cov)
        return KalmanState(mean, cov)

    def advance_and_correct(
        self,
        mean: FloatArray,
        cov: FloatArray,
        steps: int,
        rows: IntArray,
        observation_xy_m: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """`advance` by `steps` (>= 1) of (N, 4) means and (N, 4, 4) covariances,
        then `correct` of these rows (R,) with their (R, 2) observations; new
        arrays (the track store's frame, without the states and selections)."""
        if steps < 1:
            raise ValueError(f"advance_and_correct: steps must be >= 1, got {steps}")
        n = len(mean)
        for _ in range(steps):
            mean = mean @ self._f.T
            cov = (cov.reshape(n, 16) @ self._ff_t).reshape(n, 4, 4) + self._q
        if len(rows):
            mean[rows], cov[rows] = self._correct(mean[rows], cov[rows], observation_xy_m)
        return mean, cov

    def _correct(
        self, mean: FloatArray, cov: FloatArray, z: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """With H = [I, 0], P H^T and S = H P H^T + R are slices of P, and S, 2 x 2,
        is inverted in closed form (np.linalg.inv costs more for 2 x 2s)."""
        s = cov[:, :2, :2] + self._r  # (N, 2, 2)
        det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
        s_inv = np.swapaxes(s[:, ::-1, ::-1], 1, 2) * _COFACTOR_SIGNS / det[:, None, None]
        gain = cov[:, :, :2] @ s_inv  # (N, 4, 2)
        innovation = z - mean[:, :2]
        corrected = mean + (gain @ innovation[:, :, None])[:, :, 0]
        return corrected, cov - gain @ cov[:, :2]  # (I - K H) P

    def update(
        self, state: KalmanState, observation_xy_m: FloatArray, valid: BoolArray | None = None
    ) -> KalmanState:
        """The state one frame later given that frame's (N, 2) observations (an
        agent whose `valid` is False is only advanced)."""
        return self.correct(self.advance(state), observation_xy_m, valid)

    def predict(
        self, state: KalmanState, steps: int = FUTURE_FRAMES, name: str = "cv"
    ) -> Prediction:
        """Mean and std of the position 1..steps frames ahead, (N, steps, 2): with
        F^k and the noise accumulated over k steps, Q_k = sum_{j<k} F^j Q F^jT,
        the prior k steps ahead is F^k m and F^k P F^kT + Q_k, all k at once."""
        pos_t, outer_t, noise = self._predict_terms(steps)
        n = len(state)
        mean = (state.mean @ pos_t).reshape(n, steps, 2)
        var = (state.cov.reshape(n, 16) @ outer_t).reshape(n, steps, 2) + noise
        return Prediction(mean, np.sqrt(var), None, predictor=name)

    def _predict_terms(self, steps: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """For k = 1..steps and each axis i: the rows of F^k giving the position,
        (4, 2 steps); their outer products, each flattened, (16, 2 steps), so that
        the variance sum_jl F^k_ij P_jl F^k_il of every agent is one product; the
        diagonal of Q_k (steps, 2). Cached per steps."""
        cached = self._predict_cache.get(steps)
        if cached is None:
            power, noise = self._powers(steps)
            pos = power[:, :2]  # (steps, 2, 4)
            outer = np.einsum("kij,kil->kijl", pos, pos).reshape(2 * steps, 16)
            diag = np.stack([noise[:, 0, 0], noise[:, 1, 1]], axis=-1)
            cached = (pos.reshape(2 * steps, 4).T.copy(), outer.T.copy(), diag)
            self._predict_cache[steps] = cached
        return cached

    def _powers(self, steps: int) -> tuple[FloatArray, FloatArray]:
        """(steps, 4, 4) F^k and Q_k for k = 1..steps (cached per steps)."""
        cached = self._power_cache.get(steps)
        if cached is None:
            power, noise = np.empty((steps, 4, 4)), np.empty((steps, 4, 4))
            f_k, q_k = np.eye(4), np.zeros((4, 4))
            for k in range(steps):
                f_k, q_k = self._f @ f_k, self._f @ q_k @ self._f.T + self._q
                power[k], noise[k] = f_k, q_k
            cached = self._power_cache[steps] = (power, noise)
        return cached

    # ---- whole histories -------------------------------------------------------

    def filter_history(
        self, history_xy_m: FloatArray, valid: BoolArray | None = None
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Filter (N, H, 2) histories, each initialised at its first valid frame and
        only advanced through invalid ones. Returns filtered means (N, H, 4),
        covariances (N, H, 4, 4) and `started` (N, H), False before the first
        valid frame (the arrays hold NaN there)."""
        xy = np.asarray(history_xy_m, dtype=np.float64)
        n, h = xy.shape[:2]
        ok = np.ones((n, h), bool) if valid is None else np.asarray(valid, dtype=bool)
        if not ok.any(axis=1).all():
            raise ValueError("every history needs at least one valid frame")
        means = np.full((n, h, 4), np.nan)
        covs = np.full((n, h, 4, 4), np.nan)
        started = np.cumsum(ok, axis=1) > 0
        z0 = np.where(ok[..., None], xy, 0.0)
        state = self.init(z0[:, 0])
        for t in range(h):
            fresh = started[:, t] & ~(started[:, t - 1] if t else np.zeros(n, bool))
            if t:
                state = self.update(state, z0[:, t], ok[:, t])
            if fresh.any():
                first = self.init(z0[:, t])
                state = KalmanState(
                    np.where(fresh[:, None], first.mean, state.mean),
                    np.where(fresh[:, None, None], first.cov, state.cov),
                )
            means[:, t] = np.where(started[:, t, None], state.mean, np.nan)
            covs[:, t] = np.where(started[:, t, None, None], state.cov, np.nan)
        return means, covs, started

    def smooth_history(
        self, history_xy_m: FloatArray, valid: BoolArray | None = None
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """RTS-smoothed means (N, H, 4) and covariances (N, H, 4, 4) of the
        filtered histories (see `filter_history`; NaN before the first valid frame)."""
        means, covs, started = self.filter_history(history_xy_m, valid)
        sm, sp = means.copy(), covs.copy()
        f, q = self._f, self._q
        for k in range(means.shape[1] - 2, -1, -1):
            on = started[:, k]
            if not on.any():
                continue
            mk, pk = means[on, k], covs[on, k]
            p_pred = f @ pk @ f.T + q
            gain = pk @ f.T @ np.linalg.inv(p_pred)
            sm[on, k] = mk + np.einsum("nij,nj->ni", gain, sm[on, k + 1] - mk @ f.T)
            sp[on, k] = pk + gain @ (sp[on, k + 1] - p_pred) @ np.swapaxes(gain, 1, 2)
        return sm, sp, started

    def filter_state(self, history_xy_m: FloatArray, valid: BoolArray | None = None) -> KalmanState:
        """The filtered state at the last frame of (N, H, 2) histories."""
        means, covs, _ = self.filter_history(history_xy_m, valid)
        return KalmanState(means[:, -1], covs[:, -1])

    def estimate(
        self,
        history_xy_m: FloatArray,
        valid: BoolArray | None = None,
        fallback_heading_rad: FloatArray | None = None,
    ) -> StateEstimate:
        """Clean current state and smoothed history of (N, H, 2) noisy histories
        (see StateEstimate). fallback_heading_rad (N,), e.g. the reference path's
        heading, is used for agents slower than MIN_HEADING_SPEED_MPS."""
        sm, _, _ = self.smooth_history(history_xy_m, valid)
        velocity = sm[:, -1, 2:]
        speed = np.hypot(velocity[:, 0], velocity[:, 1])
        heading = np.arctan2(velocity[:, 1], velocity[:, 0])
        if fallback_heading_rad is not None:
            slow = speed < MIN_HEADING_SPEED_MPS
            heading = np.where(slow, np.asarray(fallback_heading_rad, dtype=np.float64), heading)
        return StateEstimate(
            xy_m=sm[:, -1, :2],
            velocity_mps=velocity,
            speed_mps=speed,
            heading_rad=heading,
            smoothed_xy_m=sm[..., :2],
            smoothed_velocity_mps=sm[..., 2:],
        )


def filterpy_filter(config: KalmanConfig, first_xy_m: FloatArray) -> KalmanFilter:
    """One agent's filter as a filterpy KalmanFilter, initialised at its first
    (2,) observation; identical to CvKalman (the reference the tests compare to)."""
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F = config.transition
    kf.Q = config.process_noise
    kf.H = config.observation
    kf.R = config.observation_noise
    kf.x = np.r_[np.asarray(first_xy_m, dtype=np.float64), 0.0, 0.0]
    kf.P = config.initial_covariance.copy()
    return kf


class CvPredictor(Predictor):
    """The `cv` baseline: filter each target's history, predict F steps at
    constant velocity with the filter's growing uncertainty."""

    name = Source.CV

    def __init__(
        self, config: KalmanConfig = DEFAULT_KALMAN, future_frames: int = FUTURE_FRAMES
    ) -> None:
        self.kalman = CvKalman(config)
        self.future_frames = future_frames

    def predict_histories(
        self, history_xy_m: FloatArray, valid: BoolArray | None = None
    ) -> Prediction:
        """(N, H, 2) world histories -> the prediction of each agent."""
        state = self.kalman.filter_state(history_xy_m, valid)
        return self.kalman.predict(state, self.future_frames, self.name)

    def predict_samples(self, samples: Sequence[Sample]) -> Prediction:
        if not samples:
            raise ValueError("predict_samples needs at least one sample")
        return self.predict_histories(np.stack([s.history_xy_m for s in samples]))


def along_paths_xy_m(
    bank: PathBank,
    which: IntArray,
    xy_m: FloatArray,
    speed_mps: FloatArray,
    steps: int = FUTURE_FRAMES,
    s_hint_m: FloatArray | None = None,
    window_m: FloatArray | float = 0.0,
) -> FloatArray:
    """(N, steps, 2) the constant-velocity prediction of N filtered states
    (positions (N, 2), speeds (N,)) along their paths (bank rows `which` (N,)):
    each step as far along the path as the speed goes, |v| t from the
    position's Frenet projection (with `PathBank.project`'s optional hints),
    at the lateral offset the agent has now."""
    travelled = speed_mps[:, None] * FRAME_PERIOD_S * np.arange(1, steps + 1)
    return bank.carried(which, xy_m, travelled, s_hint_m, window_m)


class CvRoutePredictor(Predictor):
    """The `cv_route` baseline: the service's Kalman source offline. The
    filter of `CvPredictor` over each target's history, its prediction carried
    along the target's reference path (`along_paths_xy_m`); the std stays the
    filter's."""

    name = "cv_route"

    def __init__(
        self, config: KalmanConfig = DEFAULT_KALMAN, future_frames: int = FUTURE_FRAMES
    ) -> None:
        self.kalman = CvKalman(config)
        self.future_frames = future_frames

    def predict_samples(self, samples: Sequence[Sample]) -> Prediction:
        if not samples:
            raise ValueError("predict_samples needs at least one sample")
        state = self.kalman.filter_state(np.stack([s.history_xy_m for s in samples]))
        straight = self.kalman.predict(state, self.future_frames, self.name)
        bank, which = PathBank.of([s.reference_path for s in samples])
        mean = along_paths_xy_m(bank, which, state.xy_m, state.speed_mps, self.future_frames)
        return Prediction(mean, straight.std_xy_m, None, predictor=self.name)
