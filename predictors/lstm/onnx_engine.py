"""The social LSTM on ONNX Runtime: the service's inference engine.

`export_onnx(model)` turns a SocialLstm (any member count) into an ONNX model,
in memory: `TensorForward` is the model's `forward_tensors` over the plain
tensors of an AgentBatch, in its static form (no branch on the data; the
encoder's recurrence is one ONNX `LSTM` operator per member over the rows'
valid steps, predictors.lstm.stacked, not ten unrolled steps), traced by torch's
TorchScript-based exporter (torch.onnx.export(dynamo=False); the dynamo
exporter needs onnxscript) with dynamic motion rows, targets and neighbour
slots. The members, history frames and path points are fixed by the model.
Exporting takes half a second to a second (1.5 s for the first export of a process,
AMD EPYC), so it happens at load time and nothing is written next to the model
file: a weights-only checkpoint is all the service needs.

`OnnxLstm(model)` is the exported model behind the SocialLstm interface: the
same config, normalisation and members, and `predict`, `predict_members` and
`predict_samples` (the world-frame conversions are SocialLstm's own) computed by
an onnxruntime InferenceSession on the CPU. It is a SocialLstm (a frozen copy of
the weights it was exported from, so it can be saved, and passed wherever a
SocialLstm is expected; it pickles, its session reopened), for inference only:
`train()` raises, and `forward` stays torch's. Outputs equal torch's within
1e-5 m (float32 kernels; measured differences are below 3e-6 m).

Speed (`hybrid-predict bench lstm`, AMD EPYC, 2 cores, the service's batches of
50 and 100 agents): `predict` takes 0.71-0.73 of eager torch's time on one
thread (the session's run alone about 0.57 of torch's forward); TorchScript
0.82-0.86, torch.compile 0.76-0.79 (after a compile of 5-55 s). Two intra-op
threads are no faster than one (0.78-0.85 without spinning, about equal with it).
The fused LSTM operator (722 graph nodes -> 351) made the session's run 0.81-0.88
of the unrolled export's on the 50- and 100-agent batches (Intel Xeon 2.0 GHz,
alternating in one process), `predict` 0.65-0.73 of eager torch's against
0.69-0.80 before: the recurrence's 25 M multiply-adds at 100 agents, not the
operators' overhead, are most of what is left.
"""

from __future__ import annotations

import io
import warnings
from typing import Any, Final

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from predictors.lstm.batch import AgentBatch
from predictors.lstm.social_lstm import GaussianTrajectories, SocialLstm

INPUTS: Final = (
    "motion_m",
    "motion_valid",
    "target_row",
    "neighbour_row",
    "neighbour_mask",
    "neighbour_offset_m",
    "path_ahead_m",
)
OPSET: Final = 18
DEFAULT_THREADS: Final = 1  # intra-op threads: 2 are slower on the service's batches
_DYNAMIC: Final = {
    "motion_m": {0: "rows"},
    "motion_valid": {0: "rows"},
    "target_row": {0: "targets"},
    "neighbour_row": {0: "targets", 1: "slots"},
    "neighbour_mask": {0: "targets", 1: "slots"},
    "neighbour_offset_m": {0: "targets", 1: "slots"},
    "path_ahead_m": {0: "targets"},
    "mean_m": {1: "targets"},
    "std_m": {1: "targets"},
    "rho": {1: "targets"},
}


def batch_tensors(batch: AgentBatch) -> tuple[torch.Tensor, ...]:
    """The batch's tensors that the model reads, in INPUTS order."""
    return tuple(getattr(batch, name) for name in INPUTS)


def gaussians(outputs: tuple[torch.Tensor, ...] | list[torch.Tensor]) -> GaussianTrajectories:
    """(mean, std[, rho]) as TensorForward returns them -> GaussianTrajectories."""
    return GaussianTrajectories(outputs[0], outputs[1], outputs[2] if len(outputs) > 2 else None)


