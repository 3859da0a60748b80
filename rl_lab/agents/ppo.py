"""PPO (Schulman et al. 2017, "Proximal Policy Optimization Algorithms",
https://arxiv.org/abs/1707.06347) for all runs at once, as Stable-Baselines3 and
CleanRL implement it.

Each rollout (``n_steps`` vector steps of every run's E envs,
:class:`~rl_lab.kit.on_policy.OnPolicyAgent`) gives GAE(lambda) advantages and
value targets (:func:`rl_lab.kit.returns.gae`: a time-limit truncation
bootstraps from the value of the final observation, a termination does not),
then ``n_epochs`` passes over the rollout in shuffled minibatches of
``batch_size`` cells per run. A minibatch's loss per run is

    L = -mean min(A r, A clip(r, 1 - c, 1 + c)) + vf_coef mean (V - G)^2 - ent_coef mean H(pi)

with r = pi(a|s) / pi_old(a|s), A normalised over the minibatch when
``normalize_advantage``, and the value loss optionally clipped around the
rollout's values (``clip_range_vf``). Step size and clip range are each a number
or a schedule over the run's env steps (``agent.lr``, ``agent.clip_range``; SB3's
``linear_schedule`` is ``{name: linear, start: ..., end: 0.0, horizon: <steps>}``). With ``target_kl``, a
run whose approximate KL divergence from the rollout's policy,
mean((r - 1) - log r), passes 1.5 target_kl on a minibatch takes no step on it
and ends its update there (SB3's rule; CleanRL checks once per epoch). Every
run has its own gradient, clipping, Adam step and KL stop
(:mod:`rl_lab.batched.stacked`); a minibatch cell that is not a transition has
weight 0. The loss is written once for all runs: its arguments carry the run
axis, and it reduces over the batch axis only.

Each minibatch's step is one :class:`~rl_lab.kit.on_policy.MinibatchStep` over a
range of runs, so ``agent.workers`` processes can share it, each computing its
share of the runs on the same tensors in shared memory
(:mod:`rl_lab.batched.workers`; the default: the job's cores, 4 runs each at
least). The rollout, its returns, the shuffling and the target-KL bookkeeping
stay in this process, and the numbers do not depend on the split (tested).

The policy is categorical over a ``Discrete`` space and, over a ``Box``, a
diagonal Gaussian with a learned state-independent log-std (SB3's default for
Box actions): pi(a|s) is then the density of the unclipped sample the rollout
stores, the runner stepping the env with it clipped to the bounds
(:mod:`rl_lab.kit.on_policy`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rl_lab.kit.on_policy import MinibatchStep, OnPolicyAgent, evaluate_actions, normalized, weighted_mean
from rl_lab.batched.workers import SharedStep
from rl_lab.kit.returns import gae


def ppo_terms(net, obs, action, logp_old, adv, ret, value_old, w, clip, ent_coef=0.0, *, normalize: bool,
              clip_vf: float | None, vf_coef: float) -> dict[str, torch.Tensor]:
    """The PPO loss on one minibatch per run (``w``: 1 for a transition, 0 for padding), with its
    parts and the approximate KL divergence of the new policy from the rollout's. Every argument
    has the batch as its last axis (``obs``: second to last), ``clip`` and ``ent_coef`` one value per run:
    ``(R, B)`` arguments give ``(R,)`` terms, one per run, ``(B,)`` one run's."""
    logp, entropy_B, value = evaluate_actions(net, obs, action)
    n = w.sum(-1).clamp(min=1.0)
    if normalize:
        adv = normalized(adv, w, n)
    log_ratio = logp - logp_old
    ratio = torch.exp(log_ratio)
    c = clip.unsqueeze(-1)
    policy_loss = weighted_mean(torch.maximum(-adv * ratio, -adv * torch.clamp(ratio, 1.0 - c, 1.0 + c)), w, n)
    if clip_vf is not None:
        value = value_old + torch.clamp(value - value_old, -clip_vf, clip_vf)
    value_loss = weighted_mean((ret - value) ** 2, w, n)  # SB3's F.mse_loss(returns, values)
    entropy = weighted_mean(entropy_B, w, n)
    # Schulman's k3 estimator of KL(old || new), as SB3 and CleanRL: mean((r - 1) - log r)
    approx_kl = weighted_mean((ratio - 1.0) - log_ratio, w, n).detach()
    return {"loss": policy_loss + vf_coef * value_loss - ent_coef * entropy, "approx_kl": approx_kl}


