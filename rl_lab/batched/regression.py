"""A stacked Q-network's per-run TD regression: the loss and its gradient on the fastest exact path.

DQN's update (and any value-based agent's) regresses each run's ``Q(s, a)`` onto targets
``y``: per sample a loss of the TD error ``Q(s, a) - y`` (the algorithm's: MSE, Huber), the
run's loss its mean (or, with prioritized replay's importance weights, the mean of weight x
loss), and row k of the gradient run k's own. :func:`q_regression` picks the path by the
network alone (the contract of :mod:`rl_lab.batched`, point 2):

* rl-lab's plain ReLU MLP (:class:`~rl_lab.batched.stacked.ReluMLPStack`): the forward with its
  activations cached, the loss's slope in ``Q(s, a)`` by hand, and the hand-written backward,
  no autograd graph;
* any other module: ``torch.func`` (``vmap`` of one run's loss, autograd), the reference path.

:class:`TDStep` is the whole gradient step of a range of runs around it (DQN's
:class:`~rl_lab.agents.dqn.Learner` adds only its targets and loss): the minibatch gathered
from the agent's replay buffer (:class:`rl_lab.kit.replay.ReplayBuffer`), only the active runs computed once a quarter are idle, the
gradient clipped per run, the Adam step of the runs whose loss is finite.

Tests hold the two to each other (tests/test_dqn.py, tests/test_per.py) and each to itself bit
for bit across R.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from rl_lab.batched.compiled import compile_step
from rl_lab.batched.stacked import StackedModule, clip_grad_norm_

# the algorithm's loss of the TD errors: per-sample losses and their slope in Q(s, a)
LossOfTD = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def td_error(q_RBA: torch.Tensor, a: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Q(s, a) - y per sample, ``(R, B)``."""
    return q_RBA.gather(-1, a.unsqueeze(-1)).squeeze(-1) - y


