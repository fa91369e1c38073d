"""Who goes first: lane occupancy, gap acceptance at yield points, turns at an
all-way stop. Pure functions of the route tables (`network.py`) and the fleet's
state, vectorised over pairs of vehicles: rows are "me", columns "them".

The fleet is a dict of per-vehicle arrays (`simulate.Simulator.fleet`): route
index, s (centre, m along the route), v, length, width, state (the line states
below), arrival_t at a stop line, vid, and the driver parameters (headway,
accel, decel, min_gap, crit_gap).
"""

from __future__ import annotations

from typing import Final

import numpy as np

from replay.arrays import FloatArray, IntArray
from replay.synth.network import RouteNetwork

Fleet = dict[str, np.ndarray]

# line states
FREE: Final = 0  # no line ahead, or committed past it
YIELDING: Final = 1  # before a yield point, not committed
STOPPING: Final = 2  # before a stop line
STOPPED: Final = 3  # standing at the stop line, dwelling
WAITING: Final = 4  # standing at the stop line, dwell done, waiting for its turn

LANE_MARGIN_M: Final = 0.3  # extra lateral clearance when deciding who is in my lane
LEADER_RANGE_M: Final = 120.0
TTA_ACCEL_MPS2: Final = 1.0  # a priority vehicle is assumed to be able to speed up this much
START_ACCEL_FACTOR: Final = 0.7  # of its max acceleration, what a merging driver counts on
LEAD_HEADWAY_FACTOR: Final = 0.5  # behind a vehicle that merges first, this much of my headway
LAG_DECEL_FACTOR: Final = 0.5  # of its comfortable deceleration, what I may ask of one behind me


def kinematic_time_s(
    distance_m: FloatArray, speed_mps: FloatArray, accel_mps2: FloatArray | float
) -> FloatArray:
    """Time to cover `distance_m` from `speed_mps` accelerating at `accel_mps2`."""
    d = np.maximum(distance_m, 0.0)
    return (np.sqrt(speed_mps**2 + 2.0 * accel_mps2 * d) - speed_mps) / accel_mps2


