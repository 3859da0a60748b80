"""What the policy-gradient agents share: an actor-critic of any torch modules, stacked over
the runs, acting by sampling its policy, and a rollout buffer of every run's envs.

The actor maps an observation to action logits (a categorical policy over a
``Discrete`` space), the critic to a value; each is a module built from
``agent.network`` (a Hydra ``_target_``, :func:`rl_lab.agents.networks.build_network`)
with the sizes filled in, and both live in one :class:`ActorCritic` whose R
copies are one :class:`~rl_lab.agents.stacked.StackedModule` (one flat
``(R, P)`` tensor, one per-run Adam).

**Acting.** Run k samples its action from its own stream: one uniform ``u``
per call, and the action is the first index whose cumulative probability
exceeds ``u`` (inverse-CDF sampling), so a run's actions depend only on its
seed. ``greedy`` plays the most probable action. The epsilon schedule does not
apply: these agents explore through their policy (``uses_epsilon = False``;
the runner records no epsilon for them).

**The rollout.** The runner hands over env e of every run, e = 0..E-1, one
call each per vector step (:mod:`rl_lab.runner`); the buffer is a
``(R, T, E)`` grid of those calls, filled for ``n_steps`` vector steps, then
the subclass's :meth:`PolicyAgent.update` runs on the whole grid and the
buffer starts again. A cell that is not a transition (an autoreset step, a run
past its budget or stopped learning) is kept with weight 0 and cuts the return
recursions (:mod:`rl_lab.agents.returns`).

**Initialisation** is orthogonal, as Stable-Baselines3's policies
(``ortho_init``): each ``nn.Linear`` weight ``gain * Q`` from the QR
decomposition of a normal matrix (Saxe et al. 2014, as
``torch.nn.init.orthogonal_``), drawn from the run's own generator, biases 0,
gain sqrt(2) in the trunks, 0.01 for the actor's output and 1 for the
critic's; with ``agent.ortho_init=false`` PyTorch's defaults, from the same
generator (:meth:`StackedModule.init_flat`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from rl_lab.agents.base import Agent, Transitions, UniformStreams, require_discrete
from rl_lab.agents.networks import build_network
from rl_lab.agents.stacked import StackedAdam, StackedModule, clip_grad_norm_, resolve_device


class ActorCritic(nn.Module):
    """One run's policy and value: ``forward(x) -> (logits (B, A), value (B,))``."""

    def __init__(self, actor: nn.Module, critic: nn.Module):
        super().__init__()
        self.actor, self.critic = actor, critic

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.actor(x), self.critic(x).squeeze(-1)


