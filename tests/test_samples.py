"""Cutting 40-frame samples out of recordings."""

import numpy as np
import pytest

from replay.geometry import ReferencePath
from replay.samples import SampleConfig, build_samples, count_windows, sample_fingerprint
from replay.types import AgentKey, AgentType, Recording, Track, TrackFormat

LANE = ReferencePath.from_polyline("lane", np.array([[0.0, 0.0], [1000.0, 0.0]]), 10.0)


def _track(
    track_id: int,
    frames: range | list[int],
    x0_m: float,
    speed_mps: float,
    y_m: float = 0.0,
    case_id: int | None = None,
) -> Track:
    f = np.asarray(list(frames), dtype=np.int64)
    x = x0_m + speed_mps * 0.1 * (f - f[0])
    return Track(
        key=AgentKey(case_id, track_id),
        agent_type=AgentType.CAR,
        frame_ids=f,
        timestamp_ms=100 * f,
        xy_m=np.stack([x, np.full(len(f), y_m)], axis=1),
        velocity_mps=np.tile([speed_mps, 0.0], (len(f), 1)),
        heading_rad=np.zeros(len(f)),
        length_m=4.5,
        width_m=1.8,
    )


def _recording(*tracks: Track) -> Recording:
    return Recording("test.csv", TrackFormat.VEHICLE, tracks)


def _paths(rec: Recording) -> dict[AgentKey, ReferencePath]:
    return {t.key: LANE for t in rec.tracks}


WINDOW_CASES = {
    # frames observed -> windows at stride 5: floor((L - 40) / 5) + 1 per contiguous run
    "exactly_one_window": (list(range(1, 41)), 1),
    "too_short": (list(range(1, 40)), 0),
    "sixty_frames": (list(range(1, 61)), 5),
    "gap_splits_runs": (list(range(1, 46)) + list(range(50, 90)), 2 + 1),
}


@pytest.mark.parametrize("frames,expected", WINDOW_CASES.values(), ids=list(WINDOW_CASES))
def test_windows_are_cut_from_contiguous_runs(frames: list[int], expected: int) -> None:
    rec = _recording(_track(1, frames, 0.0, 10.0))
    samples = build_samples(rec, _paths(rec))
    assert len(samples) == expected == count_windows(rec)
    for s in samples:  # every frame of a window is the target's own, consecutive
        hist_x = s.history_xy_m[:, 0]
        assert np.allclose(np.diff(np.r_[hist_x, s.future_xy_m[:, 0]]), 1.0)


def test_history_ends_at_the_current_frame_and_the_future_follows() -> None:
    rec = _recording(_track(1, range(1, 61), 0.0, 10.0))
    first, second = build_samples(rec, _paths(rec))[:2]
    assert first.frame_id == 10 and second.frame_id == 15
    assert first.timestamp_ms == 1000
    assert first.history_xy_m.shape == (10, 2) and first.future_xy_m.shape == (30, 2)
    np.testing.assert_allclose(first.current_xy_m, [9.0, 0.0])
    np.testing.assert_allclose(first.future_xy_m[0], [10.0, 0.0])
    assert first.current_speed_mps == pytest.approx(10.0)
    assert first.reference_path is LANE


def test_neighbours_within_radius_sorted_by_distance_with_masks_for_late_entry() -> None:
    target = _track(1, range(1, 41), 0.0, 10.0)
    near_late = _track(2, range(5, 41), 14.0, 9.0)  # enters at frame 5: 4 history frames missing
    near_leaving = _track(3, range(1, 20), -12.0, 10.0, y_m=3.0)  # leaves at frame 19
    far = _track(4, range(1, 41), 200.0, 10.0)
    rec = _recording(target, near_late, near_leaving, far)
    samples = [s for s in build_samples(rec, _paths(rec)) if s.target == target.key]
    (s,) = samples
    assert s.neighbour_keys == (near_late.key, near_leaving.key)  # distance 5.9 m, then 12.4 m
    late = s.neighbour_history_valid[0]
    assert late.tolist() == [False] * 4 + [True] * 6
    np.testing.assert_array_equal(s.neighbour_history_xy_m[0, :4], 0.0)
    np.testing.assert_allclose(s.neighbour_history_xy_m[0, 4], near_late.xy_m[0])
    assert s.neighbour_history_valid[1].all()
    assert s.neighbour_future_valid[1].sum() == 19 - 10  # frames 11..19
    assert s.neighbour_future_valid[0].all()
    assert s.neighbour_paths == (LANE, LANE)


def test_neighbour_radius_is_configurable() -> None:
    rec = _recording(_track(1, range(1, 41), 0.0, 10.0), _track(2, range(1, 41), 25.0, 10.0))
    wide = build_samples(rec, _paths(rec), SampleConfig(neighbour_radius_m=30.0))
    narrow = build_samples(rec, _paths(rec), SampleConfig(neighbour_radius_m=20.0))
    assert [len(s.neighbour_keys) for s in wide] == [1, 1]
    assert [len(s.neighbour_keys) for s in narrow] == [0, 0]


def test_challenge_cases_are_separate_scenes() -> None:
    a = _track(1, range(1, 41), 0.0, 10.0, case_id=1)
    b = _track(1, range(1, 41), 2.0, 10.0, case_id=2)  # same track id, other case, 2 m away
    rec = Recording("c.csv", TrackFormat.CHALLENGE_VEHICLE, (a, b))
    samples = build_samples(rec, _paths(rec))
    assert [s.target for s in samples] == [a.key, b.key]
    assert all(len(s.neighbour_keys) == 0 for s in samples)


def test_missing_reference_path_is_an_error_naming_the_track() -> None:
    rec = _recording(_track(7, range(1, 41), 0.0, 10.0))
    with pytest.raises(ValueError, match="7"):
        build_samples(rec, {})


@pytest.mark.parametrize(
    "kwargs",
    [{"stride_frames": 0}, {"history_frames": 0}, {"neighbour_radius_m": -1.0}],
    ids=["stride", "history", "radius"],
)
def test_bad_config_names_the_field(kwargs: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        SampleConfig(**kwargs)


def test_the_fingerprint_follows_the_data_not_the_path_it_was_read_by() -> None:
    track = _track(1, range(1, 61), 0.0, 10.0)
    by_path = {}
    for path in ("runs/data/test.csv", "./runs/data/test.csv", "/work/runs/data/test.csv"):
        rec = Recording(path, TrackFormat.VEHICLE, (track,))
        by_path[path] = sample_fingerprint(build_samples(rec, _paths(rec)))
    assert len(set(by_path.values())) == 1
    faster = _track(1, range(1, 61), 0.0, 10.5)  # other data under the same name
    rec = Recording("runs/data/test.csv", TrackFormat.VEHICLE, (faster,))
    assert sample_fingerprint(build_samples(rec, _paths(rec))) not in by_path.values()
    other = Recording("runs/data/other.csv", TrackFormat.VEHICLE, (track,))
    assert sample_fingerprint(build_samples(other, _paths(other))) not in by_path.values()
