"""The social LSTM: batching, the model, training and the ensemble."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from motion_samples import make_sample, make_samples, straight_path

import predictors.lstm.batch
from predictors.lstm.batch import (
    BatchConfig,
    Frame,
    batch_from_samples,
    batch_from_scene,
    path_s_now_m,
)
from predictors.lstm.ensemble import stack_members, train_ensemble, unstack_members
from predictors.lstm.social_lstm import LstmConfig, Normalisation, SocialLstm
from predictors.lstm.stacked import StackedLstm
from predictors.lstm.training import TrainConfig, evaluate, train_lstm
from predictors.prediction import ade_m
from replay.geometry import HINT_WINDOW_M, ReferencePath
from replay.types import FUTURE_FRAMES, HISTORY_FRAMES
from service.bench.lstm import bench_lstm

SMALL = LstmConfig(embedding_size=8, hidden_size=16, pooling_size=16, path_size=16, head_size=32)
FAST_TRAIN = TrainConfig(max_epochs=3, patience_epochs=3, batch_size=32, learning_rate=3e-3)


@pytest.fixture(scope="module")
def samples() -> list:
    return make_samples(60, seed=1)


@pytest.fixture(scope="module")
def val_samples() -> list:
    return make_samples(15, seed=2)


def _model(config: LstmConfig = SMALL, seed: int = 0, members: int = 1) -> SocialLstm:
    torch.manual_seed(seed)
    return SocialLstm(config, Normalisation(position_scale_m=12.0, step_scale_m=0.8), members)


# ---- batching -------------------------------------------------------------------


def test_batch_is_centred_on_each_target(samples: list) -> None:
    batch = batch_from_samples(samples[:12])
    assert batch.target_history_m.shape == (12, HISTORY_FRAMES, 2)
    assert batch.path_ahead_m.shape == (12, 20, 2)
    assert batch.future_m is not None and batch.future_m.shape == (12, FUTURE_FRAMES, 2)
    assert batch.target_history_m.dtype == torch.float32
    assert torch.all(batch.target_history_m[:, -1] == 0)
    for i, s in enumerate(samples[:12]):
        origin = s.history_xy_m[-1]
        np.testing.assert_allclose(batch.origin_xy_m[i], origin)
        np.testing.assert_allclose(batch.target_history_m[i], s.history_xy_m - origin, atol=1e-4)
        np.testing.assert_allclose(batch.future_m[i], s.future_xy_m - origin, atol=1e-4)
        # Slots hold the neighbours within 30 m, nearest first (by last valid position).
        last = [xy[v][-1] for xy, v in zip(s.neighbour_history_xy_m, s.neighbour_history_valid)]
        dist = np.array([np.hypot(*(p - origin)) for p in last]).reshape(-1)
        order = [j for j in np.argsort(dist, kind="stable") if dist[j] <= 30.0]
        k = len(order)
        assert batch.neighbour_mask[i].sum() == k
        valid = batch.neighbour_valid[i, :k].numpy()
        np.testing.assert_array_equal(valid, s.neighbour_history_valid[order])
        want = np.where(valid[..., None], s.neighbour_history_xy_m[order] - origin, 0.0)
        np.testing.assert_allclose(batch.neighbour_history_m[i, :k], want, atol=1e-4)
        assert not batch.neighbour_valid[i, k:].any()
        # The path starts at the target's foot point and runs 2 m per point.
        steps = np.diff(batch.path_ahead_m[i].numpy(), axis=0)
        np.testing.assert_allclose(np.hypot(*steps.T), 2.0, atol=0.05)
        s_now, d_now = s.reference_path.project(origin[None], batch.path_s_m[i])
        np.testing.assert_allclose(
            batch.path_ahead_m[i, 0].numpy() + origin,
            s.reference_path.point(s_now[0]),
            atol=1e-4,
        )
    world = batch.to_world(batch.future_m.numpy())
    np.testing.assert_allclose(world, np.stack([s.future_xy_m for s in samples[:12]]), atol=1e-4)


def test_neighbours_are_the_nearest_within_the_radius() -> None:
    path = straight_path()
    xy = path.point(np.arange(40) * 1.0)
    offsets = {"n5": 5.0, "n40": 40.0, "n10": 10.0, "n20": 20.0}
    neighbours = [xy + [0.0, dy] for dy in offsets.values()]
    sample = make_sample(xy, path, neighbours)
    batch = batch_from_samples([sample], BatchConfig(max_neighbours=2))
    assert batch.neighbour_slots == 2 and batch.neighbour_mask.all()
    np.testing.assert_allclose(batch.neighbour_offset_m[0, :, 1], [5.0, 10.0], atol=1e-5)
    wide = batch_from_samples([sample], BatchConfig(neighbour_radius_m=25.0))
    np.testing.assert_allclose(wide.neighbour_offset_m[0, :, 1], [5.0, 10.0, 20.0], atol=1e-5)


def test_path_aligned_frame_puts_the_path_heading_on_x() -> None:
    heading = np.deg2rad(60.0)
    path = straight_path(heading)
    xy = path.point(10.0 + np.arange(40) * 0.8, 0.5)
    sample = make_sample(xy, path, [path.point(30.0 + np.arange(40) * 0.8)])
    centred = batch_from_samples([sample])
    aligned = batch_from_samples([sample], BatchConfig(frame=Frame.PATH_ALIGNED))
    assert aligned.frame is Frame.PATH_ALIGNED and centred.frame is Frame.CENTRED
    hist = aligned.target_history_m[0].numpy()
    np.testing.assert_allclose(hist[:, 1], 0.0, atol=1e-4)  # moving along +x
    assert np.all(np.diff(hist[:, 0]) > 0)
    np.testing.assert_allclose(aligned.path_ahead_m[0, :, 1], -0.5, atol=1e-4)  # path on the right
    np.testing.assert_allclose(aligned.neighbour_offset_m[0, 0], [20.0 - 0.0, -0.5], atol=0.05)
    # Centred keeps world axes: the history runs along 60 degrees.
    step = np.diff(centred.target_history_m[0].numpy(), axis=0)[-1]
    assert np.isclose(np.arctan2(step[1], step[0]), heading, atol=1e-4)
    assert aligned.future_m is not None
    np.testing.assert_allclose(
        aligned.to_world(aligned.future_m.numpy())[0], sample.future_xy_m, atol=1e-4
    )


def test_scene_arrays_give_the_same_batch_as_samples() -> None:
    """The service's form (all agents of a frame) and the Sample form agree."""
    path = straight_path()
    rng = np.random.default_rng(4)
    agents = [path.point(s0 + np.arange(40) * rng.uniform(0.5, 1.2)) for s0 in (0, 12, 25, 70)]
    history = np.stack([a[:HISTORY_FRAMES] for a in agents])
    valid = np.ones(history.shape[:2], dtype=bool)
    valid[2, :3] = False  # a late arrival
    history[2, :3] = np.nan  # a track store may hold anything at invalid steps
    scene_batch, targets = batch_from_scene(history, valid, [path, path, None, path])
    np.testing.assert_array_equal(targets, [0, 1, 3])
    samples = []
    for i in targets:
        others = [j for j in range(4) if j != i]
        s = make_sample(agents[i], path, [agents[j] for j in others])
        nb_valid = s.neighbour_history_valid.copy()
        nb_valid[others.index(2), :3] = False
        nb_xy = np.where(nb_valid[..., None], s.neighbour_history_xy_m, 0.0)
        samples.append(
            type(s)(
                **{
                    **s.__dict__,
                    "neighbour_history_valid": nb_valid,
                    "neighbour_history_xy_m": nb_xy,
                }
            )
        )
    sample_batch = batch_from_samples(samples, with_labels=False)
    for name in ("target_history_m", "neighbour_history_m", "neighbour_valid", "path_ahead_m"):
        np.testing.assert_allclose(
            getattr(scene_batch, name).numpy(), getattr(sample_batch, name).numpy(), atol=1e-4
        )
    # In the centred frame each agent of the scene is one motion row.
    assert scene_batch.motion_m.shape[0] == 4
    model = _model()
    a, b = model.predict(scene_batch), model.predict(sample_batch)
    np.testing.assert_allclose(a.mean_xy_m, b.mean_xy_m, atol=1e-4)
    np.testing.assert_allclose(a.std_xy_m, b.std_xy_m, atol=1e-4)
    # Selecting targets out of a scene batch keeps the rows they share.
    sub = scene_batch.select([2, 0])
    assert sub.motion_m.shape[0] <= 4
    np.testing.assert_allclose(model.predict(sub).mean_xy_m, a.mean_xy_m[[2, 0]], atol=1e-5)


