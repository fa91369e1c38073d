"""Model files: weights only, plus JSON metadata, written atomically.

One file holds a dict of plain data that torch.load(weights_only=True) reads
without executing code:

    {"format": "hybrid-predict/social-lstm", "format_version": 1,
     "metadata_json": "<JSON text>", "state_dict": {name: tensor}}

The metadata names the architecture (the LstmConfig), the member count, the
normalisation, the training data's fingerprint, the validation metrics, the
seeds and the code version. Writing is atomic (replay.files: a temporary file
in the target's folder, fsync, then rename): a reader sees the old file or the
complete new one, never a partial file. Loading checks the configuration
against the code's LstmConfig (unknown or missing keys), against an expected
config if one is given, and the weights against the architecture (missing /
unexpected tensors, wrong shapes), and raises ModelFileError naming every
difference.

`write_weights_file` / `read_weights_file` are that file layout for any format
name (the detectors' files use them too, detectors.features).
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, is_dataclass
from datetime import datetime, timezone
from enum import Enum
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Final

import torch

from predictors.lstm.batch import BatchConfig
from predictors.lstm.social_lstm import LstmConfig, Normalisation, SocialLstm
from predictors.lstm.training import TrainingMetrics
from replay.files import atomic_binary_file

FILE_FORMAT: Final = "hybrid-predict/social-lstm"
FORMAT_VERSION: Final = 1
MODEL_SUFFIX: Final = ".pt"


class ModelFileError(ValueError):
    """A model file that cannot be used with this code; the message says why."""


@dataclass(frozen=True)
class ModelMetadata:
    """What a model file says about its model (module docstring)."""

    config: LstmConfig
    normalisation: Normalisation
    members: int = 1
    data_fingerprint: str = ""
    validation: tuple[dict[str, Any], ...] = ()
    seeds: tuple[int, ...] = ()
    code_version: str = ""
    created_utc: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The metadata as plain JSON-ready data."""
        return {
            "config": _to_plain(self.config),
            "normalisation": _to_plain(self.normalisation),
            "members": self.members,
            "data_fingerprint": self.data_fingerprint,
            "validation": list(self.validation),
            "seeds": list(self.seeds),
            "code_version": self.code_version,
            "created_utc": self.created_utc,
            "extra": self.extra,
        }

    def to_json(self) -> str:
        return _metadata_json(self.to_dict())

    @classmethod
    def from_json(cls, text: str, source: str = "<metadata>") -> ModelMetadata:
        return cls.from_dict(_parse_metadata(text, source), source)

    @classmethod
    def from_dict(cls, raw: dict[str, Any], source: str = "<metadata>") -> ModelMetadata:
        missing = [k for k in ("config", "normalisation", "members") if k not in raw]
        if missing:
            raise ModelFileError(f"{source}: metadata lacks {', '.join(missing)}")
        config = _from_plain(LstmConfig, raw["config"], source, "config")
        normalisation = _from_plain(Normalisation, raw["normalisation"], source, "normalisation")
        return cls(
            config=config,
            normalisation=normalisation,
            members=int(raw["members"]),
            data_fingerprint=str(raw.get("data_fingerprint", "")),
            validation=tuple(raw.get("validation", ())),
            seeds=tuple(int(s) for s in raw.get("seeds", ())),
            code_version=str(raw.get("code_version", "")),
            created_utc=str(raw.get("created_utc", "")),
            extra=dict(raw.get("extra", {})),
        )


def _to_plain(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, Enum):
        return obj.value
    return obj


_NESTED: Final[dict[tuple[type, str], type]] = {(LstmConfig, "inputs"): BatchConfig}


