"""The offline replay of the service's blended fallback: shares learnt per
recording, from what was observed before each sample's current frame only."""

from types import SimpleNamespace

import numpy as np
from motion_samples import make_samples

from detectors.base import NEVER
from detectors.evaluation import SplitOutcome
from predictors.prediction import Prediction
from replay.samples import Observed, advance
from replay.types import FUTURE_FRAMES
from service.offline.experiment_blend import (
    _from_fire_step,
    blended_fallback,
    blended_trusted,
)
from service.plan_blend import SHARES

STRIDE = 5  # frames between samples, as the experiments' windows


def _split(n: int, recordings: tuple[str, ...] = ("a",), seed: int = 0):
    """n samples per recording, one every STRIDE frames; what is observed after
    each is a straight drive the Kalman mean gets exactly, the plan 1.5 m to
    one side and the e2e mean 3 m to the same side."""
    rng = np.random.default_rng(seed)
    samples, observed = [], []
    for name in recordings:
        for k in range(n):
            samples.append(SimpleNamespace(source=name, frame_id=100 + STRIDE * k))
            start = rng.normal(0.0, 50.0, 2)
            steps = np.arange(1, FUTURE_FRAMES + 1)[:, None]
            observed.append(start + steps * np.array([1.0, 0.0]))
    observed = np.stack(observed)
    side = np.array([0.0, 1.0])
    means = np.stack([observed + 1.5 * side, observed + 3.0 * side, observed], axis=1)
    return samples, observed, means


def _miss_m(blended: np.ndarray, observed: np.ndarray) -> np.ndarray:
    return np.linalg.norm(blended - observed, axis=-1).mean(axis=1)


def test_each_recording_learns_the_best_blend_from_its_own_past() -> None:
    samples, observed, means = _split(300, ("a", "b"))
    fired = np.ones(len(samples), dtype=bool)
    fired[1::7] = False  # not on the fallback: e2e in the hybrid, and nothing learnt
    replay = blended_fallback(samples, observed, fired, means)
    out, last = replay.fallback_xy_m, replay.last_shares()
    assert set(last) == {"a", "b"}
    for name, shares in last.items():
        assert shares in SHARES.tolist()
        assert shares[2] >= 0.5  # the source that was right has the largest share
        first = next(i for i, s in enumerate(samples) if s.source == name and fired[i])
        np.testing.assert_array_equal(out[first], means[first, 0])  # the plan alone at first
    np.testing.assert_array_equal(out[~fired], means[~fired, 0])
    late = fired & (np.arange(len(samples)) % 300 > 150)
    assert _miss_m(out[late], observed[late]).mean() < 0.5 * 1.5  # better than the plan alone


def test_shares_use_only_what_was_observed_before_the_sample() -> None:
    samples, observed, means = _split(120)
    fired = np.ones(len(samples), dtype=bool)
    out = blended_fallback(samples, observed, fired, means).fallback_xy_m
    # From frame `cut` on, the observations follow the e2e mean instead.
    cut = 100 + STRIDE * 60
    made = np.array([s.frame_id for s in samples])
    frame_of_step = made[:, None] + np.arange(1, FUTURE_FRAMES + 1)[None]
    changed = observed.copy()
    later = frame_of_step > cut
    changed[later] = means[:, 1][later]
    again = blended_fallback(samples, changed, fired, means).fallback_xy_m
    before = made <= cut
    np.testing.assert_array_equal(again[before], out[before])
    assert not np.array_equal(again[~before], out[~before])


def test_the_trusted_blend_starts_from_e2e_and_learns_from_the_trusted_samples_alone() -> None:
    samples, observed, means = _split(300, ("a", "b"))
    trusted = np.zeros(len(samples), dtype=bool)
    trusted[::2] = True
    replay = blended_trusted(samples, observed, trusted, means)
    out, last = replay.fallback_xy_m, replay.last_shares()
    for name, shares in last.items():
        assert shares in SHARES.tolist()  # (plan, e2e, cv), as the fallback's
        assert shares[2] >= 0.5  # the source that was right (cv) has the largest share
        first = next(i for i, s in enumerate(samples) if s.source == name and trusted[i])
        np.testing.assert_array_equal(out[first], means[first, 1])  # e2e alone at first
    late = trusted & (np.arange(len(samples)) % 300 > 150)
    assert _miss_m(out[late], observed[late]).mean() < 0.5 * 3.0  # better than e2e alone
    # what the other samples' observations say does not reach the trusted blend
    changed = observed.copy()
    changed[~trusted] = means[~trusted, 1]
    again = blended_trusted(samples, changed, trusted, means).fallback_xy_m
    np.testing.assert_array_equal(again[trusted], out[trusted])


