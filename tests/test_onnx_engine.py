"""The ONNX Runtime engine of the social LSTM (predictors.lstm.onnx_engine) against
eager torch, on batches built as the service builds them, and its wiring into
the service's model loading and the command line."""

from __future__ import annotations

import copy
import io
import pickle
import warnings
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from predictors.lstm.batch import AgentBatch, BatchConfig, Frame, batch_from_scene
from predictors.lstm.ensemble import stack_members
from predictors.lstm.model_io import load_model, save_model
from predictors.lstm.onnx_engine import (
    INPUTS,
    OnnxLstm,
    TensorForward,
    batch_tensors,
    export_onnx,
    session,
)
from predictors.lstm.social_lstm import LstmConfig, Normalisation, SocialLstm
from predictors.lstm.stacked import StackedLstm
from predictors.prediction import EnsemblePrediction, Prediction
from service.bench.lstm import ENGINES, SceneFrame, scene_frames
from service.models import LstmEngine, ServiceModels, lstm_engine

TOLERANCE_M = 1e-5
BATCHES = 1000
NORM = Normalisation(position_scale_m=12.0, step_scale_m=0.8)


def _model(members: int = 1, config: LstmConfig | None = None, seed: int = 0) -> SocialLstm:
    torch.manual_seed(seed)
    return SocialLstm(config or LstmConfig(), NORM, members).eval()


