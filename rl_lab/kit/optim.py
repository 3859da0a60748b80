"""Per-run optimizers on stacked parameters: one state layout, one step.

:class:`Adam` owns what an optimizer needs beside the ``(R, P)`` parameters it steps: the
gradient buffer, Adam's two moments and the per-run step counts, all ``(R, ...)`` tensors
(:class:`rl_lab.agents.stacked.StackedAdam` does the arithmetic, bit for bit
``torch.optim.Adam`` per run). :meth:`Adam.minimize` is the whole gradient step of an
algorithm's loss: every run's loss and own gradient in one computation, the optional per-run
clip, and the step for the runs that are learning and whose loss is finite.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from rl_lab.agents.stacked import ADAM_BETAS, StackedAdam, StackedModule, clip_grad_norm_


class Adam:
    """Adam (Kingma and Ba 2015) for the rows of ``params`` (``(R, P)``), each run its own.

    ``net``: the :class:`StackedModule` whose parameters ``params`` are (None for a plain
    ``(R, P)`` tensor, such as SAC's log-temperature, stepped from a gradient written into
    :attr:`grads` by hand)."""

    def __init__(self, params: torch.Tensor, *, lr: float, net: StackedModule | None = None, eps: float = 1e-8,
                 betas: tuple[float, float] = ADAM_BETAS):
        self.params, self.net, self.lr = params, net, lr
        self.grads, self.exp_avg, self.exp_avg_sq = (torch.zeros_like(params) for _ in range(3))
        self.steps = torch.zeros(params.shape[0], device=params.device)
        offsets = net.offsets if net is not None else [0, params.shape[1]]
        self._adam = StackedAdam(params=params, grads=self.grads, exp_avg=self.exp_avg, exp_avg_sq=self.exp_avg_sq,
                                 steps=self.steps, offsets=offsets, betas=betas, eps=eps)

    def step(self, mask_R: np.ndarray, lr: np.ndarray | float | None = None) -> None:
        """One step of the runs in ``mask_R`` from :attr:`grads`; the others keep everything."""
        self._adam.step(np.asarray(mask_R, dtype=bool), self.lr if lr is None else lr)

    def minimize(self, loss_fn: Callable[..., Any], *args_R: torch.Tensor, mask_R: np.ndarray,
                 max_grad_norm: float | None = None) -> dict[str, torch.Tensor]:
        """``loss_fn(net, *args_R)`` -> ``(R,)`` losses (or a dict of ``(R,)`` terms with them under
        ``"loss"``; ``net(x_R)`` is every run's forward), its per-run gradients, the clip, and the
        step of the runs in ``mask_R`` whose loss is finite. Returns the terms, detached."""
        loss_R, _, terms = self.net.batched_value_and_grad(self.params, loss_fn, *args_R, grad_RP=self.grads)
        if max_grad_norm is not None:
            clip_grad_norm_(self.net, self.grads, max_grad_norm)
        self.step(np.asarray(mask_R, dtype=bool) & np.isfinite(loss_R.cpu().numpy()))
        return terms

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"exp_avg": self.exp_avg.detach().cpu().clone(), "exp_avg_sq": self.exp_avg_sq.detach().cpu().clone(),
                "steps": self.steps.detach().cpu().clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("exp_avg", "exp_avg_sq", "steps"):
            getattr(self, name).copy_(torch.as_tensor(state[name]))
