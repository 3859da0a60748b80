"""A policy agent's whole minibatch step as one compiled graph (``agent.compile=true``, PPO).

:class:`GraphGradientStep` is :class:`rl_lab.kit.on_policy.MinibatchStep`'s step (its
``compiled`` option) traced into one ``torch.compile`` graph: the minibatch's cells gathered
from the rollout, every run's loss and its gradient, the per-run clip, the veto, and Adam. It keeps
the contract of the compiled paths (:mod:`rl_lab.batched.compiled`): the same numbers for the
same seed and path, bit-identical resume, and the eager path's numbers within float tolerance.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

from rl_lab.batched.compiled import adam_rows_, compile_step
from rl_lab.batched.stacked import clip_grad_norm_


def gather_cells(x_RM: torch.Tensor, idx_RB: torch.Tensor) -> torch.Tensor:
    """Each run's cells ``idx_RB`` of a rollout tensor ``(R, M, ...)`` (one trailing axis at most)."""
    return x_RM.gather(1, idx_RB if x_RM.ndim == 2 else idx_RB.unsqueeze(-1).expand(-1, -1, x_RM.shape[-1]))


class GraphGradientStep:
    """A policy agent's minibatch step as one graph (``agent.compile=true``, PPO): the minibatch's
    cells gathered from the rollout, every run's loss and its gradient (``torch.func.grad_and_value``
    of the summed losses, so the backward is traced into the same graph as the forward), the
    per-run clip, the veto, and Adam, on the rows it is given, in place.

    ``loss_fn(net, *minibatch, *per_run)`` is the eager step's (``(R,)`` losses, or a dict of ``(R,)``
    terms with them under ``"loss"``); ``veto(terms)`` a ``(R,)`` bool tensor of runs that take no
    step and stop (PPO's target-KL rule), or None. A run steps where it is active, its loss is
    finite and the veto does not stop it: the eager :class:`rl_lab.kit.on_policy.MinibatchStep`'s
    rule, with the same arithmetic in another rounding order."""

    def __init__(self, net: Any, loss_fn: Callable[..., Any], *, max_grad_norm: float | None,
                 veto: Callable[[dict[str, torch.Tensor]], torch.Tensor] | None, betas: tuple[float, float], eps: float):
        self.net, self.loss_fn, self.max_grad_norm, self.veto = net, loss_fn, max_grad_norm, veto
        self.betas, self.eps = betas, eps
        # Inductor's C++ wrapper, as the fused DQN step; fusion groups of at most 16 nodes: with the
        # default 64, the graph of PPO with target_kl and clip_range_vf both set fails to compile
        # (a KeyError in the C++ backend's outer-loop fusion, torch 2.13), and 16 steps no slower
        # static shapes: after a recompile for a new shape (another agent's size, another share of the
        # runs) Dynamo would trace a dynamic graph, which rounds otherwise than the static one, so a
        # seed's numbers would depend on what the process had compiled before (a test caught it)
        self._graph = compile_step(self._step, options={"cpp_wrapper": True, "max_fusion_size": 16}, dynamic=False)

    def __call__(self, rows: tuple[torch.Tensor, ...], idx_RB: torch.Tensor, active_R: torch.Tensor,
                 step_size_R: torch.Tensor, bias2_sqrt_R: torch.Tensor, sources: list[torch.Tensor],
                 per_run: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Steps ``rows`` (parameters, gradient buffer and Adam's moments, ``(n, P)`` each, written in
        place) on the cells ``idx_RB`` of ``sources``; returns the losses, which runs stepped and which
        the veto stopped."""
        return self._graph(*rows, idx_RB, active_R, step_size_R, bias2_sqrt_R, sources, per_run)

    def _step(self, params, grads, exp_avg, exp_avg_sq, idx_RB, active_R, step_size_R, bias2_sqrt_R, sources, per_run):
        args = [gather_cells(x, idx_RB) for x in sources] + list(per_run)

        def total(flat: torch.Tensor):
            out = self.loss_fn(lambda x: self.net.run_forward(self.net.views(flat), x), *args)
            terms = dict(out) if isinstance(out, dict) else {"loss": out}
            return terms["loss"].sum(), terms

        grad, (_, terms) = torch.func.grad_and_value(total, has_aux=True)(params)
        loss = terms["loss"]
        stopped = active_R & self.veto(terms) if self.veto is not None else torch.zeros_like(active_R)
        step = active_R & torch.isfinite(loss) & ~stopped
        if self.max_grad_norm is not None:
            clip_grad_norm_(self.net, grad, self.max_grad_norm)
        grads.copy_(grad)
        adam_rows_(params, grads, exp_avg, exp_avg_sq, step, step_size_R, bias2_sqrt_R, betas=self.betas, eps=self.eps)
        return loss, step, stopped