@pytest.fixture(autouse=True)
def one_torch_thread() -> Iterator[None]:
    """One torch thread, as the service runs it (two contend on two cores)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def frames() -> list[SceneFrame]:
    """40 frames of the latency scene with 16 agents (agents enter mid-history)."""
    return scene_frames(16, 40, seed=3)


def _random_batches(
    frames: list[SceneFrame], count: int, inputs: BatchConfig, seed: int
) -> list[AgentBatch]:
    """`count` batches of random sub-scenes of the frames: a random subset of
    the agents (from one agent alone to all of them), sometimes with the older
    history of some neighbours missing or a small neighbour radius (targets with
    no neighbour), built by batch_from_scene as the service builds them."""
    rng = np.random.default_rng(seed)
    out: list[AgentBatch] = []
    while len(out) < count:
        f = frames[rng.integers(len(frames))]
        a = len(f.paths)
        size = 1 if rng.random() < 0.1 else int(rng.integers(1, a + 1))
        keep = np.sort(rng.choice(a, size, replace=False))
        valid = f.history_valid[keep].copy()
        targets = [i for i, k in enumerate(keep) if valid[i].all() and f.paths[k] is not None]
        if not targets:
            continue
        if rng.random() < 0.3:  # neighbours that entered late
            late = rng.random(len(keep)) < 0.3
            late[targets[0]] = False
            valid[late, : int(rng.integers(1, valid.shape[1]))] = False
            targets = [i for i in targets if valid[i].all()]
        config = inputs
        if rng.random() < 0.2:
            config = replace(inputs, neighbour_radius_m=float(rng.uniform(0.5, 10.0)))
        batch, _ = batch_from_scene(
            f.history_xy_m[keep],
            valid,
            [f.paths[k] for k in keep],
            config,
            np.array(targets),
            f.hints_m[keep],
            f.bank,
        )
        out.append(batch)
    return out


def _max_diff(a: Prediction, b: Prediction) -> float:
    return max(
        float(np.abs(a.mean_xy_m - b.mean_xy_m).max()),
        float(np.abs(a.std_xy_m - b.std_xy_m).max()),
    )


def _max_member_diff(a: EnsemblePrediction, b: EnsemblePrediction) -> float:
    diffs = [np.abs(a.mean_xy_m - b.mean_xy_m).max(), np.abs(a.std_xy_m - b.std_xy_m).max()]
    if a.rho is not None and b.rho is not None:
        diffs.append(np.abs(a.rho - b.rho).max())
    return float(max(diffs))


def test_onnx_equals_torch_on_1000_service_batches(frames: list[SceneFrame]) -> None:
    batches = _random_batches(frames, BATCHES, BatchConfig(), seed=0)
    sizes = [len(b) for b in batches]
    lonely = [int((~b.neighbour_mask.any(dim=1)).sum()) for b in batches]
    late = [int((~b.motion_valid).any(dim=1).sum()) for b in batches]
    assert min(sizes) == 1 and max(sizes) >= 12
    assert sum(n > 0 for n in lonely) > 100 and sum(n > 0 for n in late) > 100
    worst = {}
    for members in (1, 5):
        model = _model(members)
        engine = OnnxLstm(model)
        worst[members] = 0.0
        for batch in batches:
            want, got = model.predict(batch), engine.predict(batch)
            assert got.mean_xy_m.shape == want.mean_xy_m.shape
            worst[members] = max(worst[members], _max_diff(got, want))
    assert max(worst.values()) < TOLERANCE_M, worst


def test_onnx_equals_torch_path_aligned_and_correlated(frames: list[SceneFrame]) -> None:
    config = LstmConfig(inputs=BatchConfig(frame=Frame.PATH_ALIGNED), correlated=True)
    model = _model(2, config, seed=4)
    engine = OnnxLstm(model)
    for batch in _random_batches(frames, 100, config.inputs, seed=1):
        want, got = model.predict_members(batch), engine.predict_members(batch)
        assert got.rho is not None and want.rho is not None
        assert _max_member_diff(got, want) < TOLERANCE_M
        assert _max_diff(engine.predict(batch), model.predict(batch)) < TOLERANCE_M


def test_stacked_five_members_match_each_member(frames: list[SceneFrame]) -> None:
    members = [_model(1, seed=10 + j) for j in range(5)]
    stacked = stack_members(members)
    engine = OnnxLstm(stacked)
    assert engine.members == 5
    for batch in _random_batches(frames, 50, BatchConfig(), seed=2):
        got = engine.predict_members(batch)
        assert _max_member_diff(got, stacked.predict_members(batch)) < TOLERANCE_M
        for j, member in enumerate(members):
            assert _max_diff(got.member(j), member.predict(batch)) < TOLERANCE_M
        assert _max_diff(engine.predict(batch), stacked.predict(batch)) < TOLERANCE_M


def test_static_forward_is_torch_forward_bit_for_bit(frames: list[SceneFrame]) -> None:
    model = _model(3)
    forward = TensorForward(model)
    for batch in _random_batches(frames, 30, BatchConfig(), seed=3):
        with torch.inference_mode():
            want = model(batch)
            mean, std = forward(*batch_tensors(batch))
        assert torch.equal(mean, want.mean_m) and torch.equal(std, want.std_m)


class _Encoder(torch.nn.Module):
    def __init__(self, lstm: StackedLstm) -> None:
        super().__init__()
        self.lstm = lstm

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        return self.lstm(x, valid, static=True)


def test_encoder_exports_as_one_onnx_lstm_per_member_with_its_masking() -> None:
    """The static encoder is one ONNX LSTM operator per member, and it keeps the
    eager encoder's masking: steps missing at the start, holes in the middle,
    rows with no valid step (zeros), a row with every step."""
    torch.manual_seed(1)
    encoder = _Encoder(StackedLstm(3, 6, 8)).eval()
    x = torch.randn(3, 5, 9, 6)
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter's
        torch.onnx.export(
            encoder,
            (x, torch.rand(5, 9) > 0.5),
            buffer,
            dynamo=False,
            input_names=["x", "valid"],
            output_names=["h"],
            dynamic_axes={"x": {1: "rows"}, "valid": {0: "rows"}, "h": {1: "rows"}},
            opset_version=18,
        )
    graph = onnx.load_from_string(buffer.getvalue()).graph
    ops = [node.op_type for node in graph.node]
    assert ops.count("LSTM") == 3 and "Sigmoid" not in ops and "Tanh" not in ops
    runtime = session(buffer.getvalue())
    rng = np.random.default_rng(2)
    for rows in (1, 4, 17):
        valid = rng.random((rows, 9)) < rng.uniform(0.1, 0.9)
        valid[0] = True
        if rows > 1:
            valid[1] = False
        xs = torch.randn(3, rows, 9, 6)
        with torch.no_grad():  # eager, masked step by step
            want = encoder.lstm(xs, torch.from_numpy(valid))
        (got,) = runtime.run(None, {"x": xs.numpy(), "valid": valid})
        assert np.abs(got - want.numpy()).max() < 1e-6
        if rows > 1:
            assert not want[:, 1].any() and not got[:, 1].any()


def test_engine_is_a_frozen_inference_copy(frames: list[SceneFrame]) -> None:
    model = _model(1)
    engine = OnnxLstm(model)
    assert isinstance(engine, SocialLstm)
    assert engine.config == model.config and engine.normalisation == model.normalisation
    assert engine.members == 1 and engine.name == model.name and not engine.training
    assert [i.name for i in engine._session.get_inputs()] == list(INPUTS)
    with pytest.raises(RuntimeError, match="inference only"):
        engine.train()
    batch = frames[0].batch()
    before = engine.predict(batch).mean_xy_m
    with torch.no_grad():  # changing the source afterwards changes nothing
        for p in model.parameters():
            p.add_(1.0)
    assert np.array_equal(engine.predict(batch).mean_xy_m, before)
    assert not any(p.requires_grad for p in engine.parameters())


def test_engine_pickles_and_copies(frames: list[SceneFrame]) -> None:
    engine = OnnxLstm(_model(2))
    batch = frames[2].batch()
    want = engine.predict_members(batch).mean_xy_m
    for other in (pickle.loads(pickle.dumps(engine)), copy.deepcopy(engine)):
        assert isinstance(other, OnnxLstm) and other._session is not engine._session
        assert np.array_equal(other.predict_members(batch).mean_xy_m, want)


def test_engine_checks_the_batch(frames: list[SceneFrame]) -> None:
    engine = OnnxLstm(_model(1, LstmConfig(inputs=BatchConfig(frame=Frame.PATH_ALIGNED))))
    with pytest.raises(ValueError, match="model expects path_aligned"):
        engine.predict(frames[0].batch())


def test_export_of_a_weights_only_file_needs_no_other_file(
    tmp_path: Path, frames: list[SceneFrame]
) -> None:
    model = _model(5)
    save_model(tmp_path / "lstm.pt", model)
    loaded, _ = load_model(tmp_path / "lstm.pt")
    onnx_model = export_onnx(loaded)
    onnx.checker.check_model(onnx.load_from_string(onnx_model))
    engine = OnnxLstm(loaded, onnx_model=onnx_model)
    batch = frames[5].batch()
    assert _max_diff(engine.predict(batch), model.predict(batch)) < TOLERANCE_M
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lstm.pt"]


def test_service_engine_choice(frames: list[SceneFrame]) -> None:
    from predictors.planning.planner import PlanningPredictor

    model = _model(1)
    onnx = lstm_engine(model)  # the service's default
    assert isinstance(onnx, OnnxLstm) and lstm_engine(onnx, "onnx") is onnx
    assert lstm_engine(model, LstmEngine.TORCH) is model
    plain = lstm_engine(onnx, "torch")
    assert type(plain) is SocialLstm
    batch = frames[1].batch()
    assert np.array_equal(plain.predict(batch).mean_xy_m, model.predict(batch).mean_xy_m)
    models = ServiceModels(model, PlanningPredictor(None), {}, {})
    assert isinstance(models.with_lstm_engine().lstm, OnnxLstm)
    assert models.with_lstm_engine("torch") is models
    with pytest.raises(ValueError):
        lstm_engine(model, "tensorrt")


def test_command_line_engine_names_match() -> None:
    from service.commands.bench import LSTM_ENGINES
    from service.commands.serve import LSTM_ENGINES as SERVE_ENGINES

    assert LSTM_ENGINES == ENGINES
    assert set(SERVE_ENGINES) == {e.value for e in LstmEngine}


def test_serve_help_offers_the_engine(capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli import main

    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    assert "--lstm-engine {onnx,torch}" in capsys.readouterr().out
