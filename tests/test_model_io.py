"""Model files: weights-only round trips, atomic writes, clear mismatch errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from motion_samples import make_samples

from predictors.lstm.batch import BatchConfig, Frame, batch_from_samples
from predictors.lstm.model_io import (
    FILE_FORMAT,
    FORMAT_VERSION,
    ModelFileError,
    load_model,
    read_metadata,
    read_weights_file,
    save_model,
    save_trained,
    write_weights_file,
)
from predictors.lstm.social_lstm import LstmConfig, Normalisation, SocialLstm
from predictors.lstm.training import TrainConfig, train_lstm

CONFIG = LstmConfig(embedding_size=8, hidden_size=16, pooling_size=16, path_size=16, head_size=32)
NORM = Normalisation(position_scale_m=11.5, step_scale_m=0.7)


def _model(config: LstmConfig = CONFIG, members: int = 1, seed: int = 0) -> SocialLstm:
    torch.manual_seed(seed)
    return SocialLstm(config, NORM, members).eval()


@pytest.fixture(scope="module")
def batch():
    return batch_from_samples(make_samples(8, seed=5), CONFIG.inputs, with_labels=False)


@pytest.mark.parametrize("members", [1, 3], ids=["single", "ensemble"])
def test_round_trip_keeps_weights_predictions_and_metadata(
    tmp_path: Path, batch, members: int
) -> None:
    model = _model(members=members)
    path = tmp_path / "models" / "lstm.pt"
    validation = [{"best_val_ade_m": 0.5 + j, "epochs": [{"epoch": 0}]} for j in range(members)]
    written = save_model(
        path, model, data_fingerprint="abc123", validation=validation, seeds=range(members)
    )
    loaded, meta = load_model(path, expected_config=CONFIG)
    assert meta == written == read_metadata(path)
    assert meta.config == CONFIG and meta.normalisation == NORM and meta.members == members
    assert meta.data_fingerprint == "abc123" and meta.validation == tuple(validation)
    assert meta.seeds == tuple(range(members)) and meta.code_version.startswith("0.1.0")
    for key, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key]), key
    assert loaded.predict_members(batch).mean_xy_m.tolist() == (
        model.predict_members(batch).mean_xy_m.tolist()
    )
    assert not list(tmp_path.rglob("*.part"))  # no temporary (replay.files) left behind


def test_the_file_is_weights_only_with_json_metadata(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_model(path, _model(LstmConfig(inputs=BatchConfig(frame=Frame.PATH_ALIGNED))))
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == FILE_FORMAT and payload["format_version"] == FORMAT_VERSION
    meta = json.loads(payload["metadata_json"])
    assert meta["config"]["inputs"]["frame"] == "path_aligned"
    assert meta["config"]["hidden_size"] == 64
    assert all(isinstance(v, torch.Tensor) for v in payload["state_dict"].values())


def test_weights_files_of_any_format_round_trip_and_check_format_and_version(
    tmp_path: Path,
) -> None:
    path = tmp_path / "sub" / "w.pt"
    state = {"layer.weight": torch.arange(6.0).view(2, 3)}
    write_weights_file(path, "test/format", {"b": [1, 2], "a": "x"}, state, format_version=3)
    payload = torch.load(path, weights_only=True)
    assert payload["metadata_json"] == json.dumps({"a": "x", "b": [1, 2]}, indent=2, sort_keys=True)
    meta, back = read_weights_file(path, "test/format", format_version=3)
    assert meta == {"a": "x", "b": [1, 2]} and torch.equal(
        back["layer.weight"], state["layer.weight"]
    )
    with pytest.raises(ModelFileError, match="not a test/other file"):
        read_weights_file(path, "test/other", format_version=3)
    with pytest.raises(ModelFileError, match="file format version 3, this code reads 1"):
        read_weights_file(path, "test/format")
    assert not list(tmp_path.rglob("*.part"))


def test_expected_config_mismatch_names_the_field(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_model(path, _model())
    other = LstmConfig(
        embedding_size=8,
        hidden_size=32,
        pooling_size=16,
        path_size=16,
        head_size=32,
        inputs=BatchConfig(path_points=10),
    )
    with pytest.raises(ModelFileError) as err:
        load_model(path, expected_config=other)
    message = str(err.value)
    assert "config.hidden_size: file 16, expected 32" in message
    assert "config.inputs.path_points: file 20, expected 10" in message


def _rewrite(path: Path, edit_meta=None, edit_state=None) -> None:
    payload = torch.load(path, weights_only=True)
    meta = json.loads(payload["metadata_json"])
    if edit_meta:
        edit_meta(meta)
    if edit_state:
        edit_state(payload["state_dict"])
    payload["metadata_json"] = json.dumps(meta)
    torch.save(payload, path)


def _drop_key(meta: dict) -> None:
    del meta["config"]["min_std_m"]


def _add_key(meta: dict) -> None:
    meta["config"]["inputs"]["lane_count"] = 3


def _bad_value(meta: dict) -> None:
    meta["config"]["inputs"]["frame"] = "sideways"


def _bigger_hidden(meta: dict) -> None:
    meta["config"]["hidden_size"] = 64


def _drop_tensor(state: dict) -> None:
    del state["head_out.bias"]


CORRUPTIONS = {
    "missing_config_key": (_drop_key, None, "missing key config.min_std_m"),
    "unknown_config_key": (_add_key, None, "unknown key config.inputs.lane_count"),
    "invalid_value": (_bad_value, None, "sideways"),
    "hidden_size_vs_weights": (
        _bigger_hidden,
        None,
        "tensor encoder.weight_hh has shape (1, 16, 64), the configuration needs (1, 64, 256)",
    ),
    "missing_tensor": (None, _drop_tensor, "missing tensor head_out.bias"),
}


@pytest.mark.parametrize(
    "edit_meta,edit_state,expected", CORRUPTIONS.values(), ids=list(CORRUPTIONS)
)
def test_mismatched_files_fail_with_what_differs(
    tmp_path: Path, edit_meta, edit_state, expected: str
) -> None:
    path = tmp_path / "m.pt"
    save_model(path, _model())
    _rewrite(path, edit_meta, edit_state)
    with pytest.raises(ModelFileError, match="m.pt") as err:
        load_model(path)
    assert expected in str(err.value)


def test_a_failed_write_leaves_the_old_file_intact(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "m.pt"
    save_model(path, _model(seed=1))
    before = path.read_bytes()

    def broken_save(obj, handle) -> None:
        handle.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_model(path, _model(seed=2))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_truncated_and_foreign_files_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_model(path, _model())
    data = path.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated.pt"):
        load_model(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(ModelFileError, match="not a hybrid-predict/social-lstm file"):
        load_model(foreign)
    pickled = tmp_path / "code.pt"
    torch.save({"format": FILE_FORMAT, "thing": np.random.default_rng(0)}, pickled)
    with pytest.raises(ModelFileError, match="weights-only"):  # arbitrary objects never load
        load_model(pickled)


def test_save_trained_records_what_training_reported(tmp_path: Path) -> None:
    train, val = make_samples(20, seed=1), make_samples(5, seed=2)
    model, metrics = train_lstm(
        train, val, CONFIG, seed=4, train_config=TrainConfig(max_epochs=2), progress=False
    )
    path = tmp_path / "trained.pt"
    save_trained(path, model, metrics, extra={"experiment": "I"})
    loaded, meta = load_model(path)
    assert meta.seeds == (4,) and meta.data_fingerprint == metrics.data_fingerprint
    assert meta.validation[0]["best_val_ade_m"] == metrics.best_val_ade_m
    assert meta.validation[0]["train_config"]["max_epochs"] == 2
    assert meta.normalisation == model.normalisation and meta.extra == {"experiment": "I"}
    assert loaded.predict_samples(val) == model.predict_samples(val)
    with pytest.raises(ValueError, match="2 training records"):
        save_trained(path, model, [metrics, metrics])
