"""Offline work on worker processes: the planner pool gives the inline plans,
in order, the same ones on every call, and plans inline again when a worker
dies; ensemble members trained
side by side are those trained in turn, bit for bit."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from motion_samples import make_samples

import predictors.lstm.ensemble as ensemble_module
from predictors.lstm.batch import batch_from_samples
from predictors.lstm.ensemble import (
    ENSEMBLE_MEMBERS,
    MemberRuns,
    member_seeds,
    train_members,
    unstack_members,
)
from predictors.lstm.social_lstm import LstmConfig, Normalisation
from predictors.lstm.training import TrainConfig, train_lstm
from predictors.planning.config import PlannerConfig, default_weights
from predictors.planning.planner import PlanningPredictor
from predictors.planning.pool import PlannerPool
from replay.splits import ExperimentData
from service.console import Console
from service.offline.experiment_detectors import start_ensemble
from service.offline.training import QUICK


def _planner() -> PlanningPredictor:
    config = PlannerConfig()
    weights = default_weights(config)
    return PlanningPredictor(config, weights)


def test_the_pool_gives_the_inline_plans_in_order_and_survives_a_dead_worker(capsys) -> None:
    samples = make_samples(12, seed=5)  # a few dozen targets, several chunks per worker
    inline = _planner().predict_samples(samples)
    with PlannerPool(_planner(), workers=2, min_samples=8) as pool:
        pooled = pool.predict_samples(samples)
        again = pool.predict_samples(samples)  # the workers' earlier solves change nothing
        # order: a reversed call gives the reversed rows
        reversed_rows = pool.predict_samples(samples[::-1])
        assert pool._executor is not None
        workers = list(pool._executor._processes)  # type: ignore[attr-defined]
        assert len(workers) == 2
        small = pool.predict_samples(samples[:3])  # under min_samples: inline
        for pid in workers:
            os.kill(pid, signal.SIGKILL)
        after = pool.predict_samples(samples)
        assert pool.workers == 1 and pool._executor is None
    assert "a worker died" in capsys.readouterr().err
    np.testing.assert_array_equal(again.mean_xy_m, pooled.mean_xy_m)
    np.testing.assert_allclose(pooled.mean_xy_m, inline.mean_xy_m, atol=1e-3)
    np.testing.assert_allclose(pooled.std_xy_m, inline.std_xy_m, atol=1e-3)
    np.testing.assert_allclose(reversed_rows.mean_xy_m[::-1], inline.mean_xy_m, atol=1e-3)
    np.testing.assert_allclose(small.mean_xy_m, inline.mean_xy_m[:3], atol=1e-3)
    # inline again, after the `small` call's solves: every solve is set up anew
    np.testing.assert_array_equal(after.mean_xy_m, inline.mean_xy_m)
    assert pooled.predictor == inline.predictor


def test_members_trained_side_by_side_equal_those_trained_in_turn() -> None:
    config = LstmConfig(
        embedding_size=8, hidden_size=16, pooling_size=16, path_size=16, head_size=16
    )
    train = batch_from_samples(make_samples(6, seed=1), config.inputs)
    val = batch_from_samples(make_samples(2, seed=2), config.inputs)
    schedule = TrainConfig(max_epochs=2, patience_epochs=2, batch_size=16)
    norm = Normalisation.fit(train)
    runs = MemberRuns(train, val, config, (3, 4), ("m 1/2", "m 2/2"), schedule, norm, "fp")
    in_turn = train_members(runs, workers=1)
    side_by_side = train_members(runs, workers=2)
    for (a, ma), (b, mb) in zip(in_turn, side_by_side, strict=True):
        for key, value in a.state_dict().items():
            assert torch.equal(value, b.state_dict()[key]), key
        assert [e.train_nll for e in ma.epochs] == [e.train_nll for e in mb.epochs]
    first, second = (m.state_dict()["head_out.weight"] for m, _ in in_turn)
    assert not torch.equal(first, second)  # the seeds made two members


def _tiny_ensemble_run(tmp_path: Path, member_epochs: int = 1):
    """A small split and a recipe whose LSTM and members train in a second."""
    schedule = TrainConfig(max_epochs=1, patience_epochs=1, batch_size=32)
    members = replace(schedule, max_epochs=member_epochs, patience_epochs=member_epochs)
    recipe = replace(QUICK, schedule=schedule, ensemble_schedule=members)
    data = ExperimentData(1, "tiny", make_samples(6, seed=1), make_samples(2, seed=2), [])
    return data, recipe, tmp_path / "ensemble.pt"


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key


def test_ensemble_members_train_beside_the_lstm_and_are_stacked_behind_it(tmp_path) -> None:
    """start_ensemble's members are under way (a worker process is up) before
    the e2e LSTM is trained; each is the member trained in turn, bit for bit;
    the saved ensemble is reused."""
    data, recipe, path = _tiny_ensemble_run(tmp_path)
    before = set(multiprocessing.active_children())
    with ExitStack() as stack:
        finish = start_ensemble(path, data, recipe, Console.of(None), stack)
        assert set(multiprocessing.active_children()) - before, "no member under way"
        lstm, _ = train_lstm(data.train, data.val, seed=recipe.seed, train_config=recipe.schedule)
        ensemble = finish(lstm)
    assert ensemble.members == ENSEMBLE_MEMBERS
    members = unstack_members(ensemble)
    _same_weights(members[0], lstm)
    seeds = member_seeds(recipe.seed, ENSEMBLE_MEMBERS)[1:]
    train = batch_from_samples(data.train, lstm.config.inputs)
    val = batch_from_samples(data.val, lstm.config.inputs)
    labels = [str(s) for s in seeds]
    runs = MemberRuns(
        train, val, lstm.config, seeds, labels, recipe.ensemble_schedule, lstm.normalisation, "fp"
    )
    in_turn = train_members(runs, workers=1)
    for member, (alone, _) in zip(members[1:], in_turn, strict=True):
        _same_weights(member, alone)
    with ExitStack() as stack:  # the saved ensemble: nothing to train
        again = start_ensemble(path, data, recipe, Console.of(None), stack)
        assert not set(multiprocessing.active_children()) - before
        _same_weights(again(lstm), ensemble)


def _ends_within(process: multiprocessing.process.BaseProcess, timeout_s: float) -> bool:
    """Whether `process` has an exit code within `timeout_s`. Polled, not
    join() then is_alive(): the pool's manager thread joins the same process,
    and when its waitpid reaps the child first, ours fails (ECHILD) and
    is_alive() says True until that thread records the exit code."""
    deadline = time.monotonic() + timeout_s
    while process.exitcode is None:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_a_run_that_fails_before_its_ensemble_stops_the_members(tmp_path, monkeypatch) -> None:
    data, recipe, path = _tiny_ensemble_run(tmp_path, member_epochs=10_000)
    # the run's own pool's processes (not every new child: a pool another test
    # left behind may spawn one meanwhile)
    pools = []
    original = ensemble_module.member_pool

    def recorded_pool(workers: int):
        pools.append(original(workers))
        return pools[-1]

    monkeypatch.setattr(ensemble_module, "member_pool", recorded_pool)
    with pytest.raises(RuntimeError, match="the e2e LSTM failed"), ExitStack() as stack:
        start_ensemble(path, data, recipe, Console.of(None), stack)
        (pool,) = pools
        workers = set(pool._processes.values())
        assert workers
        raise RuntimeError("the e2e LSTM failed")
    for process in workers:
        assert _ends_within(process, 30.0), "a member kept training after its run failed"
    assert not path.exists()
