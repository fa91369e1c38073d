"""Reference paths and the Frenet projection."""

import numpy as np
import pytest

from replay.geometry import (
    PATH_EXTENSION_M,
    ReferencePath,
    arc_length_m,
    resample_polyline,
    smooth_polyline,
)

RADIUS_M = 20.0


def _arc(radius_m: float, start_rad: float, end_rad: float, n: int = 2000) -> np.ndarray:
    th = np.linspace(start_rad, end_rad, n)
    return np.stack([radius_m * np.cos(th), radius_m * np.sin(th)], axis=1)


def _u_turn() -> np.ndarray:
    """Drive north up an arm, go 330 degrees round a circle, leave south beside the entry:
    the entry and exit legs run 4 m apart, far apart in arc length."""
    entry = np.stack([np.full(60, 2.0), np.linspace(-80.0, -RADIUS_M, 60)], axis=1)
    th0 = np.arctan2(-RADIUS_M, 2.0)
    circle = _arc(RADIUS_M, th0, th0 + np.deg2rad(330.0))[1:]
    exit_leg = np.stack([np.full(60, -2.0), np.linspace(circle[-1, 1], -80.0, 60)], axis=1)
    return smooth_polyline(np.concatenate([entry, circle, exit_leg]), window_m=16.0)


PATHS = {
    "straight": np.stack([np.linspace(0, 100, 11), np.zeros(11)], axis=1),
    "circle": _arc(RADIUS_M, 0.0, 1.5 * np.pi),
    "s_curve": np.concatenate(
        [_arc(30.0, np.pi, np.pi / 2), _arc(30.0, -np.pi / 2, 0.0) + [0, 60]]
    ),
    "u_turn": _u_turn(),
}


@pytest.mark.parametrize("name", PATHS, ids=list(PATHS))
def test_frenet_round_trip(name: str) -> None:
    path = ReferencePath.from_polyline(name, PATHS[name], 10.0)
    rng = np.random.default_rng(0)
    s = rng.uniform(path.start_s_m + 1, path.end_s_m - 1, 500)
    min_radius_m = 1.0 / (np.max(np.abs(path.curvature_per_m(path.s_m))) + 1e-12)
    assert min_radius_m > 5.0
    d_max = min(3.0, 0.3 * min_radius_m)  # well inside the smallest radius of curvature
    d = rng.uniform(-d_max, d_max, 500)
    s_back, d_back = path.project(path.point(s, d), s_hint_m=s)
    # Tolerance: the polyline's chords cut the true curve; 0.5 m vertices at R = 20 m.
    np.testing.assert_allclose(s_back, s, atol=0.1)
    np.testing.assert_allclose(d_back, d, atol=0.01)


def test_resampled_vertices_are_evenly_spaced() -> None:
    path = ReferencePath.from_polyline("c", PATHS["circle"], 8.0)
    np.testing.assert_allclose(np.diff(path.s_m), 0.5, atol=0.01)
    assert path.s_m[0] == pytest.approx(-PATH_EXTENSION_M, abs=0.5)
    assert path.end_s_m == pytest.approx(1.5 * np.pi * RADIUS_M + PATH_EXTENSION_M, abs=0.5)


def test_projection_of_a_trajectory_is_continuous_where_the_path_passes_close_to_itself() -> None:
    path = ReferencePath.from_polyline("u", PATHS["u_turn"], 8.0)
    true_s = np.arange(0.0, path.end_s_m - PATH_EXTENSION_M, 0.8)
    traj = path.point(true_s, 2.4)  # 2.4 m left of centre: nearer the other leg on the way out
    s, d = path.project_trajectory(traj)
    np.testing.assert_allclose(s, true_s, atol=0.1)
    np.testing.assert_allclose(d, 2.4, atol=0.02)
    # The fixture is a real trap: the plain nearest foot point jumps to the other leg,
    # at the start as well as on the way out.
    s_nearest, _ = path.project(traj)
    assert abs(s_nearest[0] - true_s[0]) > 50.0
    assert abs(s_nearest[-1] - true_s[-1]) > 50.0


def test_projection_is_linear_past_both_ends() -> None:
    path = ReferencePath.from_polyline("line", PATHS["straight"], 10.0)
    far = np.array([[-500.0, 2.0], [700.0, -1.5]])  # beyond the 60 m extensions
    s, d = path.project(far)
    np.testing.assert_allclose(s, [-500.0, 700.0])
    np.testing.assert_allclose(d, [2.0, -1.5])
    np.testing.assert_allclose(path.point(s, d), far)


def test_lateral_offset_is_positive_to_the_left_of_travel() -> None:
    path = ReferencePath.from_polyline("c", PATHS["circle"], 8.0)  # counter-clockwise
    s, d = path.project(np.array([[10.0, 1.0], [30.0, 1.0]]))  # inside, outside the circle
    assert d[0] == pytest.approx(RADIUS_M - np.hypot(10, 1), abs=0.01)
    assert d[1] == pytest.approx(RADIUS_M - np.hypot(30, 1), abs=0.01)