def test_scene_hints_reproduce_the_projected_arc_length() -> None:
    path = straight_path()
    history = np.stack([path.point(s0 + np.arange(HISTORY_FRAMES)) for s0 in (3.0, 40.0)])
    valid = np.ones((2, HISTORY_FRAMES), dtype=bool)
    full, _ = batch_from_scene(history, valid, [path, path])
    hinted, _ = batch_from_scene(
        history, valid, [path, path], path_s_hint_m=full.path_s_m + [0.7, -0.4]
    )
    np.testing.assert_allclose(hinted.path_s_m, full.path_s_m, atol=1e-9)
    np.testing.assert_allclose(full.path_s_m, [12.0, 49.0], atol=1e-9)


def test_known_arc_lengths_are_taken_as_given_and_the_rest_projected() -> None:
    path = straight_path()
    history = np.stack([path.point(s0 + np.arange(HISTORY_FRAMES)) for s0 in (3.0, 40.0)])
    valid = np.ones((2, HISTORY_FRAMES), dtype=bool)
    full, _ = batch_from_scene(history, valid, [path, path])
    known, _ = batch_from_scene(history, valid, [path, path], path_s_m=np.array([20.0, np.nan]))
    np.testing.assert_allclose(known.path_s_m, [20.0, full.path_s_m[1]], atol=1e-9)
    # the path ahead starts at the given arc length: 8 m further along the x axis
    shift = known.path_ahead_m[0, 0] - full.path_ahead_m[0, 0]
    np.testing.assert_allclose(shift.numpy(), [8.0, 0.0], atol=1e-5)
    np.testing.assert_array_equal(known.path_ahead_m[1].numpy(), full.path_ahead_m[1].numpy())


