"""Per-run optimizers on stacked parameters: one family, one interface, one step.

Each optimizer steps the rows of ``(R, P)`` parameters, every run its own, and owns what it
needs beside them, all ``(R, ...)`` tensors: the gradient buffer (or one given to share) and
its state. ``step(mask_R, lr=None)`` steps the runs in ``mask_R`` (the others keep their
parameters and state), at the step size of the optimizer's scheduled ``lr`` (a number or a
schedule, rl_lab/schedules.py) unless one is given:

* :class:`Adam` (Kingma and Ba 2015; :class:`rl_lab.batched.stacked.StackedAdam` does the
  arithmetic, bit for bit ``torch.optim.Adam`` per run), with :meth:`Adam.minimize`, the whole
  gradient step of an algorithm's loss: every run's loss and own gradient in one computation,
  the optional per-run clip, and the step for the runs that are learning and whose loss is finite;
* :class:`RMSprop` (no momentum, not centered: SB3's A2C), bit for bit ``torch.optim.RMSprop``;
* :class:`SGD`, plain ``p <- p - lr g``.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from rl_lab.batched.stacked import ADAM_BETAS, StackedAdam, StackedModule, clip_grad_norm_


class Optimizer:
    """What every optimizer of the family shares: the parameters, the gradient buffer and the
    step size, held (one float, so a fused kernel steps every run in one call) or scheduled
    over each run's steps of this optimizer (unit ``updates``) or over ``clock()`` (``steps``)."""

    def __init__(self, params: torch.Tensor, *, lr: Any, grads: torch.Tensor | None = None,
                 clock: Callable[[], np.ndarray] | None = None):
        from rl_lab.schedules import ConstantSchedule, make_schedule

        self.params, self.clock = params, clock
        self.grads = torch.zeros_like(params) if grads is None else grads
        self.steps = torch.zeros(params.shape[0], device=params.device)  # each run's steps taken
        self.schedule = make_schedule(lr, "agent.lr")
        self.lr = self.schedule.start if isinstance(self.schedule, ConstantSchedule) else None

    def step_size(self) -> np.ndarray | float:
        """This step's size: the held float, or each run's value of the schedule."""
        if self.lr is not None:
            return self.lr
        return self.schedule(self.steps.cpu().numpy() if self.schedule.unit == "updates" else self.clock())

    def step(self, mask_R: np.ndarray, lr: np.ndarray | float | None = None, lo: int = 0,
             hi: int | None = None) -> None:
        """One step of the runs in ``mask_R`` from :attr:`grads`; the others keep everything.
        ``[lo, hi)``: only those runs are touched (a process's share of the runs, ``agent.workers``)."""
        mask_R = np.asarray(mask_R, dtype=bool)
        if lo != 0 or (hi is not None and hi != mask_R.shape[0]):
            mask_R = mask_R.copy()
            mask_R[:lo] = False
            if hi is not None:
                mask_R[hi:] = False
        self._step(mask_R, self.step_size() if lr is None else lr, lo, hi)

    def _step(self, mask_R: np.ndarray, lr: np.ndarray | float, lo: int, hi: int | None) -> None:
        raise NotImplementedError


class RMSprop(Optimizer):
    """``v <- alpha v + (1 - alpha) g^2``, ``p <- p - lr g / (sqrt(v) + eps)`` per run
    (``torch.optim.RMSprop`` without momentum, not centered). Elementwise, so one tensor holds
    every run."""

    def __init__(self, params: torch.Tensor, *, lr: Any, alpha: float = 0.99, eps: float = 1e-8,
                 grads: torch.Tensor | None = None, clock: Callable[[], np.ndarray] | None = None):
        super().__init__(params, lr=lr, grads=grads, clock=clock)
        self.alpha, self.eps = alpha, eps
        self.square_avg = torch.zeros_like(params)

    def _step(self, mask_R: np.ndarray, lr: np.ndarray | float, lo: int, hi: int | None) -> None:
        idx = np.flatnonzero(mask_R)
        if idx.size == 0:
            return
        sel = torch.as_tensor(idx, device=self.params.device)
        g, v = self.grads.index_select(0, sel), self.square_avg.index_select(0, sel)
        v.mul_(self.alpha).addcmul_(g, g, value=1 - self.alpha)
        lr_n = np.broadcast_to(np.asarray(lr, dtype=np.float64), mask_R.shape)[idx]
        lr_t = torch.as_tensor(lr_n, dtype=self.params.dtype, device=self.params.device).unsqueeze(1)
        p = self.params.index_select(0, sel).addcdiv_(g * lr_t, v.sqrt().add_(self.eps), value=-1.0)
        self.square_avg.index_copy_(0, sel, v)
        self.params.index_copy_(0, sel, p)
        self.steps[sel] += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"square_avg": self.square_avg.detach().cpu().clone(), "steps": self.steps.detach().cpu().clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("square_avg", "steps"):
            getattr(self, name).copy_(torch.as_tensor(state[name]))


