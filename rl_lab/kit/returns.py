"""Returns and advantages of a rollout, for every run and env at once.

A rollout is a ``(R, T, E)`` grid: R runs, T vector steps, E envs per run.
Each cell is one step of one env with its reward, whether the episode
*terminated* there (a terminal state: no bootstrap), whether it *ended* there
(terminated or truncated by a time limit: the recursion stops), and the value
of the observation after it, ``V(s'_t)``. Gymnasium's vector envs return the
final observation at the step an episode ends (the reset one comes a step
later), so ``V(s'_t)`` of a truncated step is the value of its final state,
and a time limit bootstraps from it while a termination does not, as
Stable-Baselines3 and CleanRL handle truncation. A cell that is not a
transition (an autoreset step, a run past its budget) is marked ended, with
reward and values 0: it cuts the recursion and carries no weight.

The overview ("Reinforcement Learning: An Evolution from Games to Real-World
Impact") gives the Monte-Carlo return ``G_t = sum_k gamma^(k-t) R_(k+1)``
(REINFORCE) and the TD error ``delta_t = r + gamma V(s') - V(s)``
(actor-critic); GAE is Schulman et al. 2016, "High-Dimensional Continuous
Control Using Generalized Advantage Estimation" (https://arxiv.org/abs/1506.02438).
"""

from __future__ import annotations

import torch


def discounted_returns(reward_RTE: torch.Tensor, ended_RTE: torch.Tensor, gamma: float,
                       bootstrap_RTE: torch.Tensor | None = None) -> torch.Tensor:
    """``G_t = r_t + gamma G_(t+1)`` within each episode (``ended_t`` stops the sum).

    ``bootstrap_RTE``: a value added at ended cells whose episode was cut, not
    finished (``gamma V(s')`` at a truncation or at the end of the rollout);
    None: episodes are whole (REINFORCE).

    >>> r = torch.tensor([[[1.0], [1.0], [1.0], [1.0]]])
    >>> end = torch.tensor([[[False], [True], [False], [True]]])
    >>> discounted_returns(r, end, 0.5)[0, :, 0].tolist()
    [1.5, 1.0, 1.5, 1.0]
    """
    out = torch.zeros_like(reward_RTE)
    running = torch.zeros_like(reward_RTE[:, 0])
    for t in reversed(range(reward_RTE.shape[1])):  # a loop over time: each step is batched over R x E
        running = reward_RTE[:, t] + gamma * running * (~ended_RTE[:, t])
        if bootstrap_RTE is not None:
            running = running + bootstrap_RTE[:, t]
        out[:, t] = running
    return out


def gae(reward_RTE: torch.Tensor, value_RTE: torch.Tensor, next_value_RTE: torch.Tensor,
        terminated_RTE: torch.Tensor, ended_RTE: torch.Tensor, *, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and their value targets (advantage + V(s)).

    ``delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)`` and
    ``A_t = delta_t + gamma lam (1 - ended_t) A_(t+1)``, with ``A`` past the
    rollout's last step 0: the last step bootstraps through ``V(s'_t)`` only.
    ``lam = 1`` gives the Monte-Carlo advantage with a bootstrapped tail, ``lam = 0``
    the one-step TD error.

    >>> r = torch.ones(1, 3, 1); v = torch.zeros(1, 3, 1); nv = torch.full((1, 3, 1), 2.0)
    >>> term = torch.tensor([[[False], [True], [False]]]); end = term.clone()
    >>> adv, target = gae(r, v, nv, term, end, gamma=0.5, lam=1.0)
    >>> adv[0, :, 0].tolist()
    [2.5, 1.0, 2.0]
    """
    delta = reward_RTE + gamma * next_value_RTE * (~terminated_RTE) - value_RTE
    adv = torch.zeros_like(reward_RTE)
    running = torch.zeros_like(reward_RTE[:, 0])
    for t in reversed(range(reward_RTE.shape[1])):
        running = delta[:, t] + gamma * lam * running * (~ended_RTE[:, t])
        adv[:, t] = running
    return adv, adv + value_RTE


def n_step_targets(reward_RTE: torch.Tensor, next_value_RTE: torch.Tensor, terminated_RTE: torch.Tensor,
                   ended_RTE: torch.Tensor, *, gamma: float) -> torch.Tensor:
    """The n-step return of each cell to the rollout's end (A2C's target, n = T - t):
    ``r_t + gamma r_(t+1) + ... + gamma^k V(s'_(t+k))``, cut at an episode end, where a
    truncation (or the rollout's last step) bootstraps from ``V(s')`` and a termination not.

    >>> r = torch.ones(1, 3, 1); nv = torch.full((1, 3, 1), 10.0)
    >>> term = torch.zeros(1, 3, 1, dtype=torch.bool); end = term.clone(); end[0, 1, 0] = True
    >>> n_step_targets(r, nv, term, end, gamma=0.5)[0, :, 0].tolist()
    [4.0, 6.0, 6.0]
    """
    # bootstrap where the sum stops without a terminal state: an ended, not terminated cell, and the last step
    cut_RTE = ended_RTE & ~terminated_RTE
    cut_RTE[:, -1] |= ~ended_RTE[:, -1]
    bootstrap = gamma * next_value_RTE * cut_RTE
    ended_or_last = ended_RTE.clone()
    ended_or_last[:, -1] = True
    return discounted_returns(reward_RTE, ended_or_last, gamma, bootstrap_RTE=bootstrap)
