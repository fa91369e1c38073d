"""One latency run's settings (service.bench.latency runs it, and
service.bench.latency_report reads them beside its results)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from detectors.online import Statistic
from replay.routes.ways import ROUTE_MODES, check_route_modes
from replay.types import FRAME_PERIOD_MS
from service.models import DEFAULT_MODELS_DIR
from service.policy import Policy


@dataclass(frozen=True)
class LatencyConfig:
    """One latency run (module docstring). `out` None writes no files."""

    agents: int = 50
    speed: float = 1.0
    seconds: float = 20.0
    planner_agents: int = 5
    out: Path | None = Path("runs/latency")
    models_dir: Path = DEFAULT_MODELS_DIR
    work_dir: Path = Path("runs")
    policy: Policy = Policy.HYBRID
    detector: Statistic = Statistic.CUSUM
    lead_in_s: float = 3.0
    seed: int = 0
    torch_threads: int = 1
    route_modes: int = ROUTE_MODES  # ServeConfig.route_modes
    ready_timeout_s: float = 120.0
    drain_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy", Policy(self.policy))
        object.__setattr__(self, "detector", Statistic(self.detector))
        if self.agents < 1:
            raise ValueError(f"agents must be >= 1, got {self.agents}")
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"speed must be finite and >= 0, got {self.speed:g}")
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"seconds must be > 0, got {self.seconds:g}")
        if not 0 <= self.planner_agents <= self.agents:
            raise ValueError(f"planner_agents must be in [0, agents], got {self.planner_agents}")
        if not (math.isfinite(self.lead_in_s) and self.lead_in_s >= 0):
            raise ValueError(f"lead_in_s must be >= 0, got {self.lead_in_s:g}")
        check_route_modes(self.route_modes)
        if self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1, got {self.torch_threads}")

    @property
    def measured_frames(self) -> int:
        return max(round(self.seconds * 1000 / FRAME_PERIOD_MS), 1)

    @property
    def lead_in_frames(self) -> int:
        return round(self.lead_in_s * 1000 / FRAME_PERIOD_MS)

    @property
    def stem(self) -> str:
        """The output files' name: latency_<N>agents_speed<X>."""
        return f"latency_{self.agents}agents_speed{self.speed:g}"
