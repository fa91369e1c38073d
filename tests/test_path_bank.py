"""PathBank: one vectorised call over points on many paths gives exactly what
ReferencePath's per-path methods give."""

import numpy as np
import pytest
from test_geometry import PATHS

from replay.geometry import ReferencePath
from replay.path_bank import PathBank


def _paths() -> list[ReferencePath]:
    return [ReferencePath.from_polyline(name, xy, 10.0) for name, xy in PATHS.items()]


def _points_near(
    paths: list[ReferencePath], rng: np.random.Generator, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    which = rng.integers(0, len(paths), n)
    s = np.array([rng.uniform(paths[w].start_s_m - 20, paths[w].end_s_m + 20) for w in which])
    xy = np.stack([paths[w].point(v, d) for w, v, d in zip(which, s, rng.normal(0, 4, n))])
    return which, s, xy


def test_point_and_heading_equal_the_per_path_ones() -> None:
    paths, rng = _paths(), np.random.default_rng(1)
    bank = PathBank(paths)
    which = rng.integers(0, len(paths), 300)
    s = rng.uniform(-100.0, 300.0, (300, 7))  # past both ends too: extrapolated rays
    d = rng.normal(0.0, 3.0, (300, 7))
    point, heading = bank.point_and_heading(which, s, d)
    want = np.stack([paths[w].point(v, o) for w, v, o in zip(which, s, d)])
    np.testing.assert_array_equal(point, want)
    want_heading = np.stack([paths[w].heading_rad(v) for w, v in zip(which, s)])
    np.testing.assert_array_equal(heading, want_heading)


@pytest.mark.parametrize("arc_hint", [False, True])
@pytest.mark.parametrize("heading_hint", [False, True])
def test_projection_equals_the_per_path_one(arc_hint: bool, heading_hint: bool) -> None:
    paths, rng = _paths(), np.random.default_rng(2)
    bank = PathBank(paths)
    n = 600
    which, s_true, xy = _points_near(paths, rng, n)
    # Some hints far off (no candidate in the window: the whole path's nearest),
    # some absent (NaN).
    hint = s_true + rng.normal(0.0, 6.0, n) + np.where(rng.random(n) < 0.1, 80.0, 0.0)
    hint[rng.random(n) < 0.2] = np.nan
    window = rng.uniform(1.0, 15.0, n)
    heading = np.where(rng.random(n) < 0.7, rng.uniform(-np.pi, np.pi, n), np.nan)
    s, d = bank.project(
        which,
        xy,
        hint if arc_hint else None,
        window,
        heading if heading_hint else None,
    )
    for i in range(n):
        want = paths[which[i]].project(
            xy[i],
            None if not arc_hint or np.isnan(hint[i]) else float(hint[i]),
            float(window[i]),
            None if not heading_hint or np.isnan(heading[i]) else float(heading[i]),
        )
        assert (s[i], d[i]) == (float(want[0]), float(want[1])), i
    if arc_hint:  # the hints mattered: on the U-turn nearest-overall differs
        free, _ = bank.project(which, xy)
        assert np.any(free != s)


def test_rows_of_paths_and_bad_banks() -> None:
    paths = _paths()
    bank, rows = PathBank.of([paths[2], paths[0], paths[2]])
    assert len(bank) == 2 and rows.tolist() == [0, 1, 0]
    assert bank.rows([paths[0]]).tolist() == [1]
    with pytest.raises(ValueError, match="'circle' is not in the bank"):
        bank.rows([paths[1]])
    with pytest.raises(ValueError, match="at least one path"):
        PathBank([])
    with pytest.raises(ValueError, match="once"):
        PathBank([paths[0], paths[0]])
    s, d = bank.project(np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    assert s.shape == d.shape == (0,)