def test_path_s_now_is_the_trajectory_projection_vectorised(monkeypatch) -> None:
    samples = make_samples(30, seed=7)  # a few targets per path object
    # A hairpin whose legs lie 4 m apart; a target on the way back drifting 2.4 m
    # towards the outbound leg (nearer to it), and one parked.
    th = np.linspace(-np.pi / 2, np.pi / 2, 30)
    hairpin = ReferencePath.from_polyline(
        "hairpin",
        np.concatenate(
            [
                np.stack([np.linspace(0.0, 40.0, 41), np.full(41, -2.0)], 1),
                np.stack([40.0 + 2.0 * np.cos(th[1:-1]), 2.0 * np.sin(th[1:-1])], 1),
                np.stack([np.linspace(40.0, 0.0, 41), np.full(41, 2.0)], 1),
            ]
        ),
        15.0,
    )
    back = hairpin.point(hairpin.end_s_m - 20.0 + 0.9 * np.arange(HISTORY_FRAMES), 2.4)
    parked = np.repeat(hairpin.point(np.array([10.0])), HISTORY_FRAMES, axis=0)
    paths = [s.reference_path for s in samples] + [hairpin, hairpin]
    xy = np.concatenate([np.stack([s.history_xy_m for s in samples]), [back, parked]])
    expected = np.array([p.project_trajectory(h)[0][-1] for p, h in zip(paths, xy)])
    assert expected[-2] > 45.0  # on the return leg, not the nearer outbound one
    np.testing.assert_array_equal(path_s_now_m(paths, xy), expected)
    monkeypatch.setattr(predictors.lstm.batch, "PROJECTION_CHUNK", 3)
    np.testing.assert_array_equal(path_s_now_m(paths, xy), expected)
    one = [p.project_trajectory(h[-1:])[0][-1] for p, h in zip(paths, xy)]
    np.testing.assert_array_equal(path_s_now_m(paths, xy[:, -1:]), one)
    # Given a hint, only the last point is projected, within HINT_WINDOW_M of it.
    hints = [None if i % 3 else float(e) + 2.0 for i, e in enumerate(expected)]
    want = [
        e if h is None else p.project(x[-1], h, HINT_WINDOW_M)[0]
        for p, x, e, h in zip(paths, xy, expected, hints)
    ]
    np.testing.assert_array_equal(path_s_now_m(paths, xy, hints), want)