def body_leaders(
    net: RouteNetwork, f: Fleet, front: FloatArray, wander: FloatArray
) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Who is physically in my lane ahead: (gap, speed along my route, is-leader),
    each (N, N) for me (rows) and them (columns).

    Each other vehicle's body axis (rear, centre and front points, looked up
    in the projection tables) is a two-segment polyline in my Frenet frame;
    the part of it within my half width + its half width + LANE_MARGIN_M of
    my centreline (both wanders included) is in my lane, and the gap is from
    my front to the nearest such point, or to where its rear would be were it
    aligned with my lane if that is nearer (a long vehicle turning in sweeps its
    rear across), less its half width where it lies across my lane."""
    r, s, length, width = f["route"], f["s"], f["length"], f["width"]
    ra, rb = r[:, None], r[None, :]
    h = net.step_m[r]
    points = s + np.stack([-length / 2, np.zeros_like(length), length / 2])  # (3, N)
    kb = np.clip(np.rint(points / h).astype(np.int64), 0, net.n_points[r] - 1)
    rest = (points - kb * h)[:, None, :]  # off the grid point, along its route
    cos3 = net.proj_cos[rb, ra, kb[:, None, :]]  # (3, N, N)
    sin3 = net.proj_sin[rb, ra, kb[:, None, :]]
    ps = net.proj_s_m[rb, ra, kb[:, None, :]] + rest * cos3
    pc, psn = cos3[1], np.abs(sin3[1])
    pd = (
        net.proj_d_m[rb, ra, kb[:, None, :]]
        + rest * sin3
        + (wander[None, :] * pc - wander[:, None])[None]
    )
    half = (width[:, None] / 2 + LANE_MARGIN_M + np.abs(pc) * width[None, :] / 2)[None]
    d0, d1, s0, s1 = pd[:2], pd[1:], ps[:2], ps[1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        dd = d1 - d0
        flat = np.abs(dd) < 1e-9
        t1, t2 = (-half - d0) / dd, (half - d0) / dd
    flat_in = np.abs(d0) <= half
    lo = np.where(flat, np.where(flat_in, 0.0, 2.0), np.maximum(np.minimum(t1, t2), 0.0))
    hi = np.where(flat, 1.0, np.minimum(np.maximum(t1, t2), 1.0))
    hit = np.isfinite(d0) & np.isfinite(d1) & (lo <= hi)
    s_lo, s_hi = s0 + lo * (s1 - s0), s0 + hi * (s1 - s0)
    s_min = np.where(hit, np.minimum(s_lo, s_hi), np.inf).min(axis=0)
    s_max = np.where(hit, np.maximum(s_lo, s_hi), -np.inf).max(axis=0)
    # a body across my lane at an angle swings its rear into the lane as it turns
    # in: keep clear of where that rear will be once it is aligned
    s_min = np.minimum(s_min, np.where(np.isfinite(s_min), ps[1] - length[None, :] / 2, np.inf))
    gap = s_min - psn * width[None, :] / 2 - front[:, None]
    leader = (s_max > s[:, None]) & (gap < LEADER_RANGE_M)
    np.fill_diagonal(leader, False)
    return gap, np.maximum(f["v"][None, :] * pc, 0.0), leader


def accept_gap(
    net: RouteNetwork,
    rows: IntArray,
    f: Fleet,
    z: IntArray,
    zone_ok: np.ndarray,
    pz: IntArray,
) -> np.ndarray:
    """(len(rows),) whether each yielding driver (rows) accepts the current gaps.

    Against every committed vehicle b on a route it gives way to at its next
    zone, with me accelerating from my current speed (t_me to reach the merge
    point; the zone start of a crossing): b is no concern once its rear has
    passed the zone's clearing point; it leads if, at its speed, its rear
    clears that point LEAD_HEADWAY_FACTOR x my headway before I get there
    (I will follow it); it lags if it reaches the merge point my critical gap
    after me even if it speeds up (t_b >= t_me + t_crit) and can then slow to
    my speed within the gap at LAG_DECEL_FACTOR x its comfortable deceleration.
    Anything else: refuse."""
    r, s, v, length = f["route"], f["s"], f["v"], f["length"]
    ra, rb = r[rows, None], r[None, :]
    za, pzr = z[rows], pz[rows]
    prio = net.yields[ra, rb, za] & zone_ok[rows] & (f["state"] == FREE)[None, :]
    rear_b, front_b = s - length / 2, s + length / 2
    clear_b = net.clear_m[rb, ra, pzr]
    pending = prio & (rear_b[None, :] < clear_b)
    if not pending.any():
        return np.ones(len(rows), dtype=bool)
    zone_b = net.zone_start_m[rb, ra, pzr]
    zone_a = net.zone_start_m[ra, rb, za]
    meet_b = np.where(np.isnan(net.merge_m[rb, ra, pzr]), zone_b, net.merge_m[rb, ra, pzr])
    meet_a = np.where(np.isnan(net.merge_m[ra, rb, za]), zone_a, net.merge_m[ra, rb, za])
    front_a = (s[rows] + length[rows] / 2)[:, None]
    v_a, accel_a = v[rows, None], START_ACCEL_FACTOR * f["accel"][rows, None]
    t_me = kinematic_time_s(meet_a - front_a, v_a, accel_a)
    t_clear = (clear_b - rear_b[None, :]) / np.maximum(v[None, :], 0.1)
    lead_ok = t_me - t_clear >= LEAD_HEADWAY_FACTOR * f["headway"][rows, None]
    t_b = kinematic_time_s(meet_b - front_b[None, :], v[None, :], TTA_ACCEL_MPS2)
    lag_ok = (t_b >= t_me + f["crit_gap"][rows, None]) & (meet_b > front_b[None, :])
    # ... and can follow me from there braking gently: from its speed down to
    # the one I will have at the merge, over the gap it will have then.
    v_b = v[None, :]
    v_me = np.minimum(np.sqrt(v_a**2 + 2.0 * accel_a * np.maximum(meet_a - front_a, 0.0)), v_b)
    room = (t_b - t_me) * v_b - length[rows, None] - f["min_gap"][None, :]
    need = np.maximum(v_b - v_me, 0.0) ** 2 / (2.0 * np.maximum(room, 0.1))
    lag_ok &= need <= LAG_DECEL_FACTOR * f["decel"][None, :]
    return ~np.any(pending & ~lead_ok & ~lag_ok, axis=1)


def my_turn(
    net: RouteNetwork,
    rows: IntArray,
    f: Fleet,
    z: IntArray,
    zone_ok: np.ndarray,
    pz: IntArray,
) -> np.ndarray:
    """(len(rows),) whether each driver waiting at a stop line may go now."""
    r, state = f["route"], f["state"]
    conflict = zone_ok[rows]
    rear_b = f["s"] - f["length"] / 2
    clear_b = net.clear_m[r[None, :], r[rows, None], pz[rows]]
    inside = (
        (state == FREE)[None, :] & ~np.isnan(net.stop_s_m[r])[None, :] & (rear_b[None, :] < clear_b)
    )
    arrival = f["arrival_t"]
    standing = ((state == STOPPED) | (state == WAITING))[None, :]
    earlier = (arrival[None, :] < arrival[rows, None]) | (
        (arrival[None, :] == arrival[rows, None]) & (f["vid"][None, :] < f["vid"][rows, None])
    )
    return ~np.any(conflict & (inside | (standing & earlier)), axis=1)
