"""An online Bayesian belief over each agent's route (an HMM forward filter).

State: the route an agent follows, among its candidates (candidates.py).
Once per frame, for every agent of the scene at once:

1. predict: b'(r) = (1 - eps) b(r) / sum_survivors b + eps pi(r) over the
   agent's current candidates, pi the route prior normalised over them
   (uniform, 1 / n, unless one is given). b is the last posterior restricted to
   the candidates still passing the gates (one the agent has left is dropped);
   a new candidate (a route joining, the next lane during a lane change) starts
   from the eps pi share alone; a new agent, or one whose candidates all
   changed, starts from pi. eps, the switching probability, grows with the
   distance driven since the last update,
       eps = max(1 - exp(-switch_per_m * distance), switch_min):
   routes are switched (a lane change, a wrong early match) per metre, not per
   frame, so a queued car's belief does not drift, and no candidate is ever
   locked out.
2. update: b'' ∝ b' L with the likelihood of the lateral offset d and of the
   heading error e to the route's tangent,
       log L = -d^2 / (2 sigma_d^2) - e^2 / (2 sigma_e(v)^2),
       sigma_e(v) = sigma_e * max(1, v_full / v)
   (a yaw means less at walking pace: below v_full its sigma grows as 1/v; an
   unknown heading, NaN, adds no term).

The parameters (BeliefConfig). sigma_d = 0.7 m: a driver's spread in a 3.5 m
lane plus a recording's position noise; sigma_e = 0.25 rad, v_full = 2 m/s.
On generated data top-1 accuracy hardly moves with them (sigma_d 0.5 to 1.0,
sigma_e 0.15 to 0.3: after 1 s of history by at most half a point, in any bin
of distance to the fork by 1.3 points), so they are set for real recordings,
which are noisier. switch_per_m = 1e-4 per metre (switch_min 1e-5
per frame): top-1 is the same from 1e-3 to 3e-5, but every switch leaks mass
to the routes that share the stretch with another past (other entries' routes
on a roundabout's circle); at 1e-4 the mean probability of the top route past
the fork is 0.975 on the roundabout (0.935 at 1e-3), and a lane change is
still followed once the car is 0.7 m past the lane line (0.5 m at 1e-3).

Routes that share their way so far get the same likelihood (the table holds
the same projection for each, raster.py), so they keep their prior share until the
geometry tells them apart: uniform by default, or `route_prior` (route id ->
weight, e.g. exit frequencies counted on other recordings: `fit_route_prior`).
An agent with no candidate gets no belief (`BeliefFrame.candidates` 0): the
caller falls back (Kalman) and counts why.

Cost: every agent's candidates are looked up in the map's Frenet table
(raster.py: one gather, no search, nothing carried from frame to frame);
the state is the (agent, route) pairs sorted by key, so last frame's
probabilities are found with one searchsorted; everything else is flat array
arithmetic over the pairs (bincount per agent). `bench.bench_belief` measures
it.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from replay.arrays import FloatArray, IntArray
from replay.maps import RoadMap
from replay.routes.candidates import CandidateConfig, Pairs, RouteIndex, first_per_key
from replay.routes.raster import frenet_table
from replay.types import FRAME_PERIOD_S


@dataclass(frozen=True)
class BeliefConfig:
    """The HMM's parameters (module docstring). lateral_sigma_m: sigma_d;
    heading_sigma_rad: sigma_e at or above heading_full_speed_mps;
    switch_per_m, switch_min: eps; top_k: routes reported per agent."""

    lateral_sigma_m: float = 0.7
    heading_sigma_rad: float = 0.25
    heading_full_speed_mps: float = 2.0
    switch_per_m: float = 1e-4
    switch_min: float = 1e-5
    top_k: int = 3
    frame_period_s: float = FRAME_PERIOD_S
    candidates: CandidateConfig = field(default_factory=CandidateConfig)

    def __post_init__(self) -> None:
        for name in ("lateral_sigma_m", "heading_sigma_rad", "frame_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BeliefConfig.{name} must be > 0, got {getattr(self, name)}")
        if not (self.switch_per_m >= 0 and 0 < self.switch_min < 1):
            raise ValueError("BeliefConfig: switch_per_m >= 0 and 0 < switch_min < 1")
        if not self.heading_full_speed_mps >= 0:
            raise ValueError("BeliefConfig.heading_full_speed_mps must be >= 0")
        if self.top_k < 1:
            raise ValueError(f"BeliefConfig.top_k must be >= 1, got {self.top_k}")


@dataclass(frozen=True, eq=False)
class BeliefFrame:
    """One update's result for its N agents, in the order given.

    candidates (N,) how many candidate routes (0: none, the caller falls back);
    top_route (N, K) index rows into route_ids by falling probability, -1 past
    the candidates; top_probability (N, K), NaN past them; top_s_m (N, K) the
    agent's arc length on each of them (NaN past them); best_s_m, best_d_m
    (N,) the Frenet position on the most probable route (NaN: none)."""

    route_ids: tuple[str, ...]
    candidates: IntArray
    top_route: IntArray
    top_probability: FloatArray
    top_s_m: FloatArray
    best_s_m: FloatArray
    best_d_m: FloatArray

    def __len__(self) -> int:
        return len(self.candidates)

    @property
    def best_probability(self) -> FloatArray:
        return np.asarray(self.top_probability[:, 0])

    def best(self, i: int) -> str | None:
        """The most probable route of agent row i, or None."""
        row = int(self.top_route[i, 0])
        return None if row < 0 else self.route_ids[row]

    def best_route_ids(self) -> list[str | None]:
        return [None if r < 0 else self.route_ids[r] for r in self.top_route[:, 0].tolist()]

    def top(self, i: int) -> list[tuple[str, float]]:
        """Agent row i's top-K (route id, probability)."""
        return [
            (self.route_ids[r], p)
            for r, p in zip(self.top_route[i].tolist(), self.top_probability[i].tolist())
            if r >= 0
        ]