# ---- the model --------------------------------------------------------------------


@pytest.mark.parametrize("correlated", [False, True], ids=["paper_4xL", "with_rho"])
def test_output_shapes_and_std_floor(samples: list, correlated: bool) -> None:
    config = LstmConfig(hidden_size=16, correlated=correlated, min_std_m=0.2)
    model = _model(config)
    batch = batch_from_samples(samples[:7])
    out = model(batch)
    assert out.mean_m.shape == out.std_m.shape == (1, 7, FUTURE_FRAMES, 2)
    assert torch.all(out.std_m >= 0.2)
    assert (out.rho is None) == (not correlated)
    if out.rho is not None:
        assert out.rho.shape == (1, 7, FUTURE_FRAMES) and torch.all(out.rho.abs() < 1)
    pred = model.predict(batch)
    assert pred.mean_xy_m.shape == pred.std_xy_m.shape == (7, FUTURE_FRAMES, 2)
    assert (pred.rho is None) == (not correlated)
    assert out.nll(batch.future_m).shape == (1, 7)


@pytest.mark.parametrize("frame", list(Frame), ids=[f.value for f in Frame])
def test_batched_prediction_equals_per_sample(samples: list, frame: Frame) -> None:
    config = LstmConfig(inputs=BatchConfig(frame=frame), hidden_size=16)
    model = _model(config)
    chosen = samples[:25]
    batched = model.predict_samples(chosen)
    single = [model.predict_samples([s]) for s in chosen]
    np.testing.assert_allclose(
        batched.mean_xy_m, np.concatenate([p.mean_xy_m for p in single]), atol=2e-4
    )
    np.testing.assert_allclose(
        batched.std_xy_m, np.concatenate([p.std_xy_m for p in single]), atol=2e-4
    )
    # A sub-batch selected from a bigger batch predicts the same as building it alone.
    full = batch_from_samples(chosen, config.inputs)
    part = model.predict(full.select([3, 17, 4]))
    alone = model.predict(batch_from_samples([chosen[i] for i in (3, 17, 4)], config.inputs))
    np.testing.assert_allclose(part.mean_xy_m, alone.mean_xy_m, atol=2e-4)


def test_eval_is_deterministic(samples: list) -> None:
    batch = batch_from_samples(samples[:30])
    a, b = _model(seed=5), _model(seed=5)
    first = a.predict(batch)
    assert first == a.predict(batch)
    assert first == b.predict(batch)
    assert not np.array_equal(first.mean_xy_m, _model(seed=6).predict(batch).mean_xy_m)


def test_model_rejects_a_batch_built_for_another_frame(samples: list) -> None:
    batch = batch_from_samples(samples[:3], BatchConfig(frame=Frame.PATH_ALIGNED))
    with pytest.raises(ValueError, match="path_aligned"):
        _model()(batch)


def test_stacked_lstm_matches_torch_lstm() -> None:
    torch.manual_seed(0)
    ref = torch.nn.LSTM(5, 7, batch_first=True)
    ours = StackedLstm(1, 5, 7)
    with torch.no_grad():
        ours.weight_ih.copy_(ref.weight_ih_l0.T[None])
        ours.weight_hh.copy_(ref.weight_hh_l0.T[None])
        ours.bias.copy_((ref.bias_ih_l0 + ref.bias_hh_l0)[None, None])
    x = torch.randn(4, 9, 5)
    _, (h_ref, _) = ref(x)
    h = ours(x[None], torch.ones(4, 9, dtype=torch.bool))
    torch.testing.assert_close(h[0], h_ref[0])
    # Invalid leading steps leave the state untouched: same as starting later.
    valid = torch.ones(4, 9, dtype=torch.bool)
    valid[:, :3] = False
    late = ours(torch.where(valid[..., None], x, 123.0)[None], valid)
    torch.testing.assert_close(late, ours(x[None, :, 3:], torch.ones(4, 6, dtype=torch.bool)))


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="hidden_size"):
        LstmConfig(hidden_size=0)
    with pytest.raises(ValueError, match="min_std_m"):
        LstmConfig(min_std_m=0.0)
    with pytest.raises(ValueError, match="frame"):
        BatchConfig(frame="sideways")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="patience_epochs"):
        TrainConfig(patience_epochs=0)
    assert LstmConfig().inputs.frame is Frame.CENTRED  # the paper's frame by default
    assert not LstmConfig().correlated


