"""The service's track store: agents appear, vanish, reappear, are forgotten,
and reused ids start new tracks."""

import numpy as np

from replay.types import HISTORY_FRAMES, AgentType
from service.tracks import SceneTracks, TrackConfig, TrackStore

CAR, PED = AgentType.CAR, AgentType.PEDESTRIAN


def _update(store: TrackStore, tracks: SceneTracks, frame: int, agents: dict):
    """agents: id -> (x, y, type, route)."""
    ids = np.array(list(agents), dtype=np.int64)
    xy = np.array([a[:2] for a in agents.values()], dtype=float).reshape(-1, 2)
    types = tuple(a[2] for a in agents.values())
    routes = tuple(a[3] for a in agents.values())
    sizes = np.full(len(ids), 4.0)
    return store.update(tracks, frame, ids, types, xy, routes, sizes, sizes / 2)


def _row(tracks: SceneTracks, agent: int) -> int:
    return tracks.slot_of()[agent]


def test_histories_fill_shift_and_keep_gaps_where_an_agent_was_missing() -> None:
    store, tracks = TrackStore(), SceneTracks()
    for frame in range(HISTORY_FRAMES):
        agents = {7: (1.0 * frame, 0.0, CAR, "r1"), 9: (0.0, 2.0 * frame, CAR, None)}
        if frame == 4:
            del agents[9]  # vanishes for one frame
        tracks, update = _update(store, tracks, frame, agents)
        assert tracks.ids[update.slots].tolist() == list(agents)  # slot of each agent
        assert update.new.tolist() == ([True, True] if frame == 0 else [False] * len(agents))
    a, b = _row(tracks, 7), _row(tracks, 9)
    assert tracks.history_valid[a].all()
    np.testing.assert_array_equal(tracks.history_xy_m[a, :, 0], np.arange(HISTORY_FRAMES))
    assert tracks.history_valid[b].tolist() == [k != 4 for k in range(HISTORY_FRAMES)]
    # The Kalman state has followed 1 m per frame along x.
    np.testing.assert_allclose(tracks.kalman.velocity_mps[a], [10.0, 0.0], atol=0.5)
    # A frame gap of 3 shifts the histories by 3; the missing frames are invalid.
    tracks, _ = _update(store, tracks, HISTORY_FRAMES + 2, {7: (12.0, 0.0, CAR, "r1")})
    assert tracks.history_valid[_row(tracks, 7)].tolist()[-3:] == [False, False, True]


def test_an_agent_missing_too_long_is_forgotten_and_comes_back_new() -> None:
    store = TrackStore(TrackConfig(drop_after_frames=3))
    tracks, _ = _update(store, SceneTracks(), 0, {1: (0.0, 0.0, CAR, None), 2: (5, 5, CAR, None)})
    for frame in (1, 2, 3):
        tracks, update = _update(store, tracks, frame, {2: (5.0, 5.0, CAR, None)})
        assert update.dropped == () and 1 in tracks.ids  # still remembered
    tracks, update = _update(store, tracks, 4, {2: (5.0, 5.0, CAR, None)})
    assert update.dropped == (1,) and 1 not in tracks.ids
    tracks, update = _update(store, tracks, 5, {1: (0.5, 0.0, CAR, None)})
    assert update.new.tolist() == [True]
    assert tracks.history_valid[_row(tracks, 1)].sum() == 1


def test_a_reused_id_starts_a_new_track() -> None:
    store, tracks = TrackStore(), SceneTracks()
    for frame in range(5):
        tracks, _ = _update(
            store,
            tracks,
            frame,
            {3: (1.0 * frame, 0.0, CAR, "r"), 4: (0.0, 0.0, CAR, "r"), 5: (9.0, 9.0, CAR, "r")},
        )
    # id 3 moves on normally; id 4 reappears 40 m away in one frame (no car can);
    # id 5 comes back as a pedestrian where it was.
    agents = {3: (5.0, 0.0, CAR, "r"), 4: (40.0, 0.0, CAR, "r"), 5: (9.0, 9.0, PED, None)}
    tracks, update = _update(store, tracks, 5, agents)
    assert update.reused == (4, 5) and update.dropped == ()
    assert update.new.tolist() == [False, True, True]
    for agent in (4, 5):
        assert tracks.history_valid[_row(tracks, agent)].sum() == 1  # its history restarts
    assert tracks.history_valid[_row(tracks, 3)].sum() == 6
    assert tracks.agent_types[_row(tracks, 5)] is PED and tracks.routes[_row(tracks, 5)] is None
    np.testing.assert_allclose(tracks.kalman.xy_m[_row(tracks, 4)], [40.0, 0.0])


def test_a_frame_far_ahead_costs_a_bounded_update() -> None:
    """Frame ids come off the wire: a jump of 2**62 frames must not step the
    filters 2**62 times (it took forever). After the gap the old history is
    gone, as after any long gap; an agent absent from the far frame is forgotten."""
    store, tracks = TrackStore(), SceneTracks()
    for frame in range(3):
        tracks, _ = _update(store, tracks, frame, {7: (1.0 * frame, 0.0, CAR, "r1")})
    far = 2**62
    tracks, _ = _update(store, tracks, 3, {7: (3.0, 0.0, CAR, "r1"), 8: (0.0, 9.0, CAR, None)})
    tracks, update = _update(store, tracks, far, {7: (4.0, 0.0, CAR, "r1")})
    assert update.dropped == (8,) and update.new.tolist() == [False]
    assert tracks.frame == far and tracks.history_valid[_row(tracks, 7)].tolist() == (
        [False] * (HISTORY_FRAMES - 1) + [True]
    )
    assert np.all(np.isfinite(tracks.kalman.mean))


