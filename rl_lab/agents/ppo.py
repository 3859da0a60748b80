"""PPO (Schulman et al. 2017, "Proximal Policy Optimization Algorithms",
https://arxiv.org/abs/1707.06347) for all runs at once, as Stable-Baselines3 and
CleanRL implement it.

Each rollout (``n_steps`` vector steps of every run's E envs,
:class:`~rl_lab.agents.policy.PolicyAgent`) gives GAE(lambda) advantages and
value targets (:func:`rl_lab.agents.returns.gae`: a time-limit truncation
bootstraps from the value of the final observation, a termination does not),
then ``n_epochs`` passes over the rollout in shuffled minibatches of
``batch_size`` cells per run. A minibatch's loss per run is

    L = -mean min(A r, A clip(r, 1 - c, 1 + c)) + vf_coef mean (V - G)^2 - ent_coef mean H(pi)

with r = pi(a|s) / pi_old(a|s), A normalised over the minibatch when
``normalize_advantage``, and the value loss optionally clipped around the
rollout's values (``clip_range_vf``). Step size and clip range decay linearly
to ``lr_end_fraction`` / ``clip_end_fraction`` of their start over
``decay_steps`` transitions (SB3's ``linear_schedule``). Every run has its own
gradient, clipping and Adam step (:mod:`rl_lab.agents.stacked`); a minibatch
cell that is not a transition has weight 0.
"""

from __future__ import annotations

import numpy as np
import torch

from rl_lab.agents.policy import PolicyAgent
from rl_lab.agents.returns import gae


def weighted_mean(x: torch.Tensor, w: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    return (x * w).sum() / n


def ppo_loss(net, obs, action, logp_old, adv, ret, value_old, w, clip, *, normalize: bool, clip_vf: float | None,
             vf_coef: float, ent_coef: float) -> torch.Tensor:
    """One run's PPO loss on one minibatch (``w``: 1 for a transition, 0 for padding)."""
    logits, value = net(obs)
    logp_all = torch.log_softmax(logits, dim=-1)
    logp = logp_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    n = w.sum().clamp(min=1.0)
    if normalize:  # SB3: (A - mean) / (std + 1e-8), std with Bessel's correction
        mean = weighted_mean(adv, w, n)
        std = torch.sqrt(((adv - mean) ** 2 * w).sum() / (n - 1.0).clamp(min=1.0))
        adv = (adv - mean) / (std + 1e-8)
    ratio = torch.exp(logp - logp_old)
    policy_loss = weighted_mean(torch.maximum(-adv * ratio, -adv * torch.clamp(ratio, 1.0 - clip, 1.0 + clip)), w, n)
    if clip_vf is not None:
        value = value_old + torch.clamp(value - value_old, -clip_vf, clip_vf)
    value_loss = weighted_mean((ret - value) ** 2, w, n)  # SB3's F.mse_loss(returns, values)
    entropy = weighted_mean(-(logp_all.exp() * logp_all).sum(-1), w, n)
    return policy_loss + vf_coef * value_loss - ent_coef * entropy


class PPO(PolicyAgent):
    """Clipped-surrogate PPO over a categorical policy; see the module docstring."""

    def update(self) -> None:
        cfg = self.config
        ro = self.rollout_tensors()
        R, M = ro["reward"].shape
        T, E = cfg.n_steps, self.envs_per_run
        grid = lambda x: x.reshape(R, T, E)  # noqa: E731 - the (R, T E) cells as the (R, T, E) grid
        adv, ret = gae(grid(ro["reward"].float()), grid(ro["value"]), grid(ro["next_value"]), grid(ro["terminated"]),
                       grid(ro["ended"]), gamma=cfg.gamma, lam=cfg.gae_lambda)
        adv, ret = adv.reshape(R, M), ret.reshape(R, M)
        w = ro["valid"].float()
        lr_R = self.step_size(cfg.lr, cfg.lr_end_fraction)
        clip_R = torch.as_tensor(self.step_size(cfg.clip_range, cfg.clip_end_fraction), dtype=torch.float32,
                                 device=self.device)
        # a run steps if it has transitions in the minibatch (a run that stopped learning has none)
        batch = min(cfg.batch_size, M)

        def loss(net, *args):
            return ppo_loss(net, *args, normalize=cfg.normalize_advantage, clip_vf=cfg.clip_range_vf,
                            vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef)

        for _ in range(cfg.n_epochs):
            order = torch.as_tensor(self.shuffled(), device=self.device)
            for start in range(0, M - batch + 1, batch):
                idx = order[:, start : start + batch]
                pick = lambda x: x.gather(1, idx if x.ndim == 2 else idx.unsqueeze(-1).expand(-1, -1, x.shape[-1]))  # noqa: E731
                args = (pick(ro["obs"]), pick(ro["action"]), pick(ro["logp"]), pick(adv), pick(ret), pick(ro["value"]),
                        pick(w), clip_R)
                step_R = (args[6].sum(dim=1) > 0).cpu().numpy()
                self.gradient_step(loss, args, step_R, lr_R)
