"""A frame's modes: the other ways its agents may take (replay.routes.ways),
each to be predicted by the e2e model along its way's route (service.pipeline
puts their rows into the frame's one LSTM batch)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.routes import RouteIndex
from replay.routes.belief import BeliefFrame
from replay.routes.ways import route_ways
from replay.types import FUTURE_FRAMES


@dataclass(frozen=True, eq=False)
class Modes:
    """A frame's modes: for each, the row of its agent (M,)
    among the frame's N, the route of its way, the way's probability (M,),
    its e2e mean and std (M, F, 2) and the agent's arc length on the route
    (M,); and per agent (N,) the probability of the way its published
    predictions follow (NaN: none)."""

    way_p: FloatArray
    rows: IntArray
    routes: tuple[str, ...]
    p: FloatArray
    mean_xy_m: FloatArray
    std_xy_m: FloatArray
    s_m: FloatArray

    @classmethod
    def none(cls, n: int) -> Modes:
        empty = np.zeros((0, FUTURE_FRAMES, 2))
        return cls(
            np.full(n, np.nan), np.zeros(0, np.int64), (), np.zeros(0), empty, empty, np.zeros(0)
        )

    def take(self, keep: BoolArray) -> Modes:
        """The modes where `keep` (M,), before the LSTM pass (no means yet)."""
        if len(self.mean_xy_m):
            raise ValueError("Modes.take: only before the modes are predicted")
        pick = np.flatnonzero(keep)
        return replace(
            self,
            rows=self.rows[pick],
            routes=tuple(self.routes[i] for i in pick.tolist()),
            p=self.p[pick],
            s_m=self.s_m[pick],
        )


def frame_modes(
    frame: BeliefFrame,
    rows: IntArray,
    speed_mps: FloatArray,
    index: RouteIndex,
    route_modes: int,
    n: int,
) -> Modes:
    """The modes of a frame of n agents before their predictions (means and
    stds empty): the ways of the agents the route belief saw (its update
    `frame` of the agents at `rows`, their speeds (m/s)), at most route_modes
    each, every way past an agent's first a mode along its route."""
    modes = Modes.none(n)
    ways = route_ways(frame, index, speed_mps, route_modes)
    modes.way_p[rows] = ways.probability[:, 0]
    agent, rank = np.nonzero(ways.route[:, 1:] >= 0)  # by agent, then rank
    rank += 1
    return Modes(
        modes.way_p,
        rows[agent],
        tuple(ways.route_ids[r] for r in ways.route[agent, rank].tolist()),
        ways.probability[agent, rank],
        modes.mean_xy_m,
        modes.std_xy_m,
        ways.s_m[agent, rank],
    )
