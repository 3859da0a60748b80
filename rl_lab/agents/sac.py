"""SAC: soft actor-critic with twin critics and automatic entropy tuning, all runs batched.

Haarnoja, Zhou, Hartikainen, Tucker, Ha, Tan, Kumar, Zhu, Gupta, Abbeel and Levine 2018,
"Soft Actor-Critic Algorithms and Applications" (https://arxiv.org/abs/1812.05905), as
Stable-Baselines3's ``sac.py`` trains it (its defaults are SACConfig's). Per gradient step,
on a minibatch (s, a, r, s', d) of each run's replay:

    y       = r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a' | s')),  a' ~ pi(. | s')
    L_Q     = 1/2 sum_i mean (Q_i(s, a) - y)^2
    L_pi    = mean (alpha log pi(a~ | s) - min_i Q_i(s, a~)),                  a~ ~ pi(. | s)
    L_alpha = -mean log alpha (log pi(a~ | s) + H_target),   H_target = -dim(A)

(with ``agent.n_step`` = n, r an n-step return and gamma its gamma^m: rl_lab/kit/replay.py), with
pi the tanh-squashed Gaussian (:mod:`rl_lab.kit.distributions`), the critics stepped
before the actor, alpha and the targets Q'_i <- (1 - tau) Q'_i + tau Q_i after them, and the
alpha of every loss the one from before this step's update (SB3's order).

With ``agent.use_sde`` the policy explores by gSDE (Raffin et al. 2021, SB3's ``use_sde``;
:mod:`rl_lab.kit.distributions`): ``u = mean + latent @ M``, each env's exploration matrix M
redrawn at the start of every round of ``train_freq`` vector steps (and every
``sde_sample_freq`` steps within it, if > 0), and every gradient step one new M per run,
shared by its minibatch's s and s', its log-probability that of N(mean, sigma(latent)).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from rl_lab.agents.networks import build_network
from rl_lab.batched.stacked import StackedModule
from rl_lab.config import SACConfig
from rl_lab.kit.critics import Critics
from rl_lab.kit.distributions import (ExplorationMatrices, StateDependentActor, clamped_log_std, squashed_gaussian,
                                      squashed_sde)
from rl_lab.kit.off_policy import OffPolicyAgent
from rl_lab.kit.optim import Adam
from rl_lab.kit.target import polyak_


class SAC(OffPolicyAgent):
    """SAC for Box actions (see the module docstring); ``agent=sac``."""

    action_spaces = ("box",)
    n_streams = 4  # the actor's weights, the critics' weights, the policy's noise in acting and in updates

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        cfg: SACConfig = self.config
        O, A, R = self.n_obs, self.n_actions, self.num_runs
        critic_spec = cfg.critic_network if cfg.critic_network is not None else cfg.network
        self.sde = cfg.use_sde
        actor = build_network(cfg.network, n_inputs=O, n_outputs=A if self.sde else 2 * A)
        if self.sde:
            actor = StateDependentActor(actor, log_std_init=cfg.log_std_init, clip_mean=cfg.clip_mean)
        self.actor = StackedModule(module=actor, num_runs=R, device=self.device)
        self.critics = StackedModule(
            module=Critics(lambda: build_network(critic_spec, n_inputs=O + A, n_outputs=1, key="agent.critic_network"),
                           n=cfg.n_critics), num_runs=R, device=self.device)
        self.actor_p = self.actor.init_flat(self.stream(0))
        self.critic_p = self.critics.init_flat(self.stream(1))
        self.target_p = self.critic_p.clone()
        self.actor_opt = Adam(self.actor_p, lr=cfg.lr, clock=self.clock, net=self.actor)
        self.critic_opt = Adam(self.critic_p, lr=cfg.lr, clock=self.clock, net=self.critics)
        self.auto_alpha = cfg.ent_coef == "auto"
        alpha0 = cfg.ent_coef_init if self.auto_alpha else float(cfg.ent_coef)
        self.log_alpha = torch.full((R, 1), math.log(alpha0), device=self.device)
        self.alpha_opt = Adam(self.log_alpha, lr=cfg.lr, clock=self.clock)
        self.target_entropy = -float(A) if cfg.target_entropy is None else float(cfg.target_entropy)
        self.views = {name: net.views(p) for name, net, p in
                      (("actor", self.actor, self.actor_p), ("critic", self.critics, self.critic_p),
                       ("target", self.critics, self.target_p))}  # in-place updates keep views valid
        E = self.envs_per_run
        if self.sde:  # E L A normals per redraw of the acting matrices, L A per update (one matrix for s and s')
            L = actor.latent_dim
            self._act_z = ExplorationMatrices(self.normals(2, E * L * A), (R, E, L, A), device=self.device)
            self._update_z = self.normals(3, L * A)
        else:  # E A normals per act (every env of a run), 2 B A per update (s and s')
            self._act_z = self.normals(2, E * A)
            self._update_z = self.normals(3, 2 * cfg.batch_size * A)

    # ------------------------------------------------------------ the policy
    def _policy(self, out: Any, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions in (-1, 1) and their log-probabilities from the actor's ``[mean, log_std]`` and
        standard normals ``z`` (R, B, A), or (gSDE) its ``(mean, latent, log_std)`` and the weight
        noise ``z`` (R, L, A) of one exploration matrix ``exp(log_std) z`` per run."""
        if self.sde:
            mean, latent, log_std = out
            return squashed_sde(mean, log_std, latent, log_std.exp() * z)
        mean, log_std = out.split(self.n_actions, dim=-1)
        return squashed_gaussian(mean, clamped_log_std(log_std), z)

    def policy_action(self, obs_RBO: torch.Tensor, epsilon_R: np.ndarray) -> torch.Tensor:
        out = self.actor.run_forward(self.views["actor"], obs_RBO)
        if not self.sde:
            return self._policy(out, self.tensor(self._act_z.next()).reshape(*obs_RBO.shape[:2], self.n_actions))[0]
        k, freq = self.vector_steps % self.config.train_freq, self.config.sde_sample_freq  # k: step of the round
        if k == 0 or (freq > 0 and k % freq == 0):
            self._act_z.resample(out[2])
        return torch.tanh(out[0] + self._act_z.noise(out[1]))

    def greedy_action(self, obs_RBO: torch.Tensor) -> torch.Tensor:
        out = self.actor.run_forward(self.views["actor"], obs_RBO)
        return torch.tanh(out[0] if self.sde else out[..., : self.n_actions])

    def _min_q(self, which: str, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.critics.run_forward(self.views[which], torch.cat([obs, action], dim=-1)).min(dim=-1).values

    # ------------------------------------------------------------ the update
    def update(self, b: dict[str, torch.Tensor], active_R: np.ndarray) -> dict[str, torch.Tensor]:
        cfg = self.config
        z = self.tensor(self._update_z.next())
        z = [z.reshape(self.num_runs, -1, self.n_actions)] * 2 if self.sde else \
            z.reshape(self.num_runs, 2, cfg.batch_size, self.n_actions).unbind(1)
        alpha = self.log_alpha.exp()  # (R, 1): this step's alpha, before its own update
        with torch.no_grad():
            next_a, next_logp = self._policy(self.actor.run_forward(self.views["actor"], b["next_obs"]), z[1])
            soft_q = self._min_q("target", b["next_obs"], next_a) - alpha * next_logp
            y = b["reward"] + (1.0 - b["terminated"]) * b["discount"] * soft_q

        def critic_loss(q_net, x, y):
            return 0.5 * (q_net(x) - y.unsqueeze(-1)).square().mean(dim=1).sum(dim=-1)

        critic = self.critic_opt.minimize(critic_loss, torch.cat([b["obs"], b["action"]], dim=-1), y, mask_R=active_R)

        def actor_loss(actor_net, obs, z):
            a, logp = self._policy(actor_net(obs), z)
            return {"loss": (alpha * logp - self._min_q("critic", obs, a)).mean(dim=1), "logp": logp.mean(dim=1)}

        actor = self.actor_opt.minimize(actor_loss, b["obs"], z[0], mask_R=active_R)
        if self.auto_alpha:  # d L_alpha / d log alpha = -(mean log pi + H_target)
            self.alpha_opt.grads.copy_(-(actor["logp"] + self.target_entropy).unsqueeze(1))
            self.alpha_opt.step(active_R & np.isfinite(actor["logp"].cpu().numpy()))
        if (self.gradient_steps + 1) % cfg.target_update_interval == 0:
            polyak_(self.target_p, self.critic_p, cfg.tau, mask_R=torch.as_tensor(active_R, device=self.device))
        return {"critic_loss": critic["loss"], "actor_loss": actor["loss"], "entropy": -actor["logp"],
                "alpha": alpha.squeeze(1)}

    # ------------------------------------------------------------ state
    def tensors(self) -> dict[str, Any]:
        return {"actor": self.actor_p, "critic": self.critic_p, "critic_target": self.target_p,
                "log_alpha": self.log_alpha, "actor_adam": self.actor_opt, "critic_adam": self.critic_opt,
                "alpha_adam": self.alpha_opt, "update_noise": self._update_z,
                **({"exploration_matrices": self._act_z.matrices, "act_noise": self._act_z.streams} if self.sde
                   else {"act_noise": self._act_z})}

    def torch_state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Run k's actor as a plain module ``state_dict`` (``torch.load(weights_only=True)``)."""
        return self.actor.run_state_dict(self.actor_p, k)
