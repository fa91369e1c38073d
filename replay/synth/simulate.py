"""The traffic simulation: vehicles on routes, stepped at 10 Hz, vectorised over vehicles.

State per vehicle: route, arc length s of its box centre along the route's
centreline, speed v, actual acceleration a (the car's, after the driver's delay
and lag), the driver's delayed commands, a pedal-noise state and a line state.
One step (dt = 0.1 s, the frame period of the files):

1. Leaders. Every other vehicle b is looked up in the projection tables of
   `network.py` at its grid point: if its box overlaps my lane (lateral offset
   against half widths, its heading taken into account) and it is ahead, it is a
   leader at gap = its rear - my front along my route. Before a merge, a vehicle
   that has committed to the merge and will reach the merge point before me is a
   *projected* leader at gap = my distance to the merge - its distance - half
   lengths (so merging traffic slots in smoothly; I brake for it at most at my
   comfortable deceleration).
2. Lines. A driver before a yield point checks gap acceptance against the
   committed vehicles on the routes it gives way to at its next zone (`rules.py`):
   each must either clear the merge point before I reach it (it will be my
   leader) or reach it my critical gap after me and be able to slow to my speed
   gently. Refused, the line is a standing obstacle; accepted where the driver
   could no longer stop comfortably, it commits. At a stop line every vehicle
   stops (v = 0), dwells, then waits until no vehicle on a conflicting route
   that is inside (past its line, not yet clear) or that stopped before it
   (first come, first served; ties by id) remains.
3. Command: IDM against the most restrictive leader plus OU pedal noise, the
   desired speed from the look-ahead (curves, limits, approach speed, each
   scaled by a slowly drifting factor; `drivers.py`). It acts after the
   driver's reaction delay through a first-order lag and a jerk limit; braking
   for lines and for speed targets ahead needs no reaction (they do not move)
   and skips the delay; a Gipps bound against physical leaders caps everything
   (the reflex), and |a| <= MAX_BRAKE_MPS2.
4. Motion: s and v advance ballistically (never backwards). The box centre is
   the centreline point at s shifted by the driver's lateral wander d(s); the
   written velocity is the time derivative of that point, v ((1 - kappa d) t +
   d'(s) n), and the heading its direction (the path's heading when stopped).

Vehicles enter at a route's start (rear at s = 0) when their arrival is due and
the entry lane has room (else they queue outside the map), and leave when their
front reaches the route's end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from replay.arrays import FloatArray, IntArray
from replay.maps import RoadMap, Route
from replay.synth.drivers import (
    LOOKAHEAD_M,
    MAX_BRAKE_MPS2,
    MAX_REACTION_STEPS,
    MIN_GAP_M,
    WANDER_TERMS,
    Drivers,
    anticipation_mps2,
    desired_gap_m,
    idm_accel_mps2,
    lookahead_speed_mps,
    safe_speed_mps,
    sample_drivers,
)
from replay.synth.maps_builtin import build_map
from replay.synth.network import RouteNetwork
from replay.synth.rules import (
    FREE,
    START_ACCEL_FACTOR,
    STOPPED,
    STOPPING,
    WAITING,
    YIELDING,
    accept_gap,
    body_leaders,
    kinematic_time_s,
    my_turn,
)
from replay.synth.scenario import ScenarioConfig
from replay.types import (
    FRAME_PERIOD_MS,
    FRAME_PERIOD_S,
    AgentKey,
    AgentType,
    Recording,
    Track,
    TrackFormat,
)

DT_S: Final = FRAME_PERIOD_S
PROJECTION_RANGE_M: Final = 40.0
TRUCK_MIN_RADIUS_M: Final = 15.0
YIELD_CHECK_M: Final = 8.0  # gap acceptance starts this far + 1.5 x stopping distance ahead
STOP_CAPTURE_SPEED_MPS: Final = 0.2  # slower than this, within STOP_CAPTURE_M: stopped
STOP_CAPTURE_M: Final = 1.0
GIPPS_MIN_GAP_M: Final = 0.5
MAX_JERK_MPS3: Final = 10.0  # how fast a foot moves between pedals; the reflex may exceed it
STANDSTILL_MIN_ACCEL_MPS2: Final = -1.0
PLANNING_DECEL_FACTOR: Final = 0.35  # drivers plan curve and approach slowing gently, early

# one driver's parameters under the fleet's field names: scalars (Python or numpy;
# bool is_truck, int react) and the (WANDER_TERMS,) wander arrays
DriverParams = dict[str, float | np.number[Any] | FloatArray]


class SimulationError(RuntimeError):
    """The simulation could not finish (a vehicle never left: deadlock)."""


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """A generated recording and what produced it. assignment: track id -> route;
    arrivals: vehicles that arrived (including during warm-up); simulated_s: the
    simulated time including warm-up and drain."""

    recording: Recording
    assignment: dict[int, Route]
    road_map: RoadMap
    arrivals: int
    simulated_s: float


@dataclass
class _Arrivals:
    """Pre-drawn arrivals in time order: time_s, entry index, route index, driver index."""

    time_s: FloatArray
    entry: IntArray
    route: IntArray


class Simulator:
    """Runs one scenario (`ScenarioConfig`) on a map; `run()` returns the result."""

    def __init__(self, config: ScenarioConfig, road_map: RoadMap | None = None) -> None:
        self.config = config
        self.road_map = road_map if road_map is not None else build_map(config.map_name)
        self.net = RouteNetwork.build(self.road_map)
        traffic = config.traffic_config
        seeds = np.random.SeedSequence(config.seed).spawn(3)
        self._rng_noise = np.random.default_rng(seeds[2])
        self.arrivals = self._draw_arrivals(np.random.default_rng(seeds[0]))
        approach = traffic.approach_speed_mps or (1e3, 1e3)  # no slowing
        # a 12 m box on a tight turn sweeps far outside its lane: trucks only take
        # routes whose tightest radius is at least TRUCK_MIN_RADIUS_M
        radius = 1.0 / np.maximum(np.abs(self.net.curvature_per_m).max(axis=1), 1e-9)
        truck_ok = (radius >= TRUCK_MIN_RADIUS_M)[self.arrivals.route]
        self.drivers: Drivers = sample_drivers(
            config.driver,
            np.random.default_rng(seeds[1]),
            len(self.arrivals.time_s),
            traffic.critical_gap_s,
            approach,
            traffic.dwell_s,
            truck_ok,
        )
        net = self.net
        self.route_entry = np.array(
            [self.entries.index(net.road_map.routes[r].entry) for r in net.route_ids]
        )
        self.has_yield = ~np.isnan(net.yield_s_m)
        self.has_stop = ~np.isnan(net.stop_s_m)
        self._v_curve_unit = 1.0 / np.sqrt(np.maximum(np.abs(net.curvature_per_m), 1e-6))
        self._look_j = int(LOOKAHEAD_M / net.step_m.min())
        self.t_step = 0
        self._vehicles: dict[int, tuple[int, bool, float, float]] = {}  # route, truck, L, W
        self.fleet: dict[str, np.ndarray] = {}
        self._empty_fleet()

    # ---- set-up ---------------------------------------------------------------

    @property
    def entries(self) -> list[str]:
        return list(dict.fromkeys(r.entry for r in self.road_map.routes.values()))

    def _draw_arrivals(self, rng: np.random.Generator) -> _Arrivals:
        traffic = self.config.traffic_config
        unknown = sorted(set(traffic.entry_flow_vph) - set(self.entries)) + sorted(
            set(traffic.route_weights) - set(self.road_map.routes)
        )
        if unknown:
            raise ValueError(
                f"traffic names entries or routes not on map {self.road_map.name!r}: {unknown}"
            )
        horizon_s = self.config.warmup_s + 60.0 * self.config.minutes
        times, entries, routes = [], [], []
        for e, entry in enumerate(self.entries):
            flow = traffic.entry_flow_vph.get(entry, 0.0) * self.config.density / 3600.0
            candidates = [
                k
                for k, r in enumerate(self.net.route_ids)
                if self.road_map.routes[r].entry == entry
            ]
            weights = np.array(
                [traffic.route_weights.get(self.net.route_ids[k], 0.0) for k in candidates]
            )
            if flow <= 0:
                continue
            if weights.sum() <= 0:
                raise ValueError(f"entry {entry!r} has traffic but no route with weight > 0")
            n_max = int(flow * horizon_s + 10 * np.sqrt(flow * horizon_s) + 20)
            t = np.cumsum(rng.exponential(1.0 / flow, n_max))
            t = t[t < horizon_s]
            times.append(t)
            entries.append(np.full(len(t), e))
            routes.append(
                np.array(candidates)[rng.choice(len(candidates), len(t), p=weights / weights.sum())]
            )
        if not times:
            return _Arrivals(np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))
        time_s = np.concatenate(times)
        order = np.argsort(time_s, kind="stable")
        return _Arrivals(
            time_s[order], np.concatenate(entries)[order], np.concatenate(routes)[order]
        )

    _FLOAT_FIELDS = (
        "s",
        "v",
        "a",
        "noise",
        "drift",
        "dwell_left",
        "arrival_t",
        "length",
        "width",
        "speed_factor",
        "headway",
        "accel",
        "decel",
        "min_gap",
        "lateral",
        "lag",
        "noise_std",
        "drift_std",
        "crit_gap",
        "approach",
        "dwell",
        "stop_decel",
    )

    def _empty_fleet(self) -> None:
        f = {k: np.zeros(0) for k in self._FLOAT_FIELDS}
        f.update(
            vid=np.zeros(0, np.int64),
            route=np.zeros(0, np.int64),
            state=np.zeros(0, np.int64),
            react=np.zeros(0, np.int64),
            buf=np.zeros((0, MAX_REACTION_STEPS + 1)),
            w_amp=np.zeros((0, WANDER_TERMS)),
            w_k=np.zeros((0, WANDER_TERMS)),
            w_phase=np.zeros((0, WANDER_TERMS)),
        )
        self.fleet = f

    def _driver_row(self, k: int) -> DriverParams:
        """The parameters of pre-drawn driver k, under the fleet's field names."""
        d = self.drivers
        return {
            "length": d.length_m[k], "width": d.width_m[k], "speed_factor": d.speed_factor[k],
            "headway": d.headway_s[k], "accel": d.accel_mps2[k],
            "decel": d.comfort_decel_mps2[k], "min_gap": d.min_gap_m[k],
            "lateral": d.lateral_accel_mps2[k], "lag": d.lag_s[k],
            "noise_std": d.pedal_noise_mps2[k], "drift_std": d.speed_drift[k],
            "crit_gap": d.critical_gap_s[k],
            "approach": d.approach_speed_mps[k], "dwell": d.dwell_s[k],
            "stop_decel": d.stop_decel_mps2[k], "react": d.reaction_steps[k],
            "w_amp": d.wander_amp_m[k], "w_k": d.wander_wavenumber_radpm[k],
            "w_phase": d.wander_phase_rad[k], "is_truck": bool(d.is_truck[k]),
        }  # fmt: skip

    def _spawn(self, vid: int, route: int, speed_mps: float, params: DriverParams) -> None:
        """Append a vehicle, rear at the route's start."""
        state = YIELDING if self.has_yield[route] else STOPPING if self.has_stop[route] else FREE
        new = {k: v for k, v in params.items() if k not in ("w_amp", "w_k", "w_phase", "is_truck")}
        new.update(
            s=float(params["length"]) / 2, v=speed_mps, a=0.0, noise=0.0, drift=0.0,
            dwell_left=params["dwell"], arrival_t=np.inf, vid=vid, route=route, state=state,
        )  # fmt: skip
        f = self.fleet
        for k, value in new.items():
            f[k] = np.r_[f[k], value]
        f["buf"] = np.concatenate([f["buf"], np.zeros((1, f["buf"].shape[1]))])
        for k in ("w_amp", "w_k", "w_phase"):
            f[k] = np.concatenate([f[k], np.asarray(params[k], dtype=np.float64)[None]])
        self._vehicles[vid] = (route, bool(params["is_truck"]), float(params["length"]),
                               float(params["width"]))  # fmt: skip

    def typical_driver(self) -> DriverParams:
        """A car with the mean of every parameter distribution, no pedal noise and no
        wander: the driver of scripted scenes (`place`)."""
        cfg, traffic = self.config.driver, self.config.traffic_config
        approach = traffic.approach_speed_mps or (1e3, 1e3)
        return {
            "length": cfg.car_length_m[0], "width": cfg.car_width_m[0],
            "speed_factor": cfg.speed_factor[0], "headway": cfg.headway_s[0],
            "accel": cfg.accel_mps2[0], "decel": cfg.comfort_decel_mps2[0],
            "min_gap": cfg.min_gap_m[0], "lateral": cfg.lateral_accel_mps2[0],
            "lag": float(np.mean(cfg.lag_s)), "noise_std": 0.0, "drift_std": 0.0,
            "crit_gap": traffic.critical_gap_s[0], "approach": float(np.mean(approach)),
            "dwell": float(np.mean(traffic.dwell_s)),
            "stop_decel": min(cfg.stop_decel_mps2[0], cfg.comfort_decel_mps2[0]),
            "react": int(round(np.mean(cfg.reaction_steps))),
            "w_amp": np.zeros(WANDER_TERMS), "w_k": np.ones(WANDER_TERMS),
            "w_phase": np.zeros(WANDER_TERMS), "is_truck": False,
        }  # fmt: skip

    def place(
        self, route_id: str, s_m: float, speed_mps: float, **params: float | FloatArray
    ) -> int:
        """Put a vehicle on a route now, its centre at s_m, with `typical_driver()`
        parameters except those given (fleet field names: speed_factor, accel,
        headway, dwell, ...). For scripted scenes and tests; returns its id."""
        base = self.typical_driver()
        unknown = set(params) - set(base)
        if unknown:
            raise ValueError(f"place: unknown driver parameters {sorted(unknown)}")
        base.update(params)
        vid = len(self.arrivals.time_s) + len(self._vehicles)
        route = self.net.index(route_id)
        self._spawn(vid, route, speed_mps, base)
        self.fleet["s"][-1] = s_m
        front = s_m + float(base["length"]) / 2  # placed past its line: already through it
        line = np.nanmin([self.net.yield_s_m[route], self.net.stop_s_m[route], np.inf])
        if front > line:
            self.fleet["state"][-1] = FREE
        return vid

    def vehicle(self, vid: int) -> dict[str, float] | None:
        """s_m, speed_mps, accel_mps2 and line state of a vehicle, None once it has left."""
        f = self.fleet
        hit = np.flatnonzero(f["vid"] == vid)
        if len(hit) == 0:
            return None
        i = int(hit[0])
        return {"s_m": float(f["s"][i]), "speed_mps": float(f["v"][i]),
                "accel_mps2": float(f["a"][i]), "state": int(f["state"][i])}  # fmt: skip

    def _keep(self, mask: np.ndarray) -> None:
        for k in self.fleet:
            self.fleet[k] = self.fleet[k][mask]

    # ---- per-step pieces ------------------------------------------------------

    def _lookahead(self, f: dict[str, np.ndarray], s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(N,) the look-ahead desired speed v0 and (N,) the anticipated braking for
        the speed targets ahead (drivers.py): the speed limit x speed factor, the
        curve speed sqrt(a_lat / |kappa|), both x (1 + drift), and for a driver
        before a yield point its approach speed there."""
        net, r = self.net, f["route"]
        h = net.step_m[r]
        k0 = np.floor(s / h).astype(np.int64)
        idx = np.minimum(
            k0[:, None] + np.arange(self._look_j)[None, :], net.n_points[r][:, None] - 1
        )
        ahead = idx * h[:, None] - s[:, None]
        target = np.minimum(
            f["speed_factor"][:, None] * net.speed_limit_mps[r[:, None], idx],
            np.sqrt(f["lateral"])[:, None] * self._v_curve_unit[r[:, None], idx],
        ) * (1.0 + f["drift"][:, None])
        to_line = net.yield_s_m[r] - (s + f["length"] / 2)
        approaching = (f["state"] == YIELDING) & (to_line > -1.0)
        target = np.concatenate([target, np.where(approaching, f["approach"], np.inf)[:, None]], 1)
        ahead = np.concatenate(
            [ahead, np.where(approaching, np.maximum(to_line, 0.0), 0.0)[:, None]], 1
        )
        plan = PLANNING_DECEL_FACTOR * f["decel"]
        v0 = lookahead_speed_mps(target, ahead, plan)
        return v0, anticipation_mps2(f["v"], target, ahead, plan, f["lag"])

    def pose(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """World (N, 2) box centres, (N, 2) velocities and (N,) headings of the fleet."""
        f, net = self.fleet, self.net
        r, s, v = f["route"], f["s"], f["v"]
        h = net.step_m[r]
        kf = np.clip(s / h, 0.0, net.n_points[r] - 1.000001)
        k0 = np.floor(kf).astype(np.int64)
        w = (kf - k0)[:, None]
        xy = (1 - w) * net.xy_m[r, k0] + w * net.xy_m[r, k0 + 1]
        t = (1 - w) * net.tangent[r, k0] + w * net.tangent[r, k0 + 1]
        t /= np.hypot(t[:, 0], t[:, 1])[:, None]
        kappa = (1 - w[:, 0]) * net.curvature_per_m[r, k0] + w[:, 0] * net.curvature_per_m[
            r, k0 + 1
        ]
        n = np.stack([-t[:, 1], t[:, 0]], axis=1)
        arg = f["w_k"] * s[:, None] + f["w_phase"]
        d = np.sum(f["w_amp"] * np.sin(arg), axis=1)
        dd = np.sum(f["w_amp"] * f["w_k"] * np.cos(arg), axis=1)
        along = 1.0 - kappa * d
        pos = xy + d[:, None] * n
        vel = v[:, None] * (along[:, None] * t + dd[:, None] * n)
        heading = np.arctan2(t[:, 1], t[:, 0]) + np.arctan2(dd, along)
        heading = (heading + np.pi) % (2 * np.pi) - np.pi
        return pos, vel, heading

    def _wander(self, f: dict[str, np.ndarray]) -> FloatArray:
        return np.sum(f["w_amp"] * np.sin(f["w_k"] * f["s"][:, None] + f["w_phase"]), axis=1)

    def step(self) -> None:
        """Advance every vehicle by DT_S (module docstring)."""
        f, net = self.fleet, self.net
        n = len(f["s"])
        if n == 0:
            self.t_step += 1
            return
        r, s, v = f["route"], f["s"], f["v"]
        length, state = f["length"], f["state"]
        front, rear = s + length / 2, s - length / 2
        wander = self._wander(f)
        now_s = self.t_step * DT_S

        # ---- physical leaders: b (columns) seen from a (rows) on a's route
        ra, rb = r[:, None], r[None, :]
        gap_phys, v_phys, phys = body_leaders(net, f, front, wander)

        # ---- zones: a's next zone with b's route that a has not cleared yet
        clear = net.clear_m[ra, rb]  # (N, N, Z)
        z = np.minimum(np.sum(clear < rear[:, None, None], axis=2), clear.shape[2] - 1)
        zone_ok = net.partner[ra, rb, z] >= 0
        pz = np.maximum(net.partner[ra, rb, z], 0)
        merge_a = net.merge_m[ra, rb, z]
        merge_b = net.merge_m[rb, ra, pz]
        da = merge_a - s[:, None]
        db = merge_b - s[None, :]
        # who reaches the merge first (each speeding up as a merging driver counts on)
        accel_est = START_ACCEL_FACTOR * f["accel"]
        t_a = kinematic_time_s(da, v[:, None], accel_est[:, None])
        t_b = kinematic_time_s(db, v[None, :], accel_est[None, :])
        first = t_b < t_a
        # Two cars each in the other's lane ahead (side by side where lanes join):
        # the one that would reach the merge later gives way, else the later one.
        mutual = phys & phys.T
        if mutual.any():
            later = f["vid"][:, None] > f["vid"][None, :]
            order = np.where(np.isnan(t_a) | np.isnan(t_b) | (t_a == t_b), later, first)
            phys &= ~mutual | order
        committed = state == FREE
        proj = (
            zone_ok
            & (da > 0)
            & (db > 0)
            & first
            & (da < PROJECTION_RANGE_M)
            & committed[:, None]
            & committed[None, :]
            & ~phys
            & ~phys.T  # it is not my leader-to-be if I am already in its lane ahead
        )
        np.fill_diagonal(proj, False)
        gap_proj = da - db - (length[:, None] + length[None, :]) / 2

        # ---- lines
        line_s = np.where(state == YIELDING, net.yield_s_m[r], net.stop_s_m[r])
        to_line = line_s - front
        yielding = state == YIELDING
        blocked = np.zeros(n, dtype=bool)
        if yielding.any():
            check = v**2 / (2 * f["decel"]) * 1.5 + YIELD_CHECK_M
            rows = np.flatnonzero(yielding & (to_line < check))
            if len(rows):
                accept = accept_gap(net, rows, f, z, zone_ok, pz)
                can_stop = v[rows] ** 2 / (2 * f["decel"][rows]) < to_line[rows] - 0.5
                state[rows[accept & ~can_stop]] = FREE
                blocked[rows[~accept]] = True
        line_obstacle = blocked | (state == STOPPING)
        a_line = np.full(n, np.inf)
        v_line = np.full(n, np.inf)
        if line_obstacle.any():
            # Stop with the front on the line: at the constant deceleration that
            # takes (from where the car will be once the lag has passed), once
            # that exceeds the driver's threshold; and never speed up towards a
            # line beyond the speed that threshold could still stop from.
            room = np.maximum(to_line - 0.5 * v * f["lag"], 0.05)
            need = v**2 / (2.0 * room)
            brake = line_obstacle & ((need >= f["stop_decel"]) | (to_line < 0.3))
            a_line = np.where(brake, -need, np.inf)
            v_line = np.where(
                line_obstacle, np.sqrt(2.0 * f["stop_decel"] * np.maximum(to_line, 0.0)), np.inf
            )

        # a car held by a line needs no leader beyond it
        phys &= ~(line_obstacle[:, None] & (gap_phys > to_line[:, None] + 0.5))

        # ---- IDM interaction with every leader
        gaps = np.where(phys, gap_phys, np.where(proj, gap_proj, np.inf))
        lead_v = np.where(phys, v_phys, v[None, :])
        s_star = desired_gap_m(
            v[:, None],
            v[:, None] - lead_v,
            f["headway"][:, None],
            f["accel"][:, None],
            f["decel"][:, None],
            f["min_gap"][:, None],
        )
        terms = (s_star / np.maximum(gaps, MIN_GAP_M)) ** 2
        inter = np.where(phys, terms, 0.0).max(axis=1)
        # A projected leader is not in my lane yet: I make room for it, but at no
        # more than my comfortable deceleration (the gap acceptance left room for that).
        inter_proj = np.where(proj, terms, 0.0).max(axis=1)
        inter_proj = np.minimum(inter_proj, 1.0 + f["decel"] / f["accel"])
        inter = np.maximum(inter, inter_proj)

        # ---- command, delay, lag, reflex
        v0, a_plan = self._lookahead(f, s)
        v0 = np.minimum(v0, v_line)
        a_line = np.minimum(a_line, a_plan)  # both anticipate fixed things: no reaction needed
        a_idm = idm_accel_mps2(v, v0, f["accel"], f["decel"], inter)
        xi = self._rng_noise.standard_normal((2, n))
        for key, std, tau, x in (
            ("noise", f["noise_std"], self.config.driver.pedal_noise_corr_s, xi[0]),
            ("drift", f["drift_std"], self.config.driver.speed_drift_corr_s, xi[1]),
        ):
            f[key] += -f[key] * DT_S / tau + std * np.sqrt(2 * DT_S / tau) * x
        # the driver's intention includes the line, so a car held at a line does
        # not store up 'go' commands that would fire once it may leave
        a_cmd = np.minimum(a_idm + f["noise"] * np.minimum(v / 2.0, 1.0), a_line)
        buf = f["buf"]
        depth = buf.shape[1]
        buf[:, self.t_step % depth] = a_cmd
        a_delayed = buf[np.arange(n), (self.t_step - f["react"]) % depth]
        # lines do not move: braking for one needs no reaction, only the lag
        a_new = f["a"] + DT_S / f["lag"] * (np.minimum(a_delayed, a_line) - f["a"])
        a_new = np.clip(a_new, f["a"] - MAX_JERK_MPS3 * DT_S, f["a"] + MAX_JERK_MPS3 * DT_S)
        if phys.any():
            gap_min = np.where(phys, gap_phys - GIPPS_MIN_GAP_M, np.inf)
            v_safe = safe_speed_mps(gap_min, v_phys, DT_S, MAX_BRAKE_MPS2).min(axis=1)
            a_new = np.minimum(a_new, (v_safe - v) / DT_S)
        a_new = np.clip(a_new, -MAX_BRAKE_MPS2, f["accel"] * 1.5)

        # ---- stop lines: capture, dwell, turn
        dwelling = state == STOPPED  # standing since an earlier step
        f["dwell_left"][dwelling] -= DT_S
        state[dwelling & (f["dwell_left"] <= 1e-9)] = WAITING
        stopping = state == STOPPING
        capture = stopping & (v < STOP_CAPTURE_SPEED_MPS) & (to_line < STOP_CAPTURE_M)
        state[capture] = STOPPED
        f["arrival_t"][capture] = now_s
        waiting = np.flatnonzero(state == WAITING)
        if len(waiting):
            go = my_turn(net, waiting, f, z, zone_ok, pz)
            state[waiting[go]] = FREE
        held = (state == STOPPED) | (state == WAITING)

        # ---- motion
        v_next = v + a_new * DT_S
        halted = v_next <= 0.0
        ds = np.where(
            halted, v**2 / (2.0 * np.maximum(-a_new, 1e-6)), v * DT_S + 0.5 * a_new * DT_S**2
        )
        v_next = np.maximum(v_next, 0.0)
        a_state = np.where(halted, np.maximum(a_new, STANDSTILL_MIN_ACCEL_MPS2), a_new)
        f["s"] = s + np.where(held | capture, 0.0, ds)
        f["v"] = np.where(held | capture, 0.0, v_next)
        f["a"] = np.where(held | capture, 0.0, a_state)
        f["state"] = state
        self.t_step += 1
        gone = f["s"] + f["length"] / 2 >= net.length_m[r]
        if gone.any():
            self._keep(~gone)

    def _try_spawns(self, next_arrival: int, pending: list[list[int]]) -> int:
        """Queue the arrivals now due and let in those whose entry lane has room."""
        now = self.t_step * DT_S
        arr = self.arrivals
        while next_arrival < len(arr.time_s) and arr.time_s[next_arrival] <= now + 1e-9:
            pending[int(arr.entry[next_arrival])].append(next_arrival)
            next_arrival += 1
        f = self.fleet
        for e, queue in enumerate(pending):
            if not queue:
                continue
            k = queue[0]
            d = self.drivers
            here = self.route_entry[f["route"]] == e
            rear = f["s"] - f["length"] / 2
            near = here & (rear < 80.0)
            gap = np.min(rear[near]) - d.length_m[k] if near.any() else np.inf
            lead_v = float(f["v"][near][np.argmin(rear[near])]) if near.any() else np.inf
            if gap < d.min_gap_m[k] + 0.5:
                continue
            r = int(arr.route[k])
            net = self.net
            lim = d.speed_factor[k] * net.speed_limit_mps[r, 0]
            v_eq = max((gap - d.min_gap_m[k]) / d.headway_s[k], 0.0)
            speed = float(min(lim, v_eq, lead_v + 0.5 * np.sqrt(max(gap, 0.0))))
            self._spawn(k, r, speed, self._driver_row(k))
            queue.pop(0)
            # the look-ahead (curves, yield approach) applies from the first step
            f = self.fleet
            last = len(f["s"]) - 1
            v0 = self._lookahead({key: val[last:] for key, val in f.items()}, f["s"][last:])[0][0]
            f["v"][last] = min(f["v"][last], v0)
        return next_arrival

    # ---- the run --------------------------------------------------------------

    def run(self) -> SimulationResult:
        cfg = self.config
        warmup_steps = int(round(cfg.warmup_s / DT_S))
        arrivals_end = cfg.warmup_s + 60.0 * cfg.minutes
        limit_steps = int(round((arrivals_end + cfg.drain_limit_s) / DT_S))
        pending: list[list[int]] = [[] for _ in self.entries]
        next_arrival = 0
        rec_vid: list[IntArray] = []
        rec_frame: list[IntArray] = []
        rec_data: list[FloatArray] = []
        n_arrivals = len(self.arrivals.time_s)
        while True:
            next_arrival = self._try_spawns(next_arrival, pending)
            f = self.fleet
            if self.t_step >= warmup_steps and len(f["s"]):
                pos, vel, heading = self.pose()
                rec_vid.append(f["vid"].copy())
                rec_frame.append(np.full(len(pos), self.t_step - warmup_steps + 1))
                rec_data.append(np.column_stack([pos, vel, heading]))
            done = next_arrival >= n_arrivals and not any(pending) and len(f["s"]) == 0
            if done and self.t_step >= warmup_steps:
                break
            if self.t_step > limit_steps:
                stuck = ", ".join(
                    f"{self.net.route_ids[r]}@{s:.1f}m" for r, s in zip(f["route"][:5], f["s"][:5])
                )
                raise SimulationError(
                    f"{cfg.map_name} seed {cfg.seed}: {len(f['s'])} vehicles still inside "
                    f"{cfg.drain_limit_s:.0f} s after the last arrival (e.g. {stuck}): deadlock"
                )
            self.step()
        return self._result(rec_vid, rec_frame, rec_data, n_arrivals)

    def _result(
        self,
        rec_vid: list[IntArray],
        rec_frame: list[IntArray],
        rec_data: list[FloatArray],
        n_arrivals: int,
    ) -> SimulationResult:
        if not rec_vid:
            raise SimulationError(
                f"{self.config.map_name}: no vehicle in the recorded time; raise minutes"
            )
        vid = np.concatenate(rec_vid)
        frame = np.concatenate(rec_frame)
        data = np.concatenate(rec_data)
        order = np.lexsort((frame, vid))
        vid, frame, data = vid[order], frame[order], data[order]
        starts = np.flatnonzero(np.r_[True, np.diff(vid) != 0])
        ends = np.r_[starts[1:], len(vid)]
        tracks, assignment = [], {}
        for track_id, (a, b) in enumerate(zip(starts, ends), start=1):
            route, truck, length, width = self._vehicles[int(vid[a])]
            frames = frame[a:b].astype(np.int64)
            tracks.append(
                Track(
                    key=AgentKey(None, track_id),
                    agent_type=AgentType.TRUCK if truck else AgentType.CAR,
                    frame_ids=frames,
                    timestamp_ms=frames * FRAME_PERIOD_MS,
                    xy_m=data[a:b, 0:2].copy(),
                    velocity_mps=data[a:b, 2:4].copy(),
                    heading_rad=data[a:b, 4].copy(),
                    length_m=length,
                    width_m=width,
                )
            )
            assignment[track_id] = self.road_map.routes[self.net.route_ids[route]]
        recording = Recording(
            f"synth:{self.config.map_name}:{self.config.seed}", TrackFormat.VEHICLE, tuple(tracks)
        )
        return SimulationResult(
            recording, assignment, self.road_map, n_arrivals, self.t_step * DT_S
        )


def simulate(config: ScenarioConfig, road_map: RoadMap | None = None) -> SimulationResult:
    """Run one scenario (on the built-in map of `config.map_name` unless a map is given)."""
    return Simulator(config, road_map).run()