# ---- training -----------------------------------------------------------------------


def test_nll_decreases_and_the_model_learns(samples: list, val_samples: list) -> None:
    cfg = TrainConfig(max_epochs=6, patience_epochs=6, batch_size=16, learning_rate=1e-2)
    model, metrics = train_lstm(
        samples, val_samples, SMALL, seed=0, train_config=cfg, progress=False
    )
    train_nll = [e.train_nll for e in metrics.epochs]
    val_ade = [e.val_ade_m for e in metrics.epochs]
    assert train_nll[-1] < 0.75 * train_nll[0]
    assert all(b < a for a, b in zip(train_nll, train_nll[1:]))
    assert min(val_ade) < 0.6 * val_ade[0]
    assert metrics.best_val_ade_m == min(val_ade)
    # The returned model holds the best epoch's weights.
    val = evaluate(model, batch_from_samples(val_samples, SMALL.inputs))
    assert val.ade_m == pytest.approx(metrics.best_val_ade_m, rel=1e-5)
    pred = model.predict_samples(val_samples)
    truth = np.stack([s.future_xy_m for s in val_samples])
    assert ade_m(pred, truth).mean() == pytest.approx(metrics.best_val_ade_m, rel=1e-4)


def test_training_is_deterministic_for_a_seed(samples: list, val_samples: list) -> None:
    torch.manual_seed(123)
    before = torch.rand(1)
    threads = torch.get_num_threads()
    runs = [
        train_lstm(samples, val_samples, SMALL, seed=s, train_config=FAST_TRAIN, progress=False)
        for s in (7, 7, 8)
    ]
    (m1, r1), (m2, r2), (m3, _) = runs
    for key, value in m1.state_dict().items():
        assert torch.equal(value, m2.state_dict()[key]), key
    assert [e.train_nll for e in r1.epochs] == [e.train_nll for e in r2.epochs]
    assert not torch.equal(m1.state_dict()["head_out.weight"], m3.state_dict()["head_out.weight"])
    torch.manual_seed(123)
    assert torch.equal(torch.rand(1), before)  # global RNG left as it was
    assert torch.get_num_threads() == threads  # and torch's thread count
    assert r1.data_fingerprint and r1.train_samples == len(samples)


def test_early_stopping_keeps_the_best_epoch(samples: list, val_samples: list) -> None:
    # A learning rate far too high makes validation get worse after the first epochs.
    cfg = TrainConfig(max_epochs=12, patience_epochs=2, batch_size=16, learning_rate=0.3)
    model, metrics = train_lstm(
        samples, val_samples, SMALL, seed=1, train_config=cfg, progress=False
    )
    assert metrics.stopped_early
    assert len(metrics.epochs) == metrics.best_epoch + 1 + cfg.patience_epochs
    val = evaluate(model, batch_from_samples(val_samples, SMALL.inputs))
    assert val.ade_m == pytest.approx(metrics.best_val_ade_m, rel=1e-5)
    assert metrics.epochs[-1].val_ade_m > metrics.best_val_ade_m


def test_progress_is_written_to_the_stream(samples: list, val_samples: list) -> None:
    import io

    from service.console import Console

    stream = io.StringIO()  # not a terminal: one line per epoch, no bar
    train_lstm(
        samples[:40],
        val_samples,
        SMALL,
        seed=0,
        train_config=TrainConfig(max_epochs=2, patience_epochs=2),
        progress=Console(stream).training(),
    )
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2 and all("val nll" in line and "ade" in line for line in lines)
    assert lines[0].startswith("lstm epoch 1/2 ") and lines[1].startswith("lstm epoch 2/2 ")


