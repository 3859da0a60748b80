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

Tests hold the two to each other (tests/test_dqn.py, tests/test_per.py) and each to itself bit
for bit across R.
"""

from __future__ import annotations

from typing import Callable

import torch

from rl_lab.batched.stacked import StackedModule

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
        if weights is None:
            dq = torch.zeros_like(q_RBA).scatter_(-1, a.unsqueeze(-1), (dtd / s.shape[1]).unsqueeze(-1))
            net.backward(p, hs, dq, net.views(grad))
            return per_sample.mean(dim=1), None
        dq = torch.zeros_like(q_RBA).scatter_(-1, a.unsqueeze(-1), (weights * dtd / s.shape[1]).unsqueeze(-1))
        net.backward(p, hs, dq, net.views(grad))
        return (weights * per_sample).mean(dim=1), td
    if weights is None:
        def loss_fn(q, s_B, a_B, y_B):  # one run's mean TD loss; the stack vmaps it over runs
            return loss_of_td(td_error(q(s_B), a_B, y_B))[0].mean()

        return net.value_and_grad(params, loss_fn, s, a, y, grad_RP=grad)[0], None

    def weighted_loss_fn(q, s_B, a_B, y_B, w_B):  # one run's weighted mean TD loss
        return (w_B * loss_of_td(td_error(q(s_B), a_B, y_B))[0]).mean()

    loss_R, _ = net.value_and_grad(params, weighted_loss_fn, s, a, y, weights, grad_RP=grad)
    return loss_R, td_error(net.forward(net.views(params), s), a, y)
