"""REINFORCE, the Monte-Carlo policy gradient (Williams 1992, "Simple Statistical Gradient-Following
Algorithms for Connectionist Reinforcement Learning", Machine Learning 8:229-256), for all runs
at once, with an optional learned value baseline.

The overview ("Reinforcement Learning: An Evolution from Games to Real-World
Impact", section "REINFORCE Algorithm") writes the gradient estimate of a
complete episode as ``sum_t grad log pi(a_t|s_t) G_t`` with the return from
time t onward

    G_t = sum_(k=t)^T gamma^(k-t) R_(k+1)

(here ``r_k`` is the reward of step k, R_(k+1) in the overview's indexing,
and T the episode's last step), and the update ``theta <- theta + alpha grad J``.
Per run, one gradient step on

    L = -mean (G_t - b(s_t)) log pi(a_t|s_t) + vf_coef mean (V(s_t) - G_t)^2 - ent_coef mean H(pi(.|s_t))

over the steps of the episodes that ended since the last update: with
``agent.baseline`` the baseline is the critic, ``b = V`` (Williams' reinforcement
baseline; it is fit to G by the MSE term and enters the policy term detached),
without it ``b = 0`` and the critic is not trained. With
``agent.normalize_returns`` the policy's weight ``G - b`` is standardised over
those steps, ``(x - mean) / (std + 1e-8)`` (std with Bessel's correction), per
run. Adam per run (:class:`~rl_lab.batched.stacked.StackedAdam`), gradient
clipping per run, and the step size's linear decay are
:class:`~rl_lab.kit.on_policy.OnPolicyAgent`'s, as are acting, greedy evaluation
and the weights_only state_dicts; so is the policy, categorical over a
``Discrete`` space or a diagonal Gaussian with a state-independent log-std over
a ``Box`` (``log pi`` of the unclipped sample; :mod:`rl_lab.kit.on_policy`).

**Whole episodes, no bootstrap.** Returns come from
:func:`rl_lab.kit.returns.discounted_returns` without a bootstrap term. A
termination ends the sum. So does a time-limit truncation: the overview's G_t
sums to the episode's end T and REINFORCE has no value estimate to continue
it (the baseline is never bootstrapped from), so the steps before
CartPole-v1's 500-step limit get the rewards up to the limit only; this is
the textbook algorithm, not SB3/CleanRL's bootstrapped truncation of
:mod:`rl_lab.kit.returns`' GAE.

**Episodes across rollouts: the carry-over.** The base class fills a
``(R, T, E)`` grid of ``n_steps`` vector steps and calls :meth:`REINFORCE.update`.
An episode rarely fits in one grid, so each (run, env) column keeps its
unfinished tail, the cells after its last episode end, in ``self.carry``: an
``(R, L, E)`` grid, right-aligned (column tails shorter than the longest ``L``
are padded in front with non-transition cells). At an update the carry and
the rollout are one ``(R, L + T, E)`` grid in time order (:meth:`REINFORCE.episodes`),
and each transition cell is one of (:func:`episode_cells`):

* *finished*: the first end at or after it is a real episode end (terminated
  or truncated): its return is complete and it is learned from now, once;
* *open*: no end follows it in the grid: the column's tail, carried into the
  next update (no data is lost, no return is cut at the rollout's edge);
* *cut*: the first end after it is a non-transition cell (the run's step
  budget ran out, it stopped learning or diverged; autoreset cells follow only
  real ends), so its episode will never finish: weight 0, and it is dropped.

A cell that is not a transition (``buf["valid"]`` false) has weight 0. The
learnable cells of each run are packed, in time order, to the front of an
``(R, M)`` batch, padded with weight 0 (see Batched).
The carry is part of :meth:`checkpoint_state`, so a resumed run is
bit-identical. Carried cells were collected by the policy before the last
update(s): as in any batched REINFORCE, an episode is learned from with the
parameters current when it ends, without an importance correction; a longer
``n_steps`` keeps that lag small.

**Batched.** One computation over the runs: the end search is numpy over the
whole grid, the returns a loop over time batched over R x E, the loss one
expression over the run axis (:meth:`OnPolicyAgent.gradient_step`), Adam one
call. A run's numbers depend on its seed only, not on R or its neighbours
(tested bit for bit): the packed length M is the most any run has, padded
(:func:`rl_lab.batched.numerics.padded_length`) so that the zero-weight padding a
neighbour causes comes in whole blocks.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rl_lab.batched.numerics import padded_length
from rl_lab.kit.on_policy import OnPolicyAgent, evaluate_actions, normalized, weighted_mean
from rl_lab.kit.returns import discounted_returns

# the rollout entries a carried tail keeps (next_obs and terminated are not needed: no bootstrap, and
# a carried cell is never an episode end)
CARRIED = ("obs", "action", "reward", "ended", "valid")


def episode_cells(valid_RTE: np.ndarray, ended_RTE: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(finished, open)``: the transition cells whose episode ends in the grid at a real end
    (terminated or truncated), and those whose episode has not ended by the grid's last step
    (the tails to carry over). Cells before a non-transition end (a cut episode) are neither.

    >>> valid = np.array([[[True], [True], [False], [True], [True], [False], [True]]])
    >>> ended = np.array([[[False], [True], [True], [False], [False], [True], [False]]])
    >>> fin, tail = episode_cells(valid, ended)
    >>> fin[0, :, 0].astype(int).tolist(), tail[0, :, 0].astype(int).tolist()
    ([1, 1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 1])
    """
    R, T, E = valid_RTE.shape
    at_end = np.where(ended_RTE, np.arange(T)[None, :, None], T)
    next_end = np.minimum.accumulate(at_end[:, ::-1], axis=1)[:, ::-1]  # first end at or after t (T: none)
    real_end = np.concatenate([valid_RTE & ended_RTE, np.zeros((R, 1, E), bool)], axis=1)
    finished = valid_RTE & np.take_along_axis(real_end, next_end, axis=1)
    return finished, valid_RTE & (next_end == T)