def orthogonal(rng: np.random.Generator, shape: tuple[int, int], gain: float) -> np.ndarray:
    """``gain * Q`` of a normal matrix's QR decomposition, signs fixed by R's diagonal
    (the recipe of ``torch.nn.init.orthogonal_``), from ``rng``."""
    rows, cols = shape
    a = rng.normal(size=(max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q *= np.sign(np.diag(r))
    return gain * (q if rows >= cols else q.T)[:rows, :cols]


class PolicyAgent(Agent):
    """Base of ``reinforce``, ``a2c`` and ``ppo`` (see the module docstring); subclasses
    implement :meth:`update` on the filled rollout."""

    uses_epsilon = False  # the runner passes no schedule's epsilon: the policy explores
    wants_envs_per_run = True  # the rollout grid has one column per env of a run

    def __init__(self, *, envs_per_run: int = 1, **kwargs: Any):
        super().__init__(**kwargs)
        cfg = self.config
        self.n_actions = require_discrete(self.action_space, cfg.name)
        self.n_obs = int(np.prod(self.observation_space.shape))
        self.envs_per_run = envs_per_run
        self.device = resolve_device(cfg.device)
        template = ActorCritic(build_network(cfg.network, n_inputs=self.n_obs, n_outputs=self.n_actions),
                               build_network(cfg.network, n_inputs=self.n_obs, n_outputs=1))
        self.net = StackedModule(module=template, num_runs=self.num_runs, device=self.device)
        # independent child streams per run: weights, actions, minibatch shuffling
        children = [rng.spawn(3) for rng in self.rngs]
        self.params = self._init_params([ch[0] for ch in children])
        self.grads, self.exp_avg, self.exp_avg_sq = (self.net.zeros() for _ in range(3))
        self.adam_steps = torch.zeros(self.num_runs, device=self.device)
        self.adam = StackedAdam(params=self.params, grads=self.grads, exp_avg=self.exp_avg, exp_avg_sq=self.exp_avg_sq,
                                steps=self.adam_steps, offsets=self.net.offsets, eps=cfg.adam_eps)
        self._act_u = UniformStreams([ch[1] for ch in children], per_step=1)
        # one uniform per rollout cell per epoch; their argsort is the epoch's order
        self._shuffle_u = UniformStreams([ch[2] for ch in children], per_step=cfg.n_steps * envs_per_run, block=64)
        self.env_steps_R = np.zeros(self.num_runs, dtype=np.int64)  # transitions learned from (the schedules' n)
        self.updates = 0
        self._new_rollout()

    # ------------------------------------------------------------ set-up
    def _init_params(self, rngs: list[np.random.Generator]) -> torch.Tensor:
        flat = self.net.init_flat(rngs)
        if not self.config.ortho_init:
            return flat
        out = flat.detach().cpu().numpy().astype(np.float64)
        linears = {name: m for name, m in self.net.module.named_modules() if isinstance(m, nn.Linear)}
        last = {part: [n for n in linears if n.startswith(part + ".")][-1] for part in ("actor", "critic")}
        gains = {n: 0.01 if n == last["actor"] else 1.0 if n == last["critic"] else np.sqrt(2) for n in linears}
        cols = {n: (a, b) for n, a, b in zip(self.net.names, self.net.offsets[:-1], self.net.offsets[1:])}
        for k, rng in enumerate(rngs):
            rng = np.random.default_rng(rng.integers(2**63))  # a child of the init stream: init_flat's draws stay
            for name, layer in linears.items():
                a, b = cols[f"{name}.weight"]
                w = orthogonal(rng, tuple(layer.weight.shape), gains[name])  # (out, in), stored (in, out)
                out[k, a:b] = w.T.reshape(-1)
                a, b = cols[f"{name}.bias"]
                out[k, a:b] = 0.0
        return torch.as_tensor(out, dtype=flat.dtype, device=self.device)

    def _new_rollout(self) -> None:
        R, T, E, O = self.num_runs, self.config.n_steps, self.envs_per_run, self.n_obs
        self.buf = {"obs": np.zeros((R, T, E, O), np.float32), "next_obs": np.zeros((R, T, E, O), np.float32),
                    "action": np.zeros((R, T, E), np.int64), "reward": np.zeros((R, T, E)),
                    "terminated": np.zeros((R, T, E), bool), "ended": np.ones((R, T, E), bool),
                    "valid": np.zeros((R, T, E), bool)}
        self.t = self.e = 0

    # ------------------------------------------------------------ acting
    def _logits(self, obs_RO: np.ndarray) -> torch.Tensor:
        x = torch.as_tensor(np.array(obs_RO, dtype=np.float32).reshape(self.num_runs, -1, self.n_obs), device=self.device)
        with torch.no_grad():
            logits, _ = self.net.apply(self.params, x)
        return logits[:, 0]

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        probs_RA = torch.softmax(self._logits(obs_RO).double(), dim=-1).cpu().numpy()
        u_R = self._act_u.next()[:, 0]
        return np.minimum((probs_RA.cumsum(axis=1) <= u_R[:, None]).sum(axis=1), self.n_actions - 1)

    def greedy(self, obs_RO: np.ndarray) -> np.ndarray:
        return self._logits(obs_RO).argmax(dim=-1).cpu().numpy()

    # ------------------------------------------------------------ learning
    def learn(self, batch: Transitions) -> None:
        b, t, e, valid = self.buf, self.t, self.e, np.asarray(batch.mask_R, dtype=bool)
        b["obs"][:, t, e] = np.asarray(batch.obs_RO).reshape(self.num_runs, -1)
        b["next_obs"][:, t, e] = np.asarray(batch.next_obs_RO).reshape(self.num_runs, -1)
        b["action"][:, t, e] = batch.action_R
        b["reward"][:, t, e] = np.where(valid, batch.reward_R, 0.0)
        b["terminated"][:, t, e] = batch.terminated_R & valid
        b["ended"][:, t, e] = batch.terminated_R | batch.truncated_R | ~valid
        b["valid"][:, t, e] = valid
        self.env_steps_R += valid
        self.e += 1
        if self.e == self.envs_per_run:
            self.e, self.t = 0, self.t + 1
            if self.t == self.config.n_steps:
                if b["valid"].any():
                    self.update()
                    self.updates += 1
                self._new_rollout()

    def update(self) -> None:
        raise NotImplementedError

    def rollout_tensors(self) -> dict[str, torch.Tensor]:
        """The buffer as ``(R, T E, ...)`` tensors (time-major within a run), plus the
        values, next values and log-probabilities of the taken actions under the
        current (acting) parameters."""
        R = self.num_runs
        flat = {k: torch.as_tensor(v.reshape(R, -1, *v.shape[3:]), device=self.device) for k, v in self.buf.items()}
        with torch.no_grad():
            logits, value = self.net.apply(self.params, flat["obs"])
            _, next_value = self.net.apply(self.params, flat["next_obs"])
            logp = torch.log_softmax(logits, dim=-1).gather(-1, flat["action"].unsqueeze(-1)).squeeze(-1)
        valid = flat["valid"]
        flat.update(value=value * valid, next_value=next_value * valid, logp=logp)
        return flat

    def step_size(self, initial: float, final_fraction: float = 0.0) -> np.ndarray:
        """A linear decay from ``initial`` to ``initial * final_fraction`` over
        ``agent.decay_steps`` transitions of each run (Stable-Baselines3's linear_schedule
        on the progress remaining); constant when decay_steps is null."""
        if self.config.decay_steps is None:
            return np.full(self.num_runs, initial)
        remaining = np.clip(1.0 - self.env_steps_R / self.config.decay_steps, 0.0, 1.0)
        return initial * (final_fraction + (1.0 - final_fraction) * remaining)

    def gradient_step(self, loss_fn, args_R: tuple[torch.Tensor, ...], step_R: np.ndarray, lr_R: np.ndarray,
                      optimizer: Any = None) -> torch.Tensor:
        """Every run's loss, its own gradient, clipping, and its own optimizer step (Adam, or
        ``optimizer``) where ``step_R``; a run whose loss is not finite takes no step."""
        loss_R, _ = self.net.value_and_grad(self.params, loss_fn, *args_R, grad_RP=self.grads)
        if self.config.max_grad_norm is not None:
            clip_grad_norm_(self.net, self.grads, self.config.max_grad_norm)
        (optimizer or self.adam).step(step_R & np.isfinite(loss_R.detach().cpu().numpy()), lr_R)
        return loss_R

    def shuffled(self) -> np.ndarray:
        """(R, T E): a permutation of the rollout's cells per run (the argsort of that run's
        uniforms), for one epoch over shuffled minibatches."""
        return np.argsort(self._shuffle_u.next(), axis=1, kind="stable")

    # ------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The actor-critic of every run in its module layout (``actor.*``, ``critic.*``, run axis
        first; run k is an :class:`ActorCritic` state_dict), Adam's moments and steps, the
        counters, and the stream positions."""
        return {**self.net.batch_state_dict(self.params), **self.net.batch_state_dict(self.exp_avg, "adam_m."),
                **self.net.batch_state_dict(self.exp_avg_sq, "adam_v."),
                "adam_steps_R": self.adam_steps.detach().cpu().clone(), "env_steps_R": self.env_steps_R.copy(),
                "act_stream": self._act_u.state_dict(), "shuffle_stream": self._shuffle_u.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        params = self.net.flat_from_state(state)
        if params is None:
            raise ValueError(f"not a {self.config.name} state: needs the entries {', '.join(self.net.names)}")
        self.params.copy_(params)
        for prefix, buf in (("adam_m.", self.exp_avg), ("adam_v.", self.exp_avg_sq)):
            loaded = self.net.flat_from_state(state, prefix)
            if loaded is not None:
                buf.copy_(loaded)
        if "adam_steps_R" in state:
            self.adam_steps.copy_(torch.as_tensor(state["adam_steps_R"], dtype=self.adam_steps.dtype))
        if "env_steps_R" in state:
            self.env_steps_R[...] = np.asarray(state["env_steps_R"])
        if "act_stream" in state:
            self._act_u.load_state_dict(state["act_stream"])
        if "shuffle_stream" in state:
            self._shuffle_u.load_state_dict(state["shuffle_stream"])

    def checkpoint_state(self) -> dict[str, Any]:
        """:meth:`state_dict` plus the rollout in progress: a resumed run continues exactly."""
        return {**self.state_dict(), "rollout": {k: v.copy() for k, v in self.buf.items()},
                "rollout_pos": [self.t, self.e], "updates": self.updates}

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state)
        self.buf = {k: np.array(v) for k, v in state["rollout"].items()}
        self.t, self.e = (int(x) for x in state["rollout_pos"])
        self.updates = int(state["updates"])

    def torch_state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Run k as a plain :class:`ActorCritic` state_dict (``torch.load(weights_only=True)``)."""
        return self.net.run_state_dict(self.params, k)
