"""Small generated Samples for the predictor tests: agents driving along straight
lines and arcs (ReferencePath.from_polyline), with speed variation, in scenes of
a few agents on the same path so that each target has neighbours.

Deterministic for a seed; no file or dataset involved.
"""

from __future__ import annotations

import numpy as np

from replay.geometry import ReferencePath
from replay.types import FRAME_PERIOD_S, FUTURE_FRAMES, HISTORY_FRAMES, AgentKey, AgentType, Sample

WINDOW = HISTORY_FRAMES + FUTURE_FRAMES


def arc_polyline(
    radius_m: float, turn_rad: float, heading_rad: float, lead_in_m: float = 20.0
) -> np.ndarray:
    """A straight lead-in, then an arc turning by `turn_rad` (left > 0), starting
    at the origin heading `heading_rad`."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    lead = np.linspace(0.0, lead_in_m, 21)[:, None] * np.array([c, s])
    if turn_rad == 0.0:
        far = np.linspace(lead_in_m, lead_in_m + 200.0, 41)[1:, None] * np.array([c, s])
        return np.concatenate([lead, far])
    side = np.sign(turn_rad)
    centre = lead[-1] + side * radius_m * np.array([-s, c])
    start = heading_rad - side * np.pi / 2
    th = start + np.linspace(0.0, turn_rad, 200)[1:]
    arc = centre + radius_m * np.stack([np.cos(th), np.sin(th)], axis=1)
    return np.concatenate([lead, arc])


def straight_path(heading_rad: float = 0.0, path_id: str = "straight") -> ReferencePath:
    return ReferencePath.from_polyline(path_id, arc_polyline(1.0, 0.0, heading_rad), 15.0)


def random_path(rng: np.random.Generator, path_id: str) -> ReferencePath:
    kind = rng.integers(3)
    heading = rng.uniform(-np.pi, np.pi)
    if kind == 0:
        return straight_path(heading, path_id)
    turn = (1 if kind == 1 else -1) * rng.uniform(np.pi / 3, np.pi)
    return ReferencePath.from_polyline(
        path_id, arc_polyline(rng.uniform(15.0, 50.0), turn, heading), 15.0
    )


def speed_profile_s_m(rng: np.random.Generator, s0_m: float, frames: int = WINDOW) -> np.ndarray:
    """Arc length over `frames` frames: start speed 2-14 m/s, a random constant
    acceleration (+-1.5 m/s^2) that switches sign once, never reversing."""
    dt = FRAME_PERIOD_S
    v = rng.uniform(2.0, 14.0)
    a = rng.uniform(-1.5, 1.5)
    switch = rng.integers(frames)
    s = [s0_m]
    for t in range(1, frames):
        v = max(v + (a if t < switch else -a) * dt, 0.0)
        s.append(s[-1] + v * dt)
    return np.array(s)


def _agent_xy(path: ReferencePath, s_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(0.0, 0.2) + 0.05 * np.sin(np.arange(len(s_m)) / 7.0 + rng.uniform(0, 6))
    return path.point(s_m, d)


def make_sample(
    xy_m: np.ndarray,
    path: ReferencePath,
    neighbours_xy_m: list[np.ndarray],
    frame_id: int = 100,
    target_id: int = 0,
    source: str = "generated",
) -> Sample:
    """A Sample from a (40, 2) target window and (40, 2) neighbour windows."""
    h = HISTORY_FRAMES
    vel = np.gradient(xy_m, FRAME_PERIOD_S, axis=0)
    k = len(neighbours_xy_m)
    nb = np.array(neighbours_xy_m).reshape(k, WINDOW, 2)
    heading = float(np.arctan2(vel[h - 1, 1], vel[h - 1, 0]))
    return Sample(
        target=AgentKey(None, target_id),
        source=source,
        frame_id=frame_id,
        timestamp_ms=100 * frame_id,
        agent_type=AgentType.CAR,
        length_m=4.5,
        width_m=1.8,
        history_xy_m=xy_m[:h],
        history_velocity_mps=vel[:h],
        current_heading_rad=heading,
        future_xy_m=xy_m[h:],
        reference_path=path,
        neighbour_keys=tuple(AgentKey(None, 1000 + j) for j in range(k)),
        neighbour_history_xy_m=nb[:, :h],
        neighbour_history_valid=np.ones((k, h), dtype=bool),
        neighbour_future_xy_m=nb[:, h:],
        neighbour_future_valid=np.ones((k, FUTURE_FRAMES), dtype=bool),
        neighbour_length_m=np.full(k, 4.5),
        neighbour_width_m=np.full(k, 1.8),
    )


def make_samples(scenes: int, seed: int = 0, max_agents: int = 4) -> list[Sample]:
    """`scenes` scenes of 1..max_agents agents on one random path; every agent
    is a target, the others its neighbours. A late-entering neighbour (valid
    only for the last few history frames) is added to some scenes."""
    rng = np.random.default_rng(seed)
    out: list[Sample] = []
    for scene in range(scenes):
        path = random_path(rng, f"path{scene}")
        n = int(rng.integers(1, max_agents + 1))
        s0 = np.sort(rng.uniform(0.0, 40.0, n))
        agents = [_agent_xy(path, speed_profile_s_m(rng, s), rng) for s in s0]
        for i in range(n):
            others = [agents[j] for j in range(n) if j != i]
            sample = make_sample(agents[i], path, others, 100 + scene, i, f"scene{scene}")
            if rng.random() < 0.3:
                sample = _with_late_neighbour(sample, rng)
            out.append(sample)
    return out


def _with_late_neighbour(sample: Sample, rng: np.random.Generator) -> Sample:
    h = HISTORY_FRAMES
    enter = int(rng.integers(1, h - 1))
    offset = rng.uniform(-15.0, 15.0, 2)
    xy = sample.history_xy_m + offset
    valid = np.arange(h) >= enter
    xy = np.where(valid[:, None], xy, 0.0)
    fut = sample.future_xy_m + offset
    k = len(sample.neighbour_keys)
    return Sample(
        **{
            **sample.__dict__,
            "neighbour_keys": (*sample.neighbour_keys, AgentKey(None, 2000 + k)),
            "neighbour_history_xy_m": np.concatenate([sample.neighbour_history_xy_m, xy[None]]),
            "neighbour_history_valid": np.concatenate(
                [sample.neighbour_history_valid, valid[None]]
            ),
            "neighbour_future_xy_m": np.concatenate([sample.neighbour_future_xy_m, fut[None]]),
            "neighbour_future_valid": np.concatenate(
                [sample.neighbour_future_valid, np.ones((1, FUTURE_FRAMES), bool)]
            ),
            "neighbour_length_m": np.r_[sample.neighbour_length_m, 4.5],
            "neighbour_width_m": np.r_[sample.neighbour_width_m, 1.8],
        }
    )
