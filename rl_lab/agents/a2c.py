"""A2C, the synchronous advantage actor-critic (Mnih et al. 2016, "Asynchronous Methods for
Deep Reinforcement Learning", https://arxiv.org/abs/1602.01783), for all runs at once, with
Stable-Baselines3's A2C as the reference for its defaults.

The overview ("Reinforcement Learning: An Evolution from Games to Real-World
Impact") writes the actor-critic step as ``delta_t = r + gamma V(s') - V(s)``,
an actor step ``alpha_a delta grad log pi(a|s)`` and a critic step
``alpha_c delta grad V(s)``. Here, as in SB3, the two steps are one gradient
step on

    L = -mean A log pi(a|s) + vf_coef mean (V(s) - G)^2 - ent_coef mean H(pi)

per rollout of ``n_steps`` vector steps, where ``G`` is the n-step return to
the rollout's end (``gae_lambda = 1``, the default) or GAE's target
(``gae_lambda < 1``), and ``A = G - V(s)`` (the TD error when ``n_steps = 1``).
The actor's step size is ``lr`` and the critic's ``vf_coef`` times it: one
loss, one optimizer, as SB3. The optimizer is RMSprop (SB3's A2C:
``alpha=0.99, eps=1e-5``, as ``torch.optim.RMSprop`` computes it, per run) or
Adam (``agent.optimizer=adam``).

The policy is categorical over a ``Discrete`` space and, over a ``Box``, a
diagonal Gaussian with a learned state-independent log-std, ``log pi`` being
that of the unclipped sample (the runner clips what it steps the env with;
:mod:`rl_lab.kit.on_policy`), as SB3's A2C on Box actions.
"""

from __future__ import annotations

from typing import Any

import torch

from rl_lab.kit.on_policy import OnPolicyAgent, evaluate_actions, normalized, weighted_mean
from rl_lab.kit.returns import gae
from rl_lab.kit.optim import RMSprop


def a2c_loss(net, obs, action, adv, ret, w, ent_coef=0.0, *, normalize: bool, vf_coef: float) -> torch.Tensor:
    """The A2C loss on each run's rollout (``w``: 1 for a transition, 0 for padding); the batch
    is every argument's last axis: ``(R, B)`` arguments give the ``(R,)`` losses, ``(B,)`` one run's."""
    logp, entropy_B, value = evaluate_actions(net, obs, action)
    n = w.sum(-1).clamp(min=1.0)
    if normalize:
        adv = normalized(adv, w, n)
    policy_loss = weighted_mean(-adv.detach() * logp, w, n)
    value_loss = weighted_mean((ret - value) ** 2, w, n)
    entropy = weighted_mean(entropy_B, w, n)
    return policy_loss + vf_coef * value_loss - ent_coef * entropy


class A2C(OnPolicyAgent):
    """Advantage actor-critic over a categorical policy (Discrete actions) or a diagonal Gaussian
    one (Box); see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        cfg = self.config
        self.rmsprop = (RMSprop(self.params, grads=self.grads, lr=cfg.lr, alpha=cfg.rms_alpha, eps=cfg.rms_eps)
                        if cfg.optimizer == "rmsprop" else None)

    def update(self) -> None:
        cfg = self.config
        ro = self.rollout_tensors()
        R, M = ro["reward"].shape
        grid = lambda x: x.reshape(R, cfg.n_steps, self.envs_per_run)  # noqa: E731
        adv, ret = gae(grid(ro["reward"].float()), grid(ro["value"]), grid(ro["next_value"]), grid(ro["terminated"]),
                       grid(ro["ended"]), gamma=cfg.gamma, lam=cfg.gae_lambda)
        w = ro["valid"].float()

        def loss(net, *args):
            return a2c_loss(net, *args, normalize=cfg.normalize_advantage, vf_coef=cfg.vf_coef)

        args = (ro["obs"], ro["action"], adv.reshape(R, M), ret.reshape(R, M), w, self.per_run("ent_coef"))
        step_R, lr_R = (w.sum(dim=1) > 0).cpu().numpy(), self.scheduled("lr")
        self.gradient_step(loss, args, step_R, lr_R, optimizer=self.rmsprop)

    def state_dict(self) -> dict[str, Any]:
        out = super().state_dict()
        if self.rmsprop is not None:
            out |= self.net.batch_state_dict(self.rmsprop.square_avg, "rms_v.")
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if self.rmsprop is not None:
            loaded = self.net.flat_from_state(state, "rms_v.")
            if loaded is not None:
                self.rmsprop.square_avg.copy_(loaded)
