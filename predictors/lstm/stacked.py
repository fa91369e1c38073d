"""Layers with a leading member axis M: M independent networks evaluated in one
pass (an ensemble's members, or M = 1 for a single model).

Every parameter is shaped (M, ...); member j's slice is exactly the parameter
a single-member layer would hold, so members can be stacked and unstacked
without changing any output. Initialisation follows torch.nn.Linear / nn.LSTM
(uniform in +-1/sqrt(fan_in), resp. +-1/sqrt(hidden)), drawn member by member.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn


class StackedLinear(nn.Module):
    """y = x W_j + b_j per member j. weight (M, in, out), bias (M, 1, out).

    `forward` takes one input per member, `shared` one input for all members.
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.members, self.in_features, self.out_features = members, in_features, out_features
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        for j in range(members):
            nn.init.uniform_(self.weight[j], -bound, bound)
            nn.init.uniform_(self.bias[j], -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (M, N..., in), one input per member -> (M, N..., out)."""
        flat = x.reshape(self.members, -1, self.in_features)
        y = torch.baddbmm(self.bias, flat, self.weight)
        return y.reshape(*x.shape[:-1], self.out_features)

    def shared(self, x: torch.Tensor) -> torch.Tensor:
        """x (N..., in), the same input for every member -> (M, N..., out)."""
        flat = x.reshape(1, -1, self.in_features).expand(self.members, -1, -1)
        y = torch.baddbmm(self.bias, flat, self.weight)
        return y.reshape(self.members, *x.shape[:-1], self.out_features)


class StackedLstm(nn.Module):
    """A single-layer LSTM per member (gate order i, f, g, o as torch.nn.LSTM).
    weight_ih (M, in, 4 Hd), weight_hh (M, Hd, 4 Hd), bias (M, 1, 4 Hd).

    forward: x (M, N, T, in), step_valid (N, T) bool -> (M, N, Hd), the hidden
    state after the last step. A step that is not valid leaves the state as it
    was, so a sequence that starts late is encoded as if it began at its first
    valid step, and a sequence with no valid step encodes to zeros. Steps valid
    in every row skip the masking.

    static=True computes the same states by the same operations whatever
    step_valid holds (for tracing and export): each row's valid steps are
    moved to its front in order (a stable compaction: an invalid step changes
    nothing, so the state is the LSTM run over the valid steps alone), and
    each member's recurrence is one `_LengthLstm` over the compacted rows and
    their lengths, which ONNX export writes as a single ONNX `LSTM` operator
    with `sequence_lens`, not T unrolled steps of a dozen small operators.
    """

    def __init__(self, members: int, input_size: int, hidden_size: int) -> None:
        super().__init__()
        self.members, self.input_size, self.hidden_size = members, input_size, hidden_size
        bound = 1.0 / math.sqrt(hidden_size)
        self.weight_ih = nn.Parameter(torch.empty(members, input_size, 4 * hidden_size))
        self.weight_hh = nn.Parameter(torch.empty(members, hidden_size, 4 * hidden_size))
        self.bias = nn.Parameter(torch.empty(members, 1, 4 * hidden_size))
        for j in range(members):
            for p in (self.weight_ih, self.weight_hh, self.bias):
                nn.init.uniform_(p[j], -bound, bound)

    def forward(
        self, x: torch.Tensor, step_valid: torch.Tensor, static: bool = False
    ) -> torch.Tensor:
        if static:
            return self._static(x, step_valid)
        return _masked_lstm(x, step_valid, self.weight_ih, self.weight_hh, self.bias)

    def _static(self, x: torch.Tensor, step_valid: torch.Tensor) -> torch.Tensor:
        """`forward` with static=True (class docstring)."""
        m, n, t, size = x.shape
        steps = torch.arange(t, dtype=torch.float32)
        # valid steps first, each group in time order (the keys are distinct)
        key = torch.where(step_valid, steps, steps + t)
        order = torch.topk(key, t, dim=1, largest=False, sorted=True).indices
        compact = x.gather(2, order[None, :, :, None].expand(m, n, t, size))
        lengths = step_valid.sum(dim=1)
        return torch.stack(
            [
                _LengthLstm.apply(
                    compact[j].transpose(0, 1),
                    lengths,
                    self.weight_ih[j],
                    self.weight_hh[j],
                    self.bias[j],
                )
                for j in range(m)
            ]
        )


def _masked_lstm(
    x: torch.Tensor,
    step_valid: torch.Tensor,
    weight_ih: torch.Tensor,
    weight_hh: torch.Tensor,
    bias: torch.Tensor,
    static: bool = False,
) -> torch.Tensor:
    """StackedLstm's recurrence (its docstring) over x (M, N, T, in); static:
    every step masked, no branch on step_valid."""
    m, n, t, _ = x.shape
    hd = weight_hh.shape[1]
    gates_x = torch.baddbmm(bias, x.reshape(m, n * t, -1), weight_ih)
    gates_x = gates_x.reshape(m, n, t, 4 * hd)
    h = x.new_zeros(m, n, hd)
    c = x.new_zeros(m, n, hd)
    # steps with no state to hold
    every_row = [False] * t if static else step_valid.all(dim=0).tolist()
    for step in range(t):
        gates = torch.baddbmm(gates_x[:, :, step], h, weight_hh)
        act = torch.sigmoid(gates)  # i, f and o are read from it, g gets tanh
        i, f, o = act[..., :hd], act[..., hd : 2 * hd], act[..., 3 * hd :]
        c_new = torch.addcmul(f * c, i, torch.tanh(gates[..., 2 * hd : 3 * hd]))
        h_new = o * torch.tanh(c_new)
        if every_row[step]:
            c, h = c_new, h_new
        else:
            keep = step_valid[:, step, None]
            c = torch.where(keep, c_new, c)
            h = torch.where(keep, h_new, h)
    return h


class _LengthLstm(torch.autograd.Function):
    """One member's LSTM over time-major rows whose first `lengths` steps count:
    x (T, N, in), lengths (N,) int, weight_ih (in, 4 Hd), weight_hh (Hd, 4 Hd),
    bias (1, 4 Hd) -> (N, Hd), each row's hidden state after its last counted
    step (zeros for a row of length 0).

    Evaluated in torch, it is `_masked_lstm` with step t valid where
    t < length. Exported to ONNX, it is the ONNX `LSTM` operator (forward
    direction, default activations; the gate blocks reordered from torch's
    i, f, g, o to ONNX's i, o, f, c; the bias as Wb and a zero Rb); the
    operator's Y_h is the state at each row's last counted step. A length of 0
    is run as 1 and its state multiplied by 0, so no empty sequence reaches
    the operator. It has no backward: the static form is for tracing, export
    and inference; training runs the eager form."""

    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        lengths: torch.Tensor,
        weight_ih: torch.Tensor,
        weight_hh: torch.Tensor,
        bias: torch.Tensor,
    ) -> torch.Tensor:
        counted = torch.arange(x.shape[0])[None, :] < lengths[:, None]
        rows = x.transpose(0, 1)[None]
        h = _masked_lstm(rows, counted, weight_ih[None], weight_hh[None], bias[None], True)
        return h[0]

    @staticmethod
    def symbolic(g: Any, x: Any, lengths: Any, weight_ih: Any, weight_hh: Any, bias: Any) -> Any:
        """The ONNX graph of `forward`. The weights are the trace's parameters,
        so their reordering is folded into constants at export."""
        hd = weight_hh.type().sizes()[0]

        def onnx_layout(w: Any) -> Any:  # (rows, 4 Hd) -> (1, 4 Hd, rows), gates i, o, f, c
            i, f, c, o = g.op("Split", w, axis_i=1, num_outputs_i=4, outputs=4)
            gates = g.op("Concat", i, o, f, c, axis_i=1)
            return g.op("Unsqueeze", g.op("Transpose", gates, perm_i=[1, 0]), _ints(g, [0]))

        w_b = g.op("Squeeze", onnx_layout(bias), _ints(g, [2]))  # (1, 4 Hd)
        b = g.op("Concat", w_b, g.op("Constant", value_t=torch.zeros(1, 4 * hd)), axis_i=1)
        lens = g.op("Cast", lengths, to_i=6)  # int32
        run_lens = g.op("Max", lens, g.op("Constant", value_t=torch.tensor([1], dtype=torch.int32)))
        _, y_h, _ = g.op(
            "LSTM",
            x,
            onnx_layout(weight_ih),
            onnx_layout(weight_hh),
            b,
            run_lens,
            hidden_size_i=hd,
            outputs=3,
        )
        any_step = g.op(
            "Cast",
            g.op("Greater", lens, g.op("Constant", value_t=torch.tensor([0], dtype=torch.int32))),
            to_i=1,
        )
        h = g.op("Squeeze", y_h, _ints(g, [0]))
        return g.op("Mul", h, g.op("Unsqueeze", any_step, _ints(g, [1])))


def _ints(g: Any, values: list[int]) -> Any:
    return g.op("Constant", value_t=torch.tensor(values, dtype=torch.int64))
