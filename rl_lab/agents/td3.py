"""TD3: twin delayed deep deterministic policy gradient, all runs batched; DDPG by flags.

Fujimoto, van Hoof and Meger 2018, "Addressing Function Approximation Error in Actor-Critic
Methods" (https://arxiv.org/abs/1802.09477), as Stable-Baselines3's ``td3.py`` trains it (its
defaults are TD3Config's). Per gradient step, on a minibatch (s, a, r, s', d) of each run's replay:

    a'   = clip(mu'(s') + clip(eps, -c, c), -1, 1),   eps ~ N(0, sigma^2)   (target smoothing)
    y    = r + gamma (1 - d) min_i Q'_i(s', a')                              (clipped double Q)
    L_Q  = sum_i mean (Q_i(s, a) - y)^2

(with ``agent.n_step`` = n, r an n-step return and gamma its gamma^m: rl_lab/kit/replay.py),
and every ``policy_delay``-th step (delayed updates) the actor's ``L_mu = -mean Q_0(s, mu(s))``,
then the Polyak step of the target actor and critics. The actor ``mu`` is ``tanh`` of its
network's outputs; it explores with Gaussian noise of std ``action_noise`` (SB3's
``NormalActionNoise``), clipped to [-1, 1]. DDPG (Lillicrap et al. 2016) is ``policy_delay=1,
target_policy_noise=0, n_critics=1``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rl_lab.agents.networks import build_network
from rl_lab.batched.stacked import StackedModule
from rl_lab.config import TD3Config
from rl_lab.kit.critics import Critics
from rl_lab.kit.off_policy import OffPolicyAgent
from rl_lab.kit.optim import Adam
from rl_lab.kit.target import polyak_


class TD3(OffPolicyAgent):
    """TD3 for Box actions (see the module docstring); ``agent=td3``."""

    action_spaces = ("box",)
    n_streams = 4  # the actor's weights, the critics' weights, the exploration noise, the smoothing noise

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        cfg: TD3Config = self.config
        O, A, R = self.n_obs, self.n_actions, self.num_runs
        critic_spec = cfg.critic_network if cfg.critic_network is not None else cfg.network
        self.actor = StackedModule(module=build_network(cfg.network, n_inputs=O, n_outputs=A), num_runs=R,
                                   device=self.device)
        self.critics = StackedModule(
            module=Critics(lambda: build_network(critic_spec, n_inputs=O + A, n_outputs=1, key="agent.critic_network"),
                           n=cfg.n_critics), num_runs=R, device=self.device)
        self.actor_p, self.critic_p = self.actor.init_flat(self.stream(0)), self.critics.init_flat(self.stream(1))
        self.actor_target_p, self.critic_target_p = self.actor_p.clone(), self.critic_p.clone()
        self.actor_opt = Adam(self.actor_p, lr=cfg.lr, clock=self.clock, net=self.actor)
        self.critic_opt = Adam(self.critic_p, lr=cfg.lr, clock=self.clock, net=self.critics)
        self.views = {name: net.views(p) for name, net, p in
                      (("actor", self.actor, self.actor_p), ("actor_target", self.actor, self.actor_target_p),
                       ("critic", self.critics, self.critic_p), ("critic_target", self.critics, self.critic_target_p))}
        self._act_z = self.normals(2, self.envs_per_run * A)
        self._smooth_z = self.normals(3, cfg.batch_size * A)

    def _mu(self, which: str, obs: torch.Tensor, net: Any = None) -> torch.Tensor:
        """The deterministic policy in [-1, 1]: tanh of the actor's outputs (``net``: its forward under autograd)."""
        return torch.tanh(net(obs) if net is not None else self.actor.run_forward(self.views[which], obs))

    def policy_action(self, obs_RBO: torch.Tensor, epsilon_R: np.ndarray) -> torch.Tensor:
        noise = self.tensor(self._act_z.next()).reshape(*obs_RBO.shape[:2], self.n_actions) * self.config.action_noise
        return (self._mu("actor", obs_RBO) + noise).clamp(-1.0, 1.0)

    def greedy_action(self, obs_RBO: torch.Tensor) -> torch.Tensor:
        return self._mu("actor", obs_RBO)

    def _q(self, which: str, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.critics.run_forward(self.views[which], torch.cat([obs, action], dim=-1))

    def update(self, b: dict[str, torch.Tensor], active_R: np.ndarray) -> dict[str, torch.Tensor]:
        cfg = self.config
        eps = self.tensor(self._smooth_z.next()).reshape(b["action"].shape) * cfg.target_policy_noise
        with torch.no_grad():
            smoothing = eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
            next_a = (self._mu("actor_target", b["next_obs"]) + smoothing).clamp(-1.0, 1.0)
            y = b["reward"] + (1.0 - b["terminated"]) * b["discount"] * self._q("critic_target", b["next_obs"], next_a).min(-1).values

        def critic_loss(q_net, x, y):
            return (q_net(x) - y.unsqueeze(-1)).square().mean(dim=1).sum(dim=-1)

        critic = self.critic_opt.minimize(critic_loss, torch.cat([b["obs"], b["action"]], dim=-1), y, mask_R=active_R)
        metrics = {"critic_loss": critic["loss"]}
        if (self.gradient_steps + 1) % cfg.policy_delay == 0:
            def actor_loss(actor_net, obs):
                return -self._q("critic", obs, self._mu("actor", obs, actor_net))[..., 0].mean(dim=1)

            metrics["actor_loss"] = self.actor_opt.minimize(actor_loss, b["obs"], mask_R=active_R)["loss"]
            mask = torch.as_tensor(active_R, device=self.device)
            polyak_(self.critic_target_p, self.critic_p, cfg.tau, mask_R=mask)
            polyak_(self.actor_target_p, self.actor_p, cfg.tau, mask_R=mask)
        return metrics

    def tensors(self) -> dict[str, Any]:
        return {"actor": self.actor_p, "critic": self.critic_p, "actor_target": self.actor_target_p,
                "critic_target": self.critic_target_p, "actor_adam": self.actor_opt, "critic_adam": self.critic_opt,
                "act_noise": self._act_z, "smoothing_noise": self._smooth_z}

    def torch_state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Run k's actor as a plain module ``state_dict`` (``torch.load(weights_only=True)``)."""
        return self.actor.run_state_dict(self.actor_p, k)