class _Shifted:
    """A stand-in predictor: the target's last position moved by `offset_m`
    each step ahead (so later predictions differ from earlier ones)."""

    def __init__(self, name: str, offset_m: tuple[float, float]) -> None:
        self.name, self.offset = name, np.array(offset_m)

    def predict_samples(self, samples):
        steps = np.arange(1, FUTURE_FRAMES + 1)[None, :, None]
        mean = np.stack([s.history_xy_m[-1] for s in samples])[:, None] + steps * self.offset
        return Prediction(mean, np.ones_like(mean), None, self.name)


def test_a_sample_joining_later_resolves_the_steps_ahead_of_its_join() -> None:
    """A sample that joins j frames after its current frame brings means made
    then: its step s is observation j + s, and it takes the shares the scene
    has at its join."""
    join = 7
    samples, observed, _ = _split(300, ("a", "b"))
    side = np.array([0.0, 1.0])
    ahead = np.concatenate(
        [observed[:, join:], np.repeat(observed[:, -1:], join, axis=1)], axis=1
    )  # what the Kalman mean made j frames later gets exactly, held past the window
    # the plan: what was observed from the current frame on, 7 m behind the join
    means = np.stack([observed, ahead + 3.0 * side, ahead], axis=1)
    joined = np.ones(len(samples), dtype=bool)
    steps = np.full(len(samples), join)
    replay = blended_fallback(samples, observed, joined, means, steps)
    for name, shares in replay.last_shares().items():
        assert shares[2] >= 0.5, name  # read against observation j + s, cv was right
    # joined at the current frame instead, the plan is the one right
    unshifted = blended_fallback(samples, observed, joined, means)
    assert all(w[0] == 1.0 for w in unshifted.last_shares().values())
    # what is observed after a sample's join frame does not change its blend
    made = np.array([s.frame_id for s in samples])
    cut = 100 + STRIDE * 60 + join
    changed = observed.copy()
    after = (made[:, None] + np.arange(1, FUTURE_FRAMES + 1)[None]) > cut
    changed[after] = observed[after] + 5.0
    again = blended_fallback(samples, changed, joined, means, steps).fallback_xy_m
    before = made + join <= cut
    np.testing.assert_array_equal(again[before], replay.fallback_xy_m[before])
    assert not np.array_equal(again[~before], replay.fallback_xy_m[~before])


def test_steps_past_resolve_steps_leave_the_losses() -> None:
    samples, observed, means = _split(200)
    trusted = np.ones(len(samples), dtype=bool)
    first = np.full(len(samples), 5)
    out = blended_trusted(samples, observed, trusted, means, first).fallback_xy_m
    changed = observed.copy()
    changed[:, 5:] += np.array([0.0, 3.0])  # the later steps follow e2e instead
    again = blended_trusted(samples, changed, trusted, means, first).fallback_xy_m
    np.testing.assert_array_equal(again, out)
    everything = blended_trusted(samples, changed, trusted, means).fallback_xy_m
    assert not np.array_equal(everything, out)


def test_what_a_robot_had_from_the_fire_step_is_the_blend_made_then() -> None:
    samples = make_samples(6, seed=2)[:8]
    plan, e2e, cv = _Shifted("p", (1.0, 0.0)), _Shifted("e", (0.0, 1.0)), _Shifted("c", (1, 1))
    observed = [Observed.recorded(s) for s in samples]
    truth = np.stack([s.future_xy_m for s in samples])
    means = {p: p.predict_samples(samples).mean_xy_m for p in (plan, e2e, cv)}
    split = SplitOutcome(
        samples, observed, truth, means[e2e], means[plan], np.ones(len(samples), bool), plan
    )
    steps = np.array([NEVER, 0, 5, 12, FUTURE_FRAMES, 5, 0, NEVER][: len(samples)])
    stacked = np.stack([means[plan], means[e2e], means[cv]], axis=1)
    after, had = _from_fire_step(split, truth, steps, stacked, e2e, cv)
    for i, k in enumerate(steps.tolist()):
        if k == NEVER or k >= FUTURE_FRAMES:
            assert not after[i].any()
            continue
        np.testing.assert_array_equal(after[i], np.arange(FUTURE_FRAMES) >= k)
        # these short scenes keep the prior's plan alone: the plan made at the fire step
        later = advance(samples[i], k, observed[i]) if k else samples[i]
        want = plan.predict_samples([later]).mean_xy_m[0, : FUTURE_FRAMES - k]
        np.testing.assert_allclose(had[i, k:], want)
        assert not np.allclose(had[i, k:], means[plan][i, k:]) or k == 0