class SGD(Optimizer):
    """``p <- p - lr g`` per run."""

    def _step(self, mask_R: np.ndarray, lr: np.ndarray | float, lo: int, hi: int | None) -> None:
        idx = np.flatnonzero(mask_R)
        if idx.size == 0:
            return
        sel = torch.as_tensor(idx, device=self.params.device)
        lr_n = np.broadcast_to(np.asarray(lr, dtype=np.float64), mask_R.shape)[idx]
        lr_t = torch.as_tensor(lr_n, dtype=self.params.dtype, device=self.params.device).unsqueeze(1)
        # addcmul, as torch.optim.SGD's p.add_(g, alpha=-lr): one rounding of p - lr g, the same bits
        self.params.index_copy_(0, sel, torch.addcmul(self.params.index_select(0, sel), self.grads.index_select(0, sel),
                                                      lr_t, value=-1.0))
        self.steps[sel] += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"steps": self.steps.detach().cpu().clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.steps.copy_(torch.as_tensor(state["steps"]))


class Adam(Optimizer):
    """Adam (Kingma and Ba 2015) for the rows of ``params`` (``(R, P)``), each run its own.

    ``net``: the :class:`StackedModule` whose parameters ``params`` are (None for a plain
    ``(R, P)`` tensor, such as SAC's log-temperature, stepped from a gradient written into
    :attr:`grads` by hand). ``lr``: a number, or a scheduled setting (rl_lab/schedules.py) over
    each run's steps of this optimizer (unit ``updates``) or over ``clock()`` (unit ``steps``:
    the agent's per-run env steps)."""

    def __init__(self, params: torch.Tensor, *, lr: Any, net: StackedModule | None = None, eps: float = 1e-8,
                 betas: tuple[float, float] = ADAM_BETAS, grads: torch.Tensor | None = None,
                 clock: Callable[[], np.ndarray] | None = None):
        super().__init__(params, lr=lr, grads=grads, clock=clock)
        self.net, self.betas, self.eps = net, betas, eps
        self.exp_avg, self.exp_avg_sq = (torch.zeros_like(params) for _ in range(2))
        # the arithmetic's per-row views, built at the first step: an agent may first move its
        # tensors to shared memory (agent.workers), and a view taken before would not follow
        self._adam: StackedAdam | None = None

    @property
    def fused(self) -> bool:
        """Whether the step runs torch's fused kernel (False: torch's single-tensor operations)."""
        return self.kernel.fused

    @fused.setter
    def fused(self, value: bool) -> None:
        self.kernel.fused = value

    @property
    def kernel(self) -> StackedAdam:
        if self._adam is None:
            offsets = self.net.offsets if self.net is not None else [0, self.params.shape[1]]
            self._adam = StackedAdam(params=self.params, grads=self.grads, exp_avg=self.exp_avg,
                                     exp_avg_sq=self.exp_avg_sq, steps=self.steps, offsets=offsets,
                                     betas=self.betas, eps=self.eps)
        return self._adam

    def _step(self, mask_R: np.ndarray, lr: np.ndarray | float, lo: int, hi: int | None) -> None:
        self.kernel.step(mask_R, lr, None, lo, hi)  # it counts the steps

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
