"""An agent's ways: its candidate routes grouped by where they take it next.

Routes that share their way so far tie in the belief (belief.py) until the
geometry tells them apart, and many of them also run the same way over the
next few seconds (a roundabout's routes to two later exits): one prediction
serves them all. A route runs with a more probable one when its centreline
stays within WAY_TOLERANCE_M of the other's over the agent's reach: from
where the belief puts the agent on the more probable route out to its speed
times the horizon plus REACH_MARGIN_M (at least MIN_REACH_M), looked up in
the map's table of where its routes run together (together.py, built once
per map, `together_table`). Taken by
falling probability, each route joins the way of the first route it runs
with, else starts one; a way's probability is the sum of its routes', and
its route is its first. An agent's first way is the one of its most
probable route (the way the service's published predictions follow), then
the others by falling probability, those below MIN_WAY_P left out. Routes
below MIN_GROUPED_P are not grouped (on a roundabout's circle the routes of
the other entries hold about 1e-4 each, belief.py): an agent's first way may
hold up to K x MIN_GROUPED_P less than it would. Two lanes side by side are
two ways (3.5 m apart), as are the branches of a fork once the reach passes
it.

The service publishes the predictions of its agents' most probable route as
before, and each further way of probability MIN_WAY_P or more as a mode with
its own e2e prediction (service.pipeline): where the belief cannot yet tell
which exit a car takes, the modes say where else it may go and how likely.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.routes.belief import BeliefFrame
from replay.routes.candidates import RouteIndex
from replay.routes.together import RunTogether, together_table
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES

REACH_MARGIN_M: Final = 5.0
MIN_REACH_M: Final = 10.0
MIN_WAY_P: Final = 0.05
MIN_GROUPED_P: Final = 1e-3
ROUTE_MODES: Final = 3  # the ways per agent the service publishes by default
# the routes per agent the service's belief reports, grouped into ways: the
# most ways an agent can have
BELIEF_TOP_K: Final = 8
HORIZON_S: Final = FUTURE_FRAMES * FRAME_PERIOD_S


def check_route_modes(route_modes: int) -> int:
    """route_modes (the ways per agent the service publishes), or ValueError
    unless in [1, BELIEF_TOP_K]."""
    if not 1 <= route_modes <= BELIEF_TOP_K:
        raise ValueError(f"route_modes must be in [1, {BELIEF_TOP_K}], got {route_modes}")
    return route_modes


@dataclass(frozen=True, eq=False)
class Ways:
    """Per agent (N,) its ways, the most probable route's first, then by falling
    probability, at most K (module docstring): route (N, K)
    the way's first route, index rows into route_ids (-1 past the agent's
    ways), probability (N, K) (NaN past them), s_m (N, K) the agent's arc
    length on the way's route (NaN past them); member (N, R) for each of
    the frame's top routes (its R columns) the index of the way it is in,
    -1 where none of the agent's ways holds it."""

    route_ids: tuple[str, ...]
    route: IntArray
    probability: FloatArray
    s_m: FloatArray
    member: IntArray