class RouteBelief:
    """Per scene: every agent's probability over its candidate routes."""

    def __init__(
        self,
        road_map: RoadMap | RouteIndex,
        config: BeliefConfig = BeliefConfig(),
        route_prior: Mapping[str, float] | None = None,
    ) -> None:
        self.config = config
        if isinstance(road_map, RouteIndex):
            if road_map.config != config.candidates:
                raise ValueError("RouteBelief: the index was built with other candidate gates")
            self.index = road_map
        else:
            self.index = RouteIndex(road_map, config.candidates)
        self._table = frenet_table(self.index)  # built now (once per index), not in a frame
        self._prior = np.ones(len(self.index))
        if route_prior is not None:
            unknown = sorted(set(route_prior) - set(self.index.row_of))
            if unknown:
                raise ValueError(f"RouteBelief: route_prior names unknown routes {unknown}")
            weights = np.array([route_prior.get(r, 0.0) for r in self.index.route_ids])
            if not (np.all(np.isfinite(weights)) and np.all(weights > 0)):
                raise ValueError("RouteBelief: route_prior must give every route a weight > 0")
            self._prior = weights
        self._slot_of: dict[Hashable, int] = {}
        self._next_slot = 0
        self._free_slots: list[int] = []  # of forgotten agents, reused
        self._tick = 0
        # the (agent slot, route) pairs with a belief, sorted by key = slot x routes
        # + route row; per slot, the tick of its last update
        self._key = np.empty(0, dtype=np.int64)
        self._b = np.empty(0)
        self._seen = np.zeros(16, dtype=np.int64)

    @property
    def route_ids(self) -> tuple[str, ...]:
        return self.index.route_ids

    def __len__(self) -> int:
        """Agents with a belief."""
        return len(np.unique(self._key // len(self.index)))

    def update(
        self,
        ids: Sequence[Hashable],
        xy_m: FloatArray,
        heading_rad: FloatArray,
        speed_mps: FloatArray,
        frame_id: int | None = None,
    ) -> BeliefFrame:
        """One frame of N agents: ids (N,) distinct, xy_m (N, 2), heading_rad (N,)
        (NaN: unknown), speed_mps (N,). frame_id: the frame's number (10 Hz
        frames, rising), so that the switching probability of an agent unseen
        for a while counts the distance it can have driven; None: the frame
        after the last update.
        Agents not named keep their belief for later frames (forget them when
        they leave)."""
        index = self.index
        n = len(ids)
        if len(set(ids)) != n:
            raise ValueError("RouteBelief.update: ids must be distinct")
        xy = np.asarray(xy_m, dtype=np.float64).reshape(n, 2)
        heading = np.asarray(heading_rad, dtype=np.float64).reshape(n)
        speed = np.asarray(speed_mps, dtype=np.float64).reshape(n)
        speed = np.where(speed > 0, speed, 0.0)  # NaN: standing
        tick = self._tick + 1 if frame_id is None else int(frame_id)
        if tick <= self._tick and len(self._key):
            raise ValueError(f"RouteBelief.update: frame {tick} is not after {self._tick}")
        self._tick = tick
        slots = self._slots(ids, tick)
        gap = tick - self._seen[slots]  # frames since each agent's last update
        self._seen[slots] = tick

        r_count = len(index)
        pairs = Pairs(*self._table.lookup(xy, heading))
        pairs = pairs.take(index.gate(pairs, speed))
        key = slots[pairs.agent] * r_count + pairs.route
        # by agent, then route row (the raster's order): a route passing twice
        # gives adjacent pairs of one key; the nearer pass counts
        if len(key) > 1 and (key[1:] == key[:-1]).any():
            pairs = pairs.take(np.sort(first_per_key(key, np.abs(pairs.d_m))))
            key = slots[pairs.agent] * r_count + pairs.route
        prev = np.zeros(len(key))
        if len(self._key):
            at = np.minimum(np.searchsorted(self._key, key), len(self._key) - 1)
            prev = np.where(self._key[at] == key, self._b[at], 0.0)
        post = self._forward(pairs, prev, speed, speed * gap, n)

        # the state: the absent agents' pairs as they were, this frame's anew
        updated = np.zeros(len(self._seen), dtype=bool)
        updated[slots] = True
        away = ~updated[self._key // r_count]
        merged = np.concatenate([self._key[away], key])
        order = np.argsort(merged, kind="stable")
        self._key = merged[order]
        self._b = np.concatenate([self._b[away], post])[order]
        return self._frame(pairs, post, n)

    def _slots(self, ids: Sequence[Hashable], tick: int) -> IntArray:
        """(N,) each agent's state slot, new agents given one (a forgotten
        agent's, else the next), as if last updated the frame before."""
        slot_of = self._slot_of
        found = [slot_of.get(agent_id) for agent_id in ids]
        if None in found:
            for k, agent_id in enumerate(ids):
                if found[k] is None:
                    if self._free_slots:
                        slot = self._free_slots.pop()
                    else:
                        slot = self._next_slot
                        self._next_slot += 1
                        if slot >= len(self._seen):
                            self._seen = np.r_[self._seen, np.zeros_like(self._seen)]
                    slot_of[agent_id] = found[k] = slot
                    self._seen[slot] = tick - 1
        return np.array(found, dtype=np.int64)

    def _forward(
        self, pairs: Pairs, prev: FloatArray, speed: FloatArray, gap_speed: FloatArray, n: int
    ) -> FloatArray:
        """The HMM's predict and update steps (module docstring) for the gated
        pairs; speed (N,) now, gap_speed (N,) speed x frames since the last update."""
        cfg = self.config
        a = pairs.agent
        survived = np.bincount(a, weights=prev, minlength=n)
        driven = gap_speed * cfg.frame_period_s
        eps = np.maximum(-np.expm1(-cfg.switch_per_m * driven), cfg.switch_min)[a]
        # the switching target and a newcomer's start: the route prior over the
        # agent's candidates (uniform unless one is given)
        pi = self._prior[pairs.route]
        base = pi / np.bincount(a, weights=pi, minlength=n)[a]
        has_prior = survived[a] > 0
        prior = np.where(
            has_prior,
            (1.0 - eps) * prev / np.where(has_prior, survived[a], 1.0) + eps * base,
            base,
        )
        sigma_e = cfg.heading_sigma_rad * np.maximum(
            1.0, cfg.heading_full_speed_mps / np.maximum(speed, 1e-3)
        )
        e = pairs.heading_error_rad / sigma_e[a]
        e = np.where(np.isnan(e), 0.0, e)
        d = pairs.d_m / cfg.lateral_sigma_m
        # bounded by the gates (|d| <= gate, |e| <= pi): exp never underflows to 0
        weight = prior * np.exp(-0.5 * (d * d + e * e))
        total = np.bincount(a, weights=weight, minlength=n)
        return np.asarray(weight / total[a])

    def _frame(self, pairs: Pairs, post: FloatArray, n: int) -> BeliefFrame:
        k = self.config.top_k
        top_route = np.full((n, k), -1, dtype=np.int64)
        top_p = np.full((n, k), np.nan)
        top_s = np.full((n, k), np.nan)
        best_s = np.full(n, np.nan)
        best_d = np.full(n, np.nan)
        count = np.bincount(pairs.agent, minlength=n).astype(np.int64)
        if len(pairs):
            # by agent, then falling probability (post in [0, 1]: one float key)
            order = np.argsort(pairs.agent + 0.5 * (1.0 - post), kind="stable")
            a = pairs.agent[order]
            start = np.concatenate([[0], np.cumsum(count)[:-1]])
            rank = np.arange(len(order)) - start[a]
            top = rank < k
            rows = order[top]
            top_route[a[top], rank[top]] = pairs.route[rows]
            top_p[a[top], rank[top]] = post[rows]
            top_s[a[top], rank[top]] = pairs.s_m[rows]
            first = order[rank == 0]
            best_s[pairs.agent[first]] = pairs.s_m[first]
            best_d[pairs.agent[first]] = pairs.d_m[first]
        return BeliefFrame(self.index.route_ids, count, top_route, top_p, top_s, best_s, best_d)

    def probabilities(self, agent_id: Hashable) -> dict[str, float]:
        """An agent's whole belief, route id -> probability (empty: none)."""
        slot = self._slot_of.get(agent_id)
        if slot is None:
            return {}
        r_count = len(self.index)
        mine = np.flatnonzero(self._key // r_count == slot)
        order = mine[np.argsort(-self._b[mine], kind="stable")]
        return {self.index.route_ids[int(self._key[i] % r_count)]: float(self._b[i]) for i in order}

    def forget(self, ids: Iterable[Hashable]) -> None:
        """Drop agents (they left the scene); unknown ids are ignored."""
        gone = [self._slot_of.pop(i) for i in ids if i in self._slot_of]
        if not gone:
            return
        self._free_slots.extend(gone)
        keep = ~np.isin(self._key // len(self.index), np.array(gone, dtype=np.int64))
        self._key, self._b = self._key[keep], self._b[keep]

    def agents(self) -> list[Hashable]:
        """The ids with a belief state."""
        return list(self._slot_of)


def fit_route_prior(
    route_ids: Iterable[str], observed: Iterable[str], pseudo_count: float = 1.0
) -> dict[str, float]:
    """Route frequencies of `observed` route ids (tracks of other recordings)
    with `pseudo_count` added to every route of `route_ids` (so none is ruled
    out): a prior for RouteBelief, normalised to sum 1."""
    counts = dict.fromkeys(route_ids, float(pseudo_count))
    for rid in observed:
        if rid in counts:
            counts[rid] += 1.0
    total = sum(counts.values())
    if not total > 0:
        raise ValueError("fit_route_prior: no routes, or pseudo_count <= 0 with no observations")
    return {rid: c / total for rid, c in counts.items()}