def ppo_loss(net, *args, **kwargs) -> torch.Tensor:
    """:func:`ppo_terms`' loss alone."""
    return ppo_terms(net, *args, **kwargs)["loss"]


class PPO(OnPolicyAgent):
    """Clipped-surrogate PPO over a categorical policy (Discrete actions) or a diagonal Gaussian
    one (Box); see the module docstring. With ``agent.workers`` > 1 each minibatch's step is
    shared between processes by runs (:class:`~rl_lab.kit.on_policy.MinibatchStep`)."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        cfg = self.config
        self.kl_stops_R = np.zeros(self.num_runs, dtype=np.int64)  # updates each run ended early on target_kl
        self.learner = MinibatchStep(net=self.net, params=self.params, grads=self.grads, adam=self.adam,
                                     loss_fn=self._terms, max_grad_norm=cfg.max_grad_norm,
                                     veto=self._kl_passed if cfg.target_kl is not None else None,
                                     compiled=cfg.compile)
        self._loss_R = np.full(self.num_runs, np.nan)
        self.shared_step = SharedStep(self.learner, num_runs=self.num_runs, workers=self.workers, name="ppo",
                                      batch_size=min(cfg.batch_size, cfg.n_steps * self.envs_per_run))

    def _terms(self, net, *args):
        cfg = self.config
        return ppo_terms(net, *args, normalize=cfg.normalize_advantage, clip_vf=cfg.clip_range_vf, vf_coef=cfg.vf_coef)

    def _kl_passed(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        # SB3: a minibatch whose KL before its step passes 1.5 target_kl is not stepped on, and
        # the run's update ends there (its later minibatches and epochs are skipped)
        return terms["approx_kl"] > 1.5 * self.config.target_kl

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "kl_stops_R": self.kl_stops_R.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if "kl_stops_R" in state:
            self.kl_stops_R[...] = np.asarray(state["kl_stops_R"])

    def update(self) -> None:
        cfg = self.config
        ro = self.rollout_tensors()
        R, M = ro["reward"].shape
        T, E = cfg.n_steps, self.envs_per_run
        grid = lambda x: x.reshape(R, T, E)  # noqa: E731 - the (R, T E) cells as the (R, T, E) grid
        adv, ret = gae(grid(ro["reward"].float()), grid(ro["value"]), grid(ro["next_value"]), grid(ro["terminated"]),
                       grid(ro["ended"]), gamma=cfg.gamma, lam=cfg.gae_lambda)
        # ppo_terms' arguments in its order: the minibatch's cells, then the clip range and entropy weight per run
        sources = {"obs": ro["obs"], "action": ro["action"], "logp": ro["logp"], "adv": adv.reshape(R, M),
                   "ret": ret.reshape(R, M), "value": ro["value"], "w": ro["valid"].float()}
        clip = {key: self.per_run(key) for key in ("clip_range", "ent_coef")}
        batch = min(cfg.batch_size, M)
        if self.workers > 1 and self.shared_step.pool is None:  # shared copies first, then the helpers that see them
            self.learner.share(sources, clip)
        self.learner.load(sources, clip)
        lr_R = self.scheduled("lr")
        valid_RM = self.rollout.data["valid"].reshape(R, M)
        going_R = np.ones(R, dtype=bool)  # false once a run's KL passed 1.5 target_kl: its update ends there
        no_t = np.zeros(R)
        for _ in range(cfg.n_epochs):
            if not going_R.any():
                break
            order = self.shuffled()
            for start in range(0, M - batch + 1, batch):
                idx = order[:, start : start + batch]
                # a run steps if it has transitions in the minibatch (a run that stopped learning has none)
                step_R = going_R & np.take_along_axis(valid_RM, idx, axis=1).any(axis=1)
                self.shared_step(idx, step_R, lr_R, no_t, self._loss_R)
                if cfg.target_kl is not None:
                    stop_R = self.learner.stopped_R.numpy().copy()
                    going_R[stop_R] = False
                    self.kl_stops_R += stop_R

    def close(self) -> None:
        """Stops the update helpers (``agent.workers``); the agent still acts afterwards."""
        self.shared_step.close()