def q_regression(net: StackedModule, params: torch.Tensor, grad: torch.Tensor, s: torch.Tensor, a: torch.Tensor,
                 y: torch.Tensor, loss_of_td: LossOfTD,
                 weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The ``(n,)`` per-run losses of ``params`` (``(n, P)``) on minibatches ``(n, B, ...)``,
    their gradient written into ``grad``; with ``weights`` ``(n, B)`` also the TD errors
    ``(n, B)`` (None without)."""
    if net.hand:
        p = net.views(params)
        q_RBA, hs = net.forward_cached(p, s)
        td = td_error(q_RBA, a, y)
        per_sample, dtd = loss_of_td(td)
        slope = dtd / s.shape[1] if weights is None else weights * dtd / s.shape[1]
        net.backward_into(p, hs, torch.zeros_like(q_RBA).scatter_(-1, a.unsqueeze(-1), slope.unsqueeze(-1)), grad)
        if weights is None:
            return per_sample.mean(dim=1), None
        return (weights * per_sample).mean(dim=1), td
    if weights is None:
        def loss_fn(q, s_B, a_B, y_B):  # one run's mean TD loss; the stack vmaps it over runs
            return loss_of_td(td_error(q(s_B), a_B, y_B))[0].mean()

        return net.value_and_grad(params, loss_fn, s, a, y, grad_RP=grad)[0], None

    def weighted_loss_fn(q, s_B, a_B, y_B, w_B):  # one run's weighted mean TD loss
        return (w_B * loss_of_td(td_error(q(s_B), a_B, y_B))[0]).mean()

    loss_R, _ = net.value_and_grad(params, weighted_loss_fn, s, a, y, weights, grad_RP=grad)
    return loss_R, td_error(net.forward(net.views(params), s), a, y)

# an update computes only the active runs when fewer than 3/4 of its range's runs are active
COMPACT_NUM, COMPACT_DEN = 3, 4


class TDStep:
    """The gradient step of a value-based agent's TD regression for a range of runs ``[lo, hi)``,
    on the agent's ``(R, ...)`` tensors: ``online`` and ``target`` parameters, ``grad``, Adam's
    ``adam_m``, ``adam_v``, ``adam_t`` (the kit optimizer's own tensors), and the ``replay``
    buffer (:class:`rl_lab.kit.replay.ReplayBuffer`, in shared memory with workers). It holds no counters of its own (the
    agent passes each step's step sizes), so it is a :class:`rl_lab.batched.workers.RunRangeStep`:
    a forked helper process (``agent.workers``) runs this same object on the same tensors in
    shared memory for its share of the runs. The algorithm subclasses it with its
    ``targets(r, s2, term, online, target)`` and ``loss_of_td(td) -> (per-sample loss, slope)``."""

    TENSORS = ("online", "target", "grad", "adam_m", "adam_v", "adam_t")
    # agent.prioritized: the minibatch's importance weights (written by the agent before a step) and
    # TD errors (written by the step), (R, B) each; shared memory with agent.workers like the rest
    PER_TENSORS = ("per_w", "per_td")

    def __init__(self, net: StackedModule, tensors: dict[str, torch.Tensor], optimizer: Any, replay: Any, *,
                 max_grad_norm: float | None = None, n_step: int = 1, gamma: float = 1.0, compiled: bool = False):
        self.net, self.optimizer, self.replay, self.max_grad_norm = net, optimizer, replay, max_grad_norm
        if compiled:
            self._regress = compile_step(self._regress)
        self.n_step, self.gamma = n_step, gamma  # the replay's n-step returns (rl_lab.kit.replay)
        for name in self.TENSORS:
            setattr(self, name, tensors[name])
        self.per_w, self.per_td = (tensors.get(name) for name in self.PER_TENSORS)  # None without agent.prioritized

    def uncompiled(self) -> None:
        """The update's arithmetic as a plain method again (``agent.compile`` had compiled it): a
        fused step (:mod:`rl_lab.batched.fused`) traces it into its own graph instead."""
        self.__dict__.pop("_regress", None)

    def losses(self, s, a, r, s2, term, runs: slice | torch.Tensor | None = None,
               weights: torch.Tensor | None = None, discount: torch.Tensor | None = None) -> torch.Tensor:
        """Per-run mean losses on minibatches ``(n, B, ...)``; fills the gradient rows of
        those runs with d(sum_k loss_k)/d(online), so row k is run k's own gradient (the
        stacked loss is the sum of the per-run means: no 1/R, no cross terms), each run's
        clipped to ``max_grad_norm`` if set (:func:`q_regression`).

        ``runs``: None for all R; a ``slice`` of rows (views, written in place); or
        indices, whose parameters are gathered and gradient rows scattered back.
        ``weights`` ``(n, B)`` (prioritized replay's importance weights): each run's loss is
        the mean of weight x per-sample loss, and the TD errors go to those runs' rows of
        ``per_td``. ``discount`` ``(n, B)``: each target's gamma^m (n-step returns; None: one-step)."""
        with torch.no_grad():
            gathered, online, target, grad = self._rows(runs)
            loss_R, td = self._regress(online, target, grad, s, a, r, s2, term, weights, discount)
            if gathered:
                self.grad.index_copy_(0, runs, grad)
            if td is not None:
                if gathered:
                    self.per_td.index_copy_(0, runs, td)
                else:
                    self.per_td[slice(None) if runs is None else runs] = td
            return loss_R

    def _regress(self, online, target, grad, s, a, r, s2, term, weights, discount):
        """The targets, the losses and the (clipped) gradient written into ``grad``: the arithmetic
        of a step, one graph under ``agent.compile`` (:mod:`rl_lab.batched.compiled`)."""
        y = self.targets(r, s2, term, online, target, discount)
        loss_R, td = q_regression(self.net, online, grad, s, a, y, self.loss_of_td, weights)
        if self.max_grad_norm is not None:
            clip_grad_norm_(self.net, grad, self.max_grad_norm)
        return loss_R, td

    def _rows(self, runs: slice | torch.Tensor | None):
        """Whether ``runs`` are gathered indices, and those runs' online, target and gradient
        rows (views for None or a slice; copies, the gradient uninitialised, for indices)."""
        gathered = isinstance(runs, torch.Tensor)
        if runs is None:
            return gathered, self.online, self.target, self.grad
        if gathered:
            online = self.online.index_select(0, runs)
            return gathered, online, self.target.index_select(0, runs), torch.empty_like(online)
        return gathered, *self._range_rows(runs.start, runs.stop)

    def _range_rows(self, lo: int, hi: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The online, target and gradient rows ``[lo, hi)`` as views, the same tensor objects for
        the same range, so that their :meth:`StackedModule.views` are built once (a process's
        share of the runs is the same range step after step)."""
        cache = self.__dict__.setdefault("_ranges", {})
        if (lo, hi) not in cache:
            rows = (self.online[lo:hi], self.target[lo:hi], self.grad[lo:hi])
            self.net.keep_views(*rows)
            cache[(lo, hi)] = rows
        return cache[(lo, hi)]

    def adam(self, lo: int, hi: int, step_R: np.ndarray, lr_R: np.ndarray, t_R: np.ndarray) -> None:
        """One Adam step (the agent's :class:`rl_lab.kit.optim.Adam`) for the runs of ``[lo, hi)`` where
        ``step_R``, at step sizes ``lr_R``; their step counts go up by one (to ``t_R``, the
        agent's count); the others keep their parameters, moments and step counts bit for bit."""
        self.optimizer.step(step_R, lr_R, lo, hi)

    def step(self, lo: int, hi: int, slots_RB: np.ndarray, active_R: np.ndarray, lr_R: np.ndarray,
             t_R: np.ndarray, loss_R: np.ndarray) -> None:
        """The gradient step of the active runs in ``[lo, hi)`` on their replay slots
        ``slots_RB`` (one minibatch per run); writes their losses into
        ``loss_R[lo:hi]`` (NaN where not computed). A run whose loss is not finite takes
        no Adam step (the agent then reports it); the others are not held back by it."""
        loss_R[lo:hi] = np.nan
        act = active_R[lo:hi]
        n = int(act.sum())
        if n == 0:
            return
        # Runs finish at different times (a run of long episodes reaches E last): once a
        # quarter of them are idle, only the active ones are computed, so the tail of an
        # experiment costs what its live runs cost, not all R.
        if n * COMPACT_DEN < (hi - lo) * COMPACT_NUM:
            idx = lo + np.flatnonzero(act)
            runs: slice | torch.Tensor = torch.as_tensor(idx, device=self.online.device)
        else:
            idx, runs = np.arange(lo, hi), slice(lo, hi)
        mb = {k: torch.from_numpy(v).to(self.online.device) for k, v in
              self.replay.gather(slots_RB[idx], runs=idx, n_step=self.n_step, gamma=self.gamma).items()}
        weights = None
        if self.per_w is not None:
            weights = self.per_w.index_select(0, runs) if isinstance(runs, torch.Tensor) else self.per_w[runs]
        loss = self.losses(mb["obs"], mb["action"], mb["reward"], mb["next_obs"], mb["terminated"].float(),
                           runs=runs, weights=weights, discount=mb["discount"] if self.n_step > 1 else None).cpu().numpy()
        loss_R[idx] = np.where(active_R[idx], loss, np.nan)
        self.adam(lo, hi, active_R & np.isfinite(loss_R), lr_R, t_R)