def reinforce_loss(net, obs, action, ret, w, ent_coef=0.0, *, baseline: bool, normalize: bool,
                   vf_coef: float) -> torch.Tensor:
    """The REINFORCE loss on each run's learnable cells (``w``: 1 for a cell of a finished
    episode, 0 for padding). The batch is every argument's last axis (``obs``: second to
    last): ``(R, B)`` arguments give the ``(R,)`` losses, ``(B,)`` one run's."""
    logp, entropy_B, value = evaluate_actions(net, obs, action)
    n = w.sum(-1).clamp(min=1.0)
    psi = ret - value.detach() if baseline else ret
    if normalize:  # (x - mean) / (std + 1e-8), std with Bessel's correction
        psi = normalized(psi, w, n)
    loss = -weighted_mean(psi * logp, w, n)
    if baseline:
        loss = loss + vf_coef * weighted_mean((ret - value) ** 2, w, n)
    return loss - ent_coef * weighted_mean(entropy_B, w, n)


class REINFORCE(OnPolicyAgent):
    """Monte-Carlo policy gradient over whole episodes, with a categorical policy (Discrete
    actions) or a diagonal Gaussian one (Box); see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.carry = self._padding(0)

    def _padding(self, length: int) -> dict[str, np.ndarray]:
        """``length`` non-transition cells per column, in the carry's layout."""
        R, E, O = self.num_runs, self.envs_per_run, self.n_obs
        return {"obs": np.zeros((R, length, E, O), np.float32),
                "action": np.zeros((R, length, E, *self.action_shape), self.action_dtype),
                "reward": np.zeros((R, length, E)), "ended": np.ones((R, length, E), bool),
                "valid": np.zeros((R, length, E), bool)}

    def episodes(self) -> dict[str, np.ndarray]:
        """The carried tails, then the rollout: ``(R, L + T, E, ...)`` in time order."""
        return {k: np.concatenate([self.carry[k], self.rollout.data[k]], axis=1) for k in CARRIED}

    def batch(self) -> tuple[dict[str, torch.Tensor], dict[str, np.ndarray]]:
        """The learnable cells of every run packed to ``(R, M, ...)`` tensors (``obs``,
        ``action``, ``ret``, weight ``w``), and the new carry (the open tails)."""
        grid = self.episodes()
        finished, tail = episode_cells(grid["valid"], grid["ended"])
        ret = discounted_returns(torch.as_tensor(grid["reward"], dtype=torch.float32),
                                 torch.as_tensor(grid["ended"]), self.config.gamma).numpy()
        R = self.num_runs
        learn = finished.reshape(R, -1)
        M = max(int(learn.sum(axis=1).max()), 1)
        order = np.argsort(~learn, axis=1, kind="stable")[:, :M]  # each run's learnable cells first, in time order
        size = padded_length(M)

        def pick(x: np.ndarray) -> torch.Tensor:
            x = x.reshape(R, -1, *x.shape[3:])
            idx = order.reshape(R, M, *([1] * (x.ndim - 2)))
            out = np.zeros((R, size, *x.shape[2:]), x.dtype)
            out[:, :M] = np.take_along_axis(x, idx, axis=1)
            return torch.as_tensor(out, device=self.device)

        out = {"obs": pick(grid["obs"]), "action": pick(grid["action"]), "ret": pick(ret),
               "w": pick(finished.astype(np.float32))}
        L = int(tail.sum(axis=1).max())  # tails are contiguous at the columns' ends: the last L cells hold them
        carry = {k: v[:, v.shape[1] - L:].copy() for k, v in grid.items()}
        drop = ~tail[:, tail.shape[1] - L:]
        for k, pad in self._padding(L).items():
            carry[k][drop] = pad[drop]
        return out, carry

    def update(self) -> None:
        cfg = self.config
        b, self.carry = self.batch()

        def loss(net, *args):
            return reinforce_loss(net, *args, baseline=cfg.baseline, normalize=cfg.normalize_returns,
                                  vf_coef=cfg.vf_coef)

        step_R = (b["w"].sum(dim=1) > 0).cpu().numpy()  # a run with no finished episode takes no step
        self.gradient_step(loss, (b["obs"], b["action"], b["ret"], b["w"], self.per_run("ent_coef")), step_R,
                           self.scheduled("lr"))

    # ------------------------------------------------------------ state
    def checkpoint_state(self) -> dict[str, Any]:
        """The base class's (weights, Adam, streams, rollout) plus the carried episode tails."""
        return {**super().checkpoint_state(), "carry": {k: v.copy() for k, v in self.carry.items()}}

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        super().load_checkpoint_state(state)
        self.carry = {k: np.array(state["carry"][k]) for k in CARRIED}
