"""What to simulate: traffic demand per map and the scenario as a whole.

Demand is a Poisson process per entry (`entry_flow_vph` vehicles per hour at
density 1, scaled by `ScenarioConfig.density`); each arrival picks one of its
entry's routes with the given relative weights. The map-specific parts of
driving live here too: the critical gap accepted at yield points, the speed
drivers slow to at a yield line, the dwell at a stop line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

from replay.synth.drivers import DriverConfig
from replay.synth.maps_builtin import INTERSECTION_ARMS_DEG, MAP_NAMES, ROUNDABOUT_ARMS_DEG


@dataclass(frozen=True)
class TrafficConfig:
    """entry_flow_vph {entry: vehicles/hour}; route_weights {route_id: weight}
    (routes absent from it get weight 0; every entry with flow needs one route with
    weight > 0); critical_gap_s (mean, std, low, high) truncated normal: how much
    later than me a vehicle I give way to must reach the merge point for me to go
    (`simulate.Simulator._accept_gap`); approach
    speed at a yield line (low, high) uniform, None for no slowing; dwell_s (low,
    high) uniform time stopped at a stop line."""

    entry_flow_vph: dict[str, float]
    route_weights: dict[str, float]
    critical_gap_s: tuple[float, float, float, float] = (1.8, 0.4, 1.0, 3.0)
    approach_speed_mps: tuple[float, float] | None = None
    dwell_s: tuple[float, float] = (0.5, 2.0)

    def __post_init__(self) -> None:
        for entry, flow in self.entry_flow_vph.items():
            if not flow >= 0:
                raise ValueError(
                    f"TrafficConfig.entry_flow_vph[{entry!r}] must be >= 0, got {flow}"
                )
        for route, weight in self.route_weights.items():
            if not weight >= 0:
                raise ValueError(
                    f"TrafficConfig.route_weights[{route!r}] must be >= 0, got {weight}"
                )
        mean, std, lo, hi = self.critical_gap_s
        if not (std >= 0 and 0 < lo <= mean <= hi):
            raise ValueError(
                f"TrafficConfig.critical_gap_s must be (mean, std, low, high), got "
                f"{self.critical_gap_s}"
            )
        if (
            self.approach_speed_mps is not None
            and not 0 < self.approach_speed_mps[0] <= self.approach_speed_mps[1]
        ):
            raise ValueError(
                f"TrafficConfig.approach_speed_mps must be 0 < low <= high, got "
                f"{self.approach_speed_mps}"
            )
        if not 0 <= self.dwell_s[0] <= self.dwell_s[1]:
            raise ValueError(f"TrafficConfig.dwell_s must be 0 <= low <= high, got {self.dwell_s}")


def _turn_weights(arms: list[str], by_offset: dict[int, float]) -> dict[str, float]:
    """Route weights by how many arms counter-clockwise the exit lies from the entry
    (1 = the next arm: a right turn in right-hand traffic)."""
    out = {}
    for k, entry in enumerate(arms):
        for offset, weight in by_offset.items():
            out[f"{entry}->{arms[(k + offset) % len(arms)]}"] = weight
    return out


# Flows are chosen to keep each map busy but below capacity: queues form and
# dissolve (the stopped share of samples is then close to real recordings).
ROUNDABOUT_TRAFFIC: Final = TrafficConfig(
    entry_flow_vph={"east": 330.0, "north": 270.0, "west": 330.0, "south": 300.0},
    route_weights=_turn_weights(list(ROUNDABOUT_ARMS_DEG), {1: 0.30, 2: 0.36, 3: 0.28, 0: 0.06}),
    critical_gap_s=(1.8, 0.4, 1.0, 3.0),
    approach_speed_mps=(3.5, 6.5),
)
INTERSECTION_TRAFFIC: Final = TrafficConfig(
    entry_flow_vph={"east": 105.0, "north": 90.0, "west": 105.0, "south": 90.0},
    route_weights=_turn_weights(list(INTERSECTION_ARMS_DEG), {1: 0.25, 2: 0.5, 3: 0.25}),
    dwell_s=(0.5, 2.0),
)
MERGE_TRAFFIC: Final = TrafficConfig(
    entry_flow_vph={"west_left": 550.0, "west_right": 400.0, "ramp": 220.0},
    route_weights={
        "west_left->east_left": 1.0,
        "west_right->east_right": 1.0,
        "ramp->east_right": 1.0,
    },
    critical_gap_s=(1.5, 0.3, 1.0, 2.5),
)
TRAFFIC: Final = {
    "roundabout": ROUNDABOUT_TRAFFIC,
    "intersection": INTERSECTION_TRAFFIC,
    "merge": MERGE_TRAFFIC,
}


@dataclass(frozen=True)
class ScenarioConfig:
    """One generated recording. Arrivals run for `minutes` after a `warmup_s`
    that is simulated but not written (the file starts in steady traffic); after
    the last arrival the simulation runs on until every vehicle has left, for at
    most `drain_limit_s` (a vehicle still inside then is a deadlock: an error)."""

    map_name: str
    minutes: float
    seed: int
    density: float = 1.0
    warmup_s: float = 60.0
    drain_limit_s: float = 900.0
    driver: DriverConfig = field(default_factory=DriverConfig)
    traffic: TrafficConfig | None = None  # None: the built-in map's

    def __post_init__(self) -> None:
        if self.traffic is None and self.map_name not in MAP_NAMES:
            raise ValueError(
                f"ScenarioConfig.map_name {self.map_name!r} is not a built-in map "
                f"({', '.join(MAP_NAMES)}) and no traffic is given"
            )
        if not self.minutes > 0:
            raise ValueError(f"ScenarioConfig.minutes must be > 0, got {self.minutes}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"ScenarioConfig.seed must be an integer >= 0, got {self.seed!r}")
        if not 0 < self.density <= 5:
            raise ValueError(f"ScenarioConfig.density must be in (0, 5], got {self.density}")
        if not self.warmup_s >= 0:
            raise ValueError(f"ScenarioConfig.warmup_s must be >= 0, got {self.warmup_s}")
        if not self.drain_limit_s > 0:
            raise ValueError(f"ScenarioConfig.drain_limit_s must be > 0, got {self.drain_limit_s}")

    @property
    def traffic_config(self) -> TrafficConfig:
        return self.traffic if self.traffic is not None else TRAFFIC[self.map_name]