def test_a_step_budget_sets_the_epochs(samples: list, val_samples: list) -> None:
    import io

    from service.console import Console

    batches = math.ceil(len(samples) / 16)
    budget = TrainConfig(max_epochs=10, patience_epochs=10, batch_size=16, max_steps=batches + 1)
    assert budget.epochs(len(samples)) == 2  # the fewest epochs that reach the budget
    assert replace(budget, max_steps=None).epochs(len(samples)) == 10
    assert replace(budget, max_steps=100 * batches).epochs(len(samples)) == 10  # max_epochs caps
    stream = io.StringIO()
    _, metrics = train_lstm(
        samples,
        val_samples,
        SMALL,
        seed=0,
        train_config=budget,
        progress=Console(stream).training(),
    )
    assert len(metrics.epochs) == 2 and not metrics.stopped_early
    assert stream.getvalue().splitlines()[-1].startswith("lstm epoch 2/2 ")
    with pytest.raises(ValueError, match="max_steps"):
        TrainConfig(max_steps=0)


# ---- ensemble ---------------------------------------------------------------------------


def test_ensemble_members_differ_and_run_in_one_pass(samples: list, val_samples: list) -> None:
    ensemble, metrics = train_ensemble(
        samples, val_samples, SMALL, seed=0, members=3, train_config=FAST_TRAIN, progress=False
    )
    assert ensemble.members == 3 and len(metrics) == 3
    assert len({m.seed for m in metrics}) == 3
    batch = batch_from_samples(val_samples, SMALL.inputs, with_labels=False)
    members = ensemble.predict_members(batch)
    assert members.mean_xy_m.shape == (3, len(val_samples), FUTURE_FRAMES, 2)
    assert members.final_xy_m.shape == (3, len(val_samples), 2)
    for i in range(3):
        for j in range(i):
            assert np.abs(members.mean_xy_m[i] - members.mean_xy_m[j]).max() > 1e-3
    final = members.final_xy_m
    want = np.maximum(final[..., 0].var(axis=0), final[..., 1].var(axis=0))
    np.testing.assert_allclose(members.disagreement_m2, want)
    assert np.all(members.disagreement_m2 > 0)
    # Each member of the one-pass ensemble computes what it computes alone.
    for j, single in enumerate(unstack_members(ensemble)):
        alone = single.predict(batch)
        np.testing.assert_allclose(alone.mean_xy_m, members.mean_xy_m[j], atol=1e-4)
        np.testing.assert_allclose(alone.std_xy_m, members.std_xy_m[j], atol=1e-4)
    by_samples = ensemble.predict_members_samples(val_samples)
    np.testing.assert_array_equal(by_samples.mean_xy_m, members.mean_xy_m)
    restacked = stack_members(unstack_members(ensemble))
    assert restacked.predict_members(batch).mean_xy_m == pytest.approx(members.mean_xy_m)
    mixture = ensemble.predict(batch)
    np.testing.assert_allclose(mixture.mean_xy_m, members.mean_xy_m.mean(axis=0))
    assert np.all(mixture.std_xy_m >= members.std_xy_m.min(axis=0) - 1e-9)


def test_stack_refuses_members_with_different_normalisation() -> None:
    a = SocialLstm(SMALL, Normalisation(10.0, 1.0))
    b = SocialLstm(SMALL, Normalisation(11.0, 1.0))
    with pytest.raises(ValueError, match="member 1"):
        stack_members([a, b])


# ---- benchmark --------------------------------------------------------------------------


def test_bench_lstm_reports_batched_and_single_times() -> None:
    report = bench_lstm(agents=12, repeats=3)
    assert report["agents"] == 12 and report["threads"] == 1
    for key in ("batched_predict_ms_p50", "single_calls_total_ms_p50", "ensemble_batched_ms_p50"):
        assert report[key] > 0
    assert torch.get_num_threads() >= 1