def test_curvature_and_heading_of_a_circle() -> None:
    path = ReferencePath.from_polyline("c", PATHS["circle"], 8.0)
    s = np.linspace(5.0, 80.0, 20)
    np.testing.assert_allclose(path.curvature_per_m(s), 1.0 / RADIUS_M, rtol=0.05)
    np.testing.assert_allclose(path.curvature_per_m([-30.0, path.end_s_m - 10]), 0.0, atol=1e-9)
    pos = path.point(s)
    expected = np.arctan2(pos[:, 1], pos[:, 0]) + np.pi / 2
    np.testing.assert_allclose(np.cos(path.heading_rad(s) - expected), 1.0, atol=1e-3)


def test_speed_limit_and_stop_lines_follow_the_input_arc_length() -> None:
    xy = PATHS["straight"]
    limits = np.where(xy[:, 0] < 50, 14.0, 8.0)
    path = ReferencePath.from_polyline("line", xy, limits, stop_s_m=(70.0, 30.0))
    assert path.stop_s_m == (30.0, 70.0)
    assert path.speed_limit_at(10.0) == pytest.approx(14.0)
    assert path.speed_limit_at(90.0) == pytest.approx(8.0)
    assert path.next_stop_s_m(31.0) == 70.0
    assert path.next_stop_s_m(71.0) is None


def test_smoothing_removes_noise_but_keeps_lines_and_end_points() -> None:
    line = PATHS["straight"]
    np.testing.assert_allclose(smooth_polyline(line)[:, 1], 0.0, atol=1e-12)
    rng = np.random.default_rng(1)
    noisy = resample_polyline(line, 0.5) + rng.normal(0, 0.1, (201, 2)) * [0, 1]
    smooth = smooth_polyline(noisy)
    assert np.std(smooth[5:-5, 1]) < 0.4 * np.std(noisy[:, 1])
    np.testing.assert_allclose(smooth[[0, -1]], noisy[[0, -1]])


def test_track_path_of_a_parked_agent_is_a_line_along_its_heading() -> None:
    parked = np.array([[5.0, 5.0]] * 30) + np.random.default_rng(2).normal(0, 0.01, (30, 2))
    path = ReferencePath.from_track("p", parked, heading_rad=np.pi / 2, speed_limit_mps=8.0)
    np.testing.assert_allclose(path.heading_rad(path.s_m[:-1]), np.pi / 2, atol=1e-9)
    s, d = path.project(np.array([[5.0, 40.0]]))
    assert abs(d[0]) < 0.05 and s[0] > 30.0


def test_track_path_follows_the_track() -> None:
    truth = ReferencePath.from_polyline("c", PATHS["circle"], 8.0)
    rng = np.random.default_rng(3)
    track = truth.point(np.arange(0.0, 90.0, 0.9), rng.normal(0, 0.05, 100))
    path = ReferencePath.from_track("t", track, 0.0, 8.0)
    _, d = truth.project_trajectory(path.point(np.arange(0.0, 89.0, 1.0)))
    assert np.max(np.abs(d[1:])) < 0.1  # the end points keep their own noise (0.05 m std)
    assert arc_length_m(path.xy_m)[-1] == pytest.approx(89.0 + 2 * PATH_EXTENSION_M, abs=2.0)


def test_hinted_projection_finds_the_nearest_foot_point_within_the_window() -> None:
    """A hint limits the search to foot points with |s - hint| <= window (and
    only the segments that can hold one are examined): checked against every
    segment's foot point, on the U-turn where the nearest point overall lies on
    the other leg."""
    path = ReferencePath.from_polyline("u", _u_turn(), 10.0)
    rng = np.random.default_rng(4)
    n = 200
    hints = rng.uniform(path.s_m[0] - 20.0, path.s_m[-1] + 20.0, n)
    windows = rng.uniform(2.0, 15.0, n)
    points = path.point(hints + rng.uniform(-3.0, 3.0, n), rng.uniform(-6.0, 6.0, n))
    s, d = path.project(points, hints, windows)
    starts, ends = path.xy_m[:-1], path.xy_m[1:]
    seg = ends - starts
    length = np.hypot(*seg.T)
    last = len(seg) - 1
    for i in range(n):
        tau = np.einsum("sk,sk->s", points[i] - starts, seg) / length
        tau = np.clip(tau, [-np.inf] + [0.0] * last, [*length[:-1], np.inf])  # end rays
        foot_s = path.s_m[:-1] + tau
        foot = starts + (tau / length)[:, None] * seg
        dist = np.hypot(*(foot - points[i]).T)
        inside = np.abs(foot_s - hints[i]) <= windows[i]
        best = dist[inside].min() if inside.any() else dist.min()
        assert abs(d[i]) == pytest.approx(best, abs=1e-9)
    # a hint far off the path's range leaves no candidate: the nearest overall
    far = path.project(points[:5], np.full(5, 1e6), 1.0)
    np.testing.assert_allclose(far[0], path.project(points[:5])[0])
