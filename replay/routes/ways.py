"""An agent's ways: its candidate routes grouped by where they take it next.

Routes that share their way so far tie in the belief (belief.py) until the
geometry tells them apart, and many of them also run the same way over the
next few seconds (a roundabout's routes to two later exits): one prediction
serves them all. A way is such a group: the routes whose centrelines stay
within WAY_TOLERANCE_M of its first (most probable) route's at every one of
REACH_SAMPLES points over the agent's reach, from where the belief puts the
agent on each route out to its speed times the horizon plus REACH_MARGIN_M
(at least MIN_REACH_M). Routes are taken by falling probability, each joining
the first way it runs with, else starting one; a way's probability is the sum
of its routes', and its route is its first. An agent's first way is the one
of its most probable route (the way the service's published predictions
follow), then the others by falling probability, those below MIN_WAY_P left
out. Two lanes side by side are two
ways (3.5 m apart), as are the branches of a fork once the reach passes it.

The service publishes the predictions of its agents' most probable route as
before, and each further way of probability MIN_WAY_P or more as a mode with
its own e2e prediction (service.pipeline): where the belief cannot yet tell
which exit a car takes, the modes say where else it may go and how likely.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np

from replay.arrays import FloatArray, IntArray
from replay.geometry import ReferencePath
from replay.routes.belief import BeliefFrame
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES

WAY_TOLERANCE_M: Final = 1.0
REACH_SAMPLES: Final = 9
REACH_MARGIN_M: Final = 5.0
MIN_REACH_M: Final = 10.0
MIN_WAY_P: Final = 0.05
HORIZON_S: Final = FUTURE_FRAMES * FRAME_PERIOD_S


@dataclass(frozen=True, eq=False)
class Ways:
    """Per agent (N,) its ways, the most probable route's first, then by falling
    probability, at most K (module docstring): route (N, K)
    the way's first route, index rows into route_ids (-1 past the agent's
    ways), probability (N, K) (NaN past them), s_m (N, K) the agent's arc
    length on the way's route (NaN past them)."""

    route_ids: tuple[str, ...]
    route: IntArray
    probability: FloatArray
    s_m: FloatArray


def route_ways(
    frame: BeliefFrame,
    paths: Mapping[str, ReferencePath],
    speed_mps: FloatArray,
    max_ways: int,
    horizon_s: float = HORIZON_S,
    min_probability: float = MIN_WAY_P,
) -> Ways:
    """The ways (module docstring) of a belief update's N agents from their
    top routes (the frame's K columns: its belief's top_k bounds what is
    grouped), at most max_ways each, the first always kept and the others
    from min_probability up. paths: route id -> its reference path;
    speed_mps (N,) (NaN: standing)."""
    if max_ways < 1:
        raise ValueError(f"route_ways: max_ways must be >= 1, got {max_ways}")
    route, p, s = frame.top_route, frame.top_probability, frame.top_s_m
    n, k = route.shape
    speed = np.where(np.asarray(speed_mps, dtype=np.float64) > 0, speed_mps, 0.0)
    reach = np.maximum(speed * horizon_s + REACH_MARGIN_M, MIN_REACH_M)  # (N,)
    ahead = reach[:, None] * np.linspace(0.0, 1.0, REACH_SAMPLES)[None, :]  # (N, J)
    points = np.full((n, k, REACH_SAMPLES, 2), np.nan)
    for row in np.unique(route[route >= 0]).tolist():
        at = route == row
        path = paths[frame.route_ids[row]]
        points[at] = path.point(
            s[at][:, None] + np.broadcast_to(ahead[:, None], (n, k, REACH_SAMPLES))[at]
        )
    # (N, K, K): whether routes q and r of an agent run one way over its reach
    gap = np.hypot(*np.moveaxis(points[:, :, None] - points[:, None, :], -1, 0)).max(axis=-1)
    same = gap <= WAY_TOLERANCE_M
    valid = route >= 0
    way_of = np.full((n, k), -1, dtype=np.int64)  # the column of each route's way leader
    way_of[:, 0] = 0
    for r in range(1, k):
        leaders = (way_of[:, :r] == np.arange(r)[None, :]) & same[:, r, :r]
        joins = leaders.any(axis=1)
        way_of[:, r] = np.where(joins, leaders.argmax(axis=1), r)
    way_of[~valid] = -1
    mass = np.zeros((n, k))
    rows = np.flatnonzero(valid.ravel())
    np.add.at(mass.reshape(-1), (rows // k) * k + way_of.ravel()[rows], p.ravel()[rows])
    leader = valid & (way_of == np.arange(k)[None, :])
    leader[:, 1:] &= mass[:, 1:] >= min_probability
    rank = np.where(leader, mass, -1.0)
    rank[:, 0] = np.where(leader[:, 0], 2.0, -1.0)  # the most probable route's way first
    order = np.argsort(-rank, axis=1, kind="stable")[:, :max_ways]
    keep = np.take_along_axis(leader, order, axis=1)
    take = np.arange(n)[:, None], order
    return Ways(
        frame.route_ids,
        np.where(keep, route[take], -1),
        np.where(keep, mass[take], np.nan),
        np.where(keep, s[take], np.nan),
    )