def test_each_track_is_the_filter_of_its_own_observations() -> None:
    """Agents coming, missing frames, leaving and frame gaps, in shuffled order,
    and runs of the usual frame (the next one, the store's agents in its
    order): every agent's history and Kalman state are those of its own
    observations alone (one CvKalman per agent), and the slots are the kept
    tracks in their order, then the new ones in the frame's order."""
    rng = np.random.default_rng(3)
    store, tracks = TrackStore(TrackConfig(drop_after_frames=4)), SceneTracks()
    kalman = store.kalman
    own: dict[int, tuple] = {}  # id -> (state, last frame)
    observed: dict[int, dict[int, float]] = {}  # id -> frame -> x, since its track began
    frame = 0
    usual = 0
    for _ in range(120):
        if len(tracks) and rng.random() < 0.5:
            frame += 1
            ids = tracks.ids.tolist()
            usual += 1
        else:
            frame += int(rng.choice([1, 1, 1, 2, 3]))
            ids = [int(a) for a in rng.permutation(12)[: rng.integers(4, 10)]]
        agents = {a: (a * 10.0 + 0.3 * frame, float(a), CAR, f"r{a}") for a in ids}
        before = tracks.ids.tolist()
        tracks, update = _update(store, tracks, frame, agents)
        kept = [a for a in before if a in tracks.ids.tolist()]
        assert tracks.ids.tolist()[: len(kept)] == kept
        assert tracks.ids[update.slots].tolist() == ids
        for a in update.dropped:
            own.pop(a, None)
        for a, (x, y, _, _) in agents.items():
            z = np.array([[x, y]])
            if a not in own or update.new[ids.index(a)]:
                state = kalman.init(z)
                observed[a] = {}
            else:
                state, last = own[a]
                state = kalman.correct(kalman.advance(state, frame - last), z)
            own[a] = (state, frame)
            observed[a][frame] = x
            k = _row(tracks, a)
            np.testing.assert_allclose(tracks.kalman.mean[k], state.mean[0], atol=1e-9)
            np.testing.assert_allclose(tracks.kalman.cov[k], state.cov[0], atol=1e-9)
            assert tracks.routes[k] == f"r{a}" and tracks.last_seen[k] == frame
            at = frame - HISTORY_FRAMES + 1 + np.arange(HISTORY_FRAMES)
            valid = [int(f) in observed[a] for f in at]
            assert tracks.history_valid[k].tolist() == valid
            np.testing.assert_array_equal(
                tracks.history_xy_m[k, valid, 0], [observed[a][int(f)] for f in at[valid]]
            )
    assert usual > 40  # the usual frames were among them


def test_a_new_agent_starts_at_its_observed_velocity() -> None:
    store, tracks = TrackStore(), SceneTracks()
    ids = np.array([1, 2], dtype=np.int64)
    xy = np.array([[0.0, 0.0], [5.0, 5.0]])
    sizes = np.full(2, 4.0)
    velocity = np.array([[10.0, -2.0], [np.nan, np.nan]])  # the second: none observed
    tracks, _ = store.update(tracks, 0, ids, (CAR, CAR), xy, (None, None), sizes, sizes, velocity)
    config = store.kalman.config
    np.testing.assert_array_equal(tracks.kalman.mean[_row(tracks, 1)], [0.0, 0.0, 10.0, -2.0])
    np.testing.assert_array_equal(tracks.kalman.mean[_row(tracks, 2)], [5.0, 5.0, 0.0, 0.0])
    velocity_var = np.diagonal(tracks.kalman.cov, axis1=1, axis2=2)[:, 2:]
    assert velocity_var[_row(tracks, 1)].tolist() == [config.observed_speed_std_mps**2] * 2
    assert velocity_var[_row(tracks, 2)].tolist() == [config.initial_speed_std_mps**2] * 2
    # The first prediction drives on at the observed velocity; without one it stands.
    mean = store.kalman.predict(tracks.kalman).mean_xy_m
    steps_s = np.arange(1, mean.shape[1] + 1) * config.frame_period_s
    np.testing.assert_allclose(mean[_row(tracks, 1)], np.outer(steps_s, [10.0, -2.0]))
    np.testing.assert_allclose(mean[_row(tracks, 2)], np.tile([5.0, 5.0], (len(steps_s), 1)))
    # A known agent is filtered, not started again from the velocity it reports.
    later = np.array([[1.0, -0.2], [5.0, 5.0]])
    odd = np.array([[-30.0, 0.0], [0.0, 0.0]])
    tracks, update = store.update(
        tracks, 1, ids, (CAR, CAR), later, (None, None), sizes, sizes, odd
    )
    assert not update.new.any()
    assert tracks.kalman.mean[_row(tracks, 1), 2] > 0