class TensorForward(nn.Module):
    """A SocialLstm's forward over plain tensors (INPUTS), static (no branch on
    the data): (mean_m, std_m) or, for a correlated model, (mean_m, std_m, rho).
    What torch.onnx.export, torch.jit.trace and torch.compile are given."""

    def __init__(self, model: SocialLstm) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        motion_m: torch.Tensor,
        motion_valid: torch.Tensor,
        target_row: torch.Tensor,
        neighbour_row: torch.Tensor,
        neighbour_mask: torch.Tensor,
        neighbour_offset_m: torch.Tensor,
        path_ahead_m: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        out = self.model.forward_tensors(
            motion_m,
            motion_valid,
            target_row,
            neighbour_row,
            neighbour_mask,
            neighbour_offset_m,
            path_ahead_m,
            static=True,
        )
        return (out.mean_m, out.std_m) if out.rho is None else (out.mean_m, out.std_m, out.rho)


def example_inputs(model: SocialLstm, rows: int = 7, targets: int = 5, slots: int = 3) -> tuple:
    """Made-up inputs of the model's shapes (values do not matter to a static
    trace), sizes distinct from one another and from 1 so that none is taken
    for a constant."""
    g = torch.Generator().manual_seed(0)
    h, p = model.config.history_frames, model.config.inputs.path_points
    valid = torch.rand(rows, h, generator=g) > 0.2
    return (
        torch.randn(rows, h, 2, generator=g),
        valid,
        torch.arange(targets, dtype=torch.int64) % rows,
        torch.randint(0, rows, (targets, slots), generator=g),
        torch.rand(targets, slots, generator=g) > 0.3,
        torch.randn(targets, slots, 2, generator=g),
        torch.randn(targets, p, 2, generator=g),
    )


def export_onnx(model: SocialLstm) -> bytes:
    """The model as an ONNX model (module docstring), serialised."""
    outputs = ["mean_m", "std_m"] + (["rho"] if model.config.correlated else [])
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        # the TorchScript exporter is deprecated (DeprecationWarning) and traces a
        # Python loop over the history frames (TracerWarning): both expected
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            TensorForward(model).eval(),
            example_inputs(model),
            buffer,  # type: ignore[arg-type]  # the TorchScript exporter writes to files too
            dynamo=False,
            input_names=list(INPUTS),
            output_names=outputs,
            dynamic_axes={k: v for k, v in _DYNAMIC.items() if k in INPUTS or k in outputs},
            opset_version=OPSET,
        )
    return buffer.getvalue()


def session(onnx_model: bytes, threads: int = DEFAULT_THREADS) -> ort.InferenceSession:
    """A CPU InferenceSession of the model, `threads` intra-op threads (no
    spinning between runs), sequential execution, all graph optimisations."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3  # errors only
    return ort.InferenceSession(onnx_model, options, providers=["CPUExecutionProvider"])


class OnnxLstm(SocialLstm):
    """A SocialLstm whose predictions run on ONNX Runtime (module docstring)."""

    def __init__(
        self, model: SocialLstm, threads: int = DEFAULT_THREADS, onnx_model: bytes | None = None
    ) -> None:
        """Export `model` (or take its export `onnx_model`) and open a session of
        `threads` intra-op threads. The weights are copied: training `model`
        afterwards leaves this one as it was."""
        with torch.random.fork_rng(devices=[]):  # the initial weights are overwritten
            super().__init__(model.config, model.normalisation, model.members)
        super().load_state_dict(model.state_dict())
        self.requires_grad_(False)
        super().train(False)
        self.threads = threads
        self.onnx_model = export_onnx(self) if onnx_model is None else onnx_model
        self._session = session(self.onnx_model, threads)
        self._outputs = [o.name for o in self._session.get_outputs()]

    def __getstate__(self) -> dict[str, Any]:
        """Pickled (and deep-copied) without the session, which is not picklable:
        `__setstate__` opens a new one of the same model."""
        state = self.__dict__.copy()
        del state["_session"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._session = session(self.onnx_model, self.threads)

    def train(self, mode: bool = True) -> OnnxLstm:
        if mode:
            raise RuntimeError("OnnxLstm is for inference only: train the SocialLstm instead")
        return super().train(False)

    def _run(self, batch: AgentBatch) -> GaussianTrajectories:
        self.check_batch(batch)
        feed = {
            name: np.ascontiguousarray(t.numpy()) for name, t in zip(INPUTS, batch_tensors(batch))
        }
        out = self._session.run(self._outputs, feed)
        return gaussians([torch.from_numpy(np.asarray(a)) for a in out])
