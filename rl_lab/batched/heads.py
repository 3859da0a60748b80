"""The last layer of a stacked forward, fast for narrow heads: autograd's numbers, a faster dW.

A policy's or a value function's head has 1 or 2 outputs, and for those the batched product
that autograd's backward takes for dW, an (I x B)(B x O) ``bmm`` per run, runs at a small
fraction of the core's rate; the same product the other way round, (O x B)(B x I), does not.
:func:`stacked_head` takes :class:`NarrowLinear` for such a head under autograd and one
``baddbmm`` otherwise: the same forward either way (part of the contract of :mod:`rl_lab.batched`).
"""

from __future__ import annotations

import torch

from rl_lab.batched.compiled import in_graph

NARROW_HEAD = 2  # outputs up to which a stacked head takes NarrowLinear's backward


class NarrowLinear(torch.autograd.Function):
    """``x W + b`` for R runs (``x`` ``(R, B, I)``, ``W`` ``(R, I, O)``, ``b`` ``(R, O)``),
    forward as ``baddbmm``, with autograd's backward of it except for dW: computed as
    ``(dZ^T x)^T`` where autograd computes ``x^T dZ``. For a head of 1 or 2 outputs the
    batched matrix product is several times faster that way round, an (O x B)(B x I) product
    instead of (I x B)(B x O) (docs/benchmarks.md: the PPO rows), and on the machine measured there
    it gave the same bits for every shape tried with O <= 3 (not for O = 4 to 8, hence
    :data:`NARROW_HEAD`). It sums in the kernel's order for that orientation, so another CPU
    may round dW's last bit differently. dX and db are autograd's own operations, except that
    for one output dX is ``dZ W^T`` as a broadcast product (each entry a single multiply)."""

    @staticmethod
    def forward(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(b.unsqueeze(1), x, w)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[0], inputs[1])

    @staticmethod
    def backward(ctx, dz: torch.Tensor):
        x, w = ctx.saved_tensors
        dx = None
        if ctx.needs_input_grad[0]:  # one output: each dX entry is one product, the multiply bmm would make
            dx = dz * w.transpose(1, 2) if w.shape[-1] == 1 else torch.bmm(dz, w.transpose(1, 2))
        dw = torch.bmm(dz.transpose(1, 2), x).transpose(1, 2) if ctx.needs_input_grad[1] else None
        db = dz.sum(1) if ctx.needs_input_grad[2] else None
        return dx, dw, db


def stacked_head(x_RBI: torch.Tensor, w_RIO: torch.Tensor, b_RO: torch.Tensor) -> torch.Tensor:
    """The last layer of a stacked forward: :class:`NarrowLinear` for a narrow head under
    autograd, else one ``baddbmm`` (the same forward either way). In a compiled graph always the
    ``baddbmm``: Inductor derives its backward, and AOTAutograd's cache, which a graph of a custom
    ``autograd.Function`` bypasses, then holds the graph's forward and backward between processes."""
    if not in_graph() and torch.is_grad_enabled() and w_RIO.shape[-1] <= NARROW_HEAD < w_RIO.shape[-2] and w_RIO.requires_grad:
        return NarrowLinear.apply(x_RBI, w_RIO, b_RO)
    return torch.baddbmm(b_RO.unsqueeze(1), x_RBI, w_RIO)