def route_ways(
    frame: BeliefFrame,
    index: RouteIndex,
    speed_mps: FloatArray,
    max_ways: int,
    horizon_s: float = HORIZON_S,
    min_probability: float = MIN_WAY_P,
) -> Ways:
    """The ways (module docstring) of a belief update's N agents from their
    top routes (the frame's K columns: its belief's top_k bounds what is
    grouped), at most max_ways each, the first always kept and the others
    from min_probability up. index: the routes of the frame's belief (its
    table of where they run together is built on the first call, then
    kept); speed_mps (N,) (NaN: standing)."""
    if max_ways < 1:
        raise ValueError(f"route_ways: max_ways must be >= 1, got {max_ways}")
    route, p, s = frame.top_route, frame.top_probability, frame.top_s_m
    n = len(route)
    out_route = np.full((n, max_ways), -1, dtype=np.int64)
    out_p = np.full((n, max_ways), np.nan)
    out_s = np.full((n, max_ways), np.nan)
    out_route[:, 0], out_p[:, 0], out_s[:, 0] = route[:, 0], p[:, 0], s[:, 0]
    member = np.full(route.shape, -1, dtype=np.int64)
    member[:, 0] = np.where(route[:, 0] >= 0, 0, -1)
    grouped = (route >= 0) & (p >= MIN_GROUPED_P)
    grouped[:, 0] = route[:, 0] >= 0
    multi = np.flatnonzero(grouped[:, 1:].any(axis=1))  # the others have one way
    if len(multi):
        k = int(grouped[multi].sum(axis=1).max())  # by falling p: the grouped columns lead
        speed = np.asarray(speed_mps, dtype=np.float64)[multi]
        ways = _group(
            route[multi, :k],
            p[multi, :k],
            s[multi, :k],
            grouped[multi, :k],
            together_table(index),
            np.maximum(np.where(speed > 0, speed, 0.0) * horizon_s + REACH_MARGIN_M, MIN_REACH_M),
            max_ways,
            min_probability,
        )
        out_route[multi], out_p[multi], out_s[multi], member[multi, :k] = ways
    return Ways(frame.route_ids, out_route, out_p, out_s, member)


def _group(
    route: IntArray,
    p: FloatArray,
    s: FloatArray,
    valid: BoolArray,
    together: RunTogether,
    reach_m: FloatArray,
    max_ways: int,
    min_probability: float,
) -> tuple[IntArray, FloatArray, FloatArray, IntArray]:
    """route_ways for agents (n,) with K routes each (valid (n, K)): (n,
    max_ways) each way's route, probability and arc length (-1, NaN past the
    agent's ways), and (n, K) the way of each route (-1: none kept)."""
    n, k = route.shape
    # (n, K, K): route r runs with route q <= r over the reach from q's arc length
    later, first = np.tril_indices(k, -1)
    both = valid[:, later] & valid[:, first]
    agent, pair = np.nonzero(both)
    q, s_q = route[agent, first[pair]], s[agent, first[pair]]
    earlier = np.zeros((n, k, k), dtype=bool)
    earlier[agent, later[pair], first[pair]] = together.runs_with(
        q, route[agent, later[pair]], s_q, s_q + reach_m[agent]
    )
    earlier[:, np.arange(k), np.arange(k)] = True
    # each route joins the way of the first (most probable) route it runs with
    # (itself if none): pointer jumps to that way's first route, the leader
    way_of = earlier.argmax(axis=2)  # (n, K): the first route each one runs with
    for _ in range(max(k - 1, 0).bit_length()):
        way_of = np.take_along_axis(way_of, way_of, axis=1)
    mass = np.zeros((n, k))
    rows = np.flatnonzero(valid.ravel())
    np.add.at(mass.reshape(-1), (rows // k) * k + way_of.ravel()[rows], p.ravel()[rows])
    leader = valid & (way_of == np.arange(k)[None, :])
    leader[:, 1:] &= mass[:, 1:] >= min_probability
    rank = np.where(leader, mass, -1.0)
    rank[:, 0] = 2.0  # the most probable route's way first
    order = np.argsort(-rank, axis=1, kind="stable")[:, :max_ways]
    keep = np.take_along_axis(leader, order, axis=1)
    take = np.arange(n)[:, None], order
    way_rank = np.full((n, k), -1, dtype=np.int64)  # by leader column: its way's index
    way_rank[take] = np.where(keep, np.arange(order.shape[1])[None, :], -1)
    member = np.where(valid, np.take_along_axis(way_rank, way_of, axis=1), -1)
    pad = max_ways - order.shape[1]  # fewer routes than max_ways
    out = (
        np.where(keep, route[take], -1),
        np.where(keep, mass[take], np.nan),
        np.where(keep, s[take], np.nan),
    )
    if pad:
        fill = (-1, np.nan, np.nan)
        out = tuple(np.pad(a, ((0, 0), (0, pad)), constant_values=f) for a, f in zip(out, fill))  # type: ignore[assignment]
    return (*out, member)