def _from_plain(cls: type, raw: Any, source: str, where: str) -> Any:
    """Rebuild a config dataclass from JSON, strictly: every field present, no
    unknown field, nested configs likewise; errors name the dotted field."""
    if not isinstance(raw, dict):
        raise ModelFileError(f"{source}: {where} must be a JSON object, got {raw!r}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(raw) - names)
    missing = sorted(names - set(raw))
    problems = [f"unknown key {where}.{k} (this code has no such setting)" for k in unknown]
    problems += [f"missing key {where}.{k}" for k in missing]
    if problems:
        raise ModelFileError(
            f"{source}: configuration does not match the code: " + "; ".join(problems)
        )
    kwargs = {}
    for f in fields(cls):
        nested = _NESTED.get((cls, f.name))
        value = raw[f.name]
        kwargs[f.name] = (
            _from_plain(nested, value, source, f"{where}.{f.name}") if nested else value
        )
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{source}: invalid {where}: {exc}") from exc


def config_differences(saved: Any, expected: Any, where: str = "config") -> list[str]:
    """'field: saved -> expected' for each differing (dotted) field of two configs."""
    out = []
    for f in fields(saved):
        a, b = getattr(saved, f.name), getattr(expected, f.name)
        if is_dataclass(a) and is_dataclass(b):
            out += config_differences(a, b, f"{where}.{f.name}")
        elif a != b:
            out.append(f"{where}.{f.name}: file {_to_plain(a)!r}, expected {_to_plain(b)!r}")
    return out


def code_version() -> str:
    """The package version, plus the git commit (and '-dirty') when the code is
    a git checkout; the package version alone otherwise."""
    try:
        version = importlib_metadata.version("hybrid-predict")
    except importlib_metadata.PackageNotFoundError:
        version = "unknown"
    here = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=here, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()

    try:
        sha = git("rev-parse", "--short=12", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return version
    return f"{version}+g{sha}{'-dirty' if dirty else ''}" if sha else version


def save_model(
    path: Path | str,
    model: SocialLstm,
    *,
    data_fingerprint: str = "",
    validation: tuple[dict[str, Any], ...] | list[dict[str, Any]] = (),
    seeds: tuple[int, ...] | list[int] = (),
    extra: dict[str, Any] | None = None,
) -> ModelMetadata:
    """Write `model` (weights and metadata) to `path` atomically; returns the
    metadata written. `validation` holds one JSON-ready dict per member (e.g.
    TrainingMetrics.as_dict())."""
    meta = ModelMetadata(
        config=model.config,
        normalisation=model.normalisation,
        members=model.members,
        data_fingerprint=data_fingerprint,
        validation=tuple(validation),
        seeds=tuple(int(s) for s in seeds),
        code_version=code_version(),
        created_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        extra=dict(extra or {}),
    )
    write_weights_file(path, FILE_FORMAT, meta.to_dict(), model.state_dict())
    return meta


def save_trained(
    path: Path | str,
    model: SocialLstm,
    metrics: TrainingMetrics | Sequence[TrainingMetrics],
    extra: dict[str, Any] | None = None,
) -> ModelMetadata:
    """`save_model` with what training reported: one TrainingMetrics for a single
    model (train_lstm), one per member for an ensemble (train_ensemble)."""
    runs = [metrics] if isinstance(metrics, TrainingMetrics) else list(metrics)
    if len(runs) != model.members:
        raise ValueError(f"{len(runs)} training records for a model of {model.members} members")
    return save_model(
        path,
        model,
        data_fingerprint=runs[0].data_fingerprint,
        validation=[r.as_dict() for r in runs],
        seeds=[r.seed for r in runs],
        extra=extra,
    )


def _metadata_json(metadata: dict[str, Any]) -> str:
    return json.dumps(metadata, indent=2, sort_keys=True)


def _parse_metadata(text: Any, source: str) -> dict[str, Any]:
    try:
        raw = json.loads(text)
    except (TypeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{source}: metadata is not valid JSON: {exc}") from exc
    if not isinstance(raw, dict):
        raise ModelFileError(f"{source}: metadata must be a JSON object")
    return raw


def write_weights_file(
    path: Path | str,
    file_format: str,
    metadata: dict[str, Any],
    state_dict: Mapping[str, torch.Tensor],
    format_version: int = FORMAT_VERSION,
) -> None:
    """Write `state_dict` (as CPU tensors) and `metadata` (as JSON text) to
    `path` in the layout of the module docstring, atomically (replay.files)."""
    payload = {
        "format": file_format,
        "format_version": format_version,
        "metadata_json": _metadata_json(metadata),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in state_dict.items()},
    }
    with atomic_binary_file(path) as handle:
        torch.save(payload, handle)


def read_weights_file(
    path: Path | str, file_format: str, format_version: int = FORMAT_VERSION
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """(metadata, state_dict) of a file written by `write_weights_file`, read
    weights-only. ModelFileError (FileNotFoundError for a missing file) where
    the file is unreadable, of another format or version, lacks a part, or its
    metadata is not a JSON object."""
    p = Path(path)
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # torch raises several types for corrupt / foreign files
        raise ModelFileError(f"{p}: not a readable weights-only model file: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != file_format:
        raise ModelFileError(f"{p}: not a {file_format} file")
    version = payload.get("format_version")
    if version != format_version:
        raise ModelFileError(
            f"{p}: file format version {version!r}, this code reads {format_version}"
        )
    for key in ("metadata_json", "state_dict"):
        if key not in payload:
            raise ModelFileError(f"{p}: file lacks {key}")
    return _parse_metadata(payload["metadata_json"], str(p)), payload["state_dict"]


def check_state_dict(
    source: str, state: Mapping[str, torch.Tensor], wanted: Mapping[str, torch.Tensor]
) -> None:
    """ModelFileError naming every missing, unexpected and wrong-shaped tensor
    of `state` against the `wanted` one (a model's own state_dict)."""
    problems = [f"missing tensor {k}" for k in wanted if k not in state]
    problems += [f"unexpected tensor {k}" for k in state if k not in wanted]
    problems += [
        f"tensor {k} has shape {tuple(state[k].shape)}, the configuration needs {tuple(v.shape)}"
        for k, v in wanted.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    if problems:
        raise ModelFileError(
            f"{source}: weights do not match the configuration: " + "; ".join(problems)
        )


def read_metadata(path: Path | str) -> ModelMetadata:
    """The metadata of a model file (the weights are read but not checked)."""
    p = Path(path)
    return ModelMetadata.from_dict(read_weights_file(p, FILE_FORMAT)[0], str(p))


def load_model(
    path: Path | str, expected_config: LstmConfig | None = None
) -> tuple[SocialLstm, ModelMetadata]:
    """Read a model file into a SocialLstm (eval mode) built from the file's
    configuration. With `expected_config`, a file whose configuration differs
    from it is refused. ModelFileError names every difference found."""
    p = Path(path)
    raw, state = read_weights_file(p, FILE_FORMAT)
    meta = ModelMetadata.from_dict(raw, str(p))
    if expected_config is not None:
        diffs = config_differences(meta.config, expected_config)
        if diffs:
            raise ModelFileError(
                f"{p}: configuration differs from the expected one: " + "; ".join(diffs)
            )
    model = SocialLstm(meta.config, meta.normalisation, members=meta.members)
    check_state_dict(str(p), state, model.state_dict())
    model.load_state_dict(state)
    model.eval()
    return model, meta


def metadata_dict(meta: ModelMetadata) -> dict[str, Any]:
    """The metadata as plain JSON-ready data (for `hybrid-predict` to print)."""
    return json.loads(meta.to_json())
