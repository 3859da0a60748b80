"""The off-policy algorithm base: act, store every transition, and every ``train_freq`` vector
steps run ``gradient_steps`` updates on minibatches from the replay buffer.

An algorithm built on :class:`OffPolicyAgent` writes its networks in ``__init__``, its
exploring and greedy actions (:meth:`~OffPolicyAgent.policy_action`,
:meth:`~OffPolicyAgent.greedy_action`, in [-1, 1] units) and ``update(batch, active_R) ->
metrics``: Stable-Baselines3's ``OffPolicyAlgorithm`` and ``train()``, batched over runs.

What the base does, for Box action spaces:

* **Units.** The policy acts in [-1, 1]; the env gets ``low + (a + 1) (high - low) / 2``
  (SB3's ``unscale_action``) and the buffer keeps the policy's own ``a``.
* **Warm-up.** Until a run has ``learning_starts`` transitions it acts uniformly at random in
  the box (SB3's ``_sample_action``) and does not learn.
* **Streams.** Each run's generator is split into children (:meth:`OffPolicyAgent.stream`):
  the warm-up actions, the minibatch slots, and those the algorithm asks for. Every stream
  is drawn at every call for every run, learning or not, so a run's draws never depend on the
  other runs.
* **State.** ``state_dict`` holds the networks and optimizers the algorithm lists in
  :meth:`~OffPolicyAgent.tensors`, the counters and the streams; ``checkpoint_state`` adds
  the replay buffer, so a resumed run continues bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rl_lab.agents.base import Agent, NormalStreams, Transitions, UniformStreams
from rl_lab.agents.stacked import resolve_device
from rl_lab.config import ConfigError
from rl_lab.kit.replay import ReplayBuffer


class OffPolicyAgent(Agent):
    """Base of ``sac`` and ``td3`` (see the module docstring)."""

    action_spaces = ("box",)
    uses_epsilon = False  # the policy explores: no epsilon schedule
    wants_envs_per_run = True
    steps_all_envs = True  # act, greedy and learn take every env of a run at once: (R, E, ...) arrays
    max_threads = 1  # small batched products: one torch thread unless runner.threads says otherwise
    n_streams = 0  # the algorithm's own child streams per run (weights, noise), after the base's two

    @classmethod
    def memory_bytes(cls, *, config: Any, observation_space: Any, action_space: Any, num_runs: int,
                     envs_per_run: int, **kwargs: Any) -> int:
        return ReplayBuffer.nbytes(num_runs=num_runs, capacity=config.buffer_size, obs_shape=observation_space.shape,
                                   action_shape=action_space.shape)

    def __init__(self, *, envs_per_run: int = 1, **kwargs: Any):
        super().__init__(**kwargs)
        cfg = self.config
        space = self.action_space
        if len(space.shape) != 1 or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ConfigError(f"agent={cfg.name} needs a 1-d Box action space with finite bounds, got {space}")
        self.n_obs = int(np.prod(self.observation_space.shape))
        self.n_actions = int(space.shape[0])
        self.envs_per_run = envs_per_run
        self.device = resolve_device(cfg.device)
        self._low, self._high = (np.asarray(b, dtype=np.float64) for b in (space.low, space.high))
        self._children = [rng.spawn(2 + self.n_streams) for rng in self.rngs]
        E, A = envs_per_run, self.n_actions
        self._warmup_u = UniformStreams([c[0] for c in self._children], per_step=E * A, block=max(1, 4096 // (E * A)))
        self._slots_u = UniformStreams([c[1] for c in self._children], per_step=cfg.batch_size,
                                       block=max(1, 16384 // cfg.batch_size))
        self.replay = ReplayBuffer(num_runs=self.num_runs, capacity=cfg.buffer_size, obs_shape=(self.n_obs,),
                                   action_shape=(A,))
        self.env_steps_R = np.zeros(self.num_runs, dtype=np.int64)  # transitions stored, per run
        self.vector_steps = 0
        self.gradient_steps = 0
        self.metrics: dict[str, np.ndarray] = {}  # the last update's (R,) terms
        self._acted: tuple[np.ndarray, np.ndarray] | None = None  # (env actions, the policy's [-1, 1] actions)

    # ------------------------------------------------------------ streams and units
    def stream(self, i: int) -> list[np.random.Generator]:
        """Child generator ``i`` (< ``n_streams``) of every run: an algorithm's own stream."""
        return [c[2 + i] for c in self._children]

    def normals(self, i: int, per_step: int) -> NormalStreams:
        return NormalStreams(self.stream(i), per_step=per_step, block=max(1, 16384 // per_step))

    def to_env(self, a: np.ndarray) -> np.ndarray:
        """[-1, 1] actions in the env's units, float32."""
        return (self._low + (np.asarray(a, dtype=np.float64) + 1.0) * 0.5 * (self._high - self._low)).astype(np.float32)

    def from_env(self, a: np.ndarray) -> np.ndarray:
        return (2.0 * (np.asarray(a, dtype=np.float64) - self._low) / (self._high - self._low) - 1.0).astype(np.float32)

    def tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)

    def _by_run(self, obs: np.ndarray) -> np.ndarray:
        """``(R, ...)`` or ``(R, E, ...)`` observations as ``(R, B, O)``."""
        return np.asarray(obs, dtype=np.float32).reshape(self.num_runs, -1, self.n_obs)

    def _shaped(self, a_RBA: np.ndarray, obs: np.ndarray) -> np.ndarray:
        return a_RBA.reshape(*np.shape(obs)[:-len(self.observation_space.shape)], self.n_actions)

    # ------------------------------------------------------------ acting
    def policy_action(self, obs_RBO: torch.Tensor) -> torch.Tensor:
        """``(R, B, A)`` exploring actions in [-1, 1]: the algorithm's."""
        raise NotImplementedError

    def greedy_action(self, obs_RBO: torch.Tensor) -> torch.Tensor:
        """``(R, B, A)`` deterministic actions in [-1, 1]: the algorithm's."""
        raise NotImplementedError

    def act(self, obs_REO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        obs = self._by_run(obs_REO)
        with torch.no_grad():
            policy = self.policy_action(self.tensor(obs)).cpu().numpy()
        random = 2.0 * self._warmup_u.next().reshape(policy.shape) - 1.0
        warm = (self.env_steps_R < self.config.learning_starts)[:, None, None]
        a = np.where(warm, random, policy).astype(np.float32)
        env_a = self._shaped(self.to_env(a), obs_REO)
        self._acted = (env_a, a)
        return env_a

    def greedy(self, obs_REO: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = self.greedy_action(self.tensor(self._by_run(obs_REO))).cpu().numpy()
        return self._shaped(self.to_env(a), obs_REO)

    # ------------------------------------------------------------ learning
    def learn(self, batch: Transitions) -> None:
        """Stores each env's transition (env by env, as from one env), then the updates when due."""
        R, E, A = self.num_runs, self.envs_per_run, self.n_actions
        acted = self._acted
        policy_a = acted[1] if acted is not None and acted[0] is batch.action_R else self.from_env(batch.action_R)
        self._acted = None
        mask = np.asarray(batch.mask_R, dtype=bool).reshape(R, E)
        columns = (self._by_run(batch.obs_RO), np.asarray(policy_a, np.float32).reshape(R, E, A),
                   np.asarray(batch.reward_R).reshape(R, E), self._by_run(batch.next_obs_RO),
                   np.asarray(batch.terminated_R, dtype=bool).reshape(R, E))
        for e in range(E):
            self.replay.add(mask[:, e], *(c[:, e] for c in columns))
        self.env_steps_R += mask.sum(axis=1)
        self.vector_steps += 1
        if self.vector_steps % self.config.train_freq:
            return
        active_R = mask.any(axis=1) & (self.env_steps_R >= self.config.learning_starts)
        for _ in range(self.config.gradient_steps):
            sample = self.replay.sample(self._slots_u.next())  # drawn for every run, learning or not
            if active_R.any():
                terms = self.update({k: self.tensor(v) for k, v in sample.items()}, active_R)
                self.metrics = {k: v.detach().cpu().numpy() for k, v in terms.items()}
            self.gradient_steps += 1

    def update(self, batch: dict[str, torch.Tensor], active_R: np.ndarray) -> dict[str, torch.Tensor]:
        """One gradient step of the runs in ``active_R`` on ``(R, B, ...)`` minibatches
        (``obs``, ``action`` in [-1, 1], ``reward``, ``next_obs``, ``terminated``); returns
        ``(R,)`` metrics. The algorithm's."""
        raise NotImplementedError

    # ------------------------------------------------------------ state
    def tensors(self) -> dict[str, Any]:
        """The algorithm's state by name: ``(R, ...)`` tensors, and objects with
        ``state_dict``/``load_state_dict`` (its optimizers and streams)."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, value in self.tensors().items():
            out[name] = value.state_dict() if hasattr(value, "state_dict") else value.detach().cpu().clone()
        return {**out, "env_steps_R": self.env_steps_R.copy(), "vector_steps": self.vector_steps,
                "gradient_steps": self.gradient_steps, "warmup_stream": self._warmup_u.state_dict(),
                "slots_stream": self._slots_u.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name, value in self.tensors().items():
            if hasattr(value, "load_state_dict"):
                value.load_state_dict(state[name])
            else:
                value.copy_(torch.as_tensor(state[name]))
        self.env_steps_R[...] = np.asarray(state["env_steps_R"])
        self.vector_steps, self.gradient_steps = int(state["vector_steps"]), int(state["gradient_steps"])
        self._warmup_u.load_state_dict(state["warmup_stream"])
        self._slots_u.load_state_dict(state["slots_stream"])

    def checkpoint_state(self) -> dict[str, Any]:
        return {**self.state_dict(), "replay": self.replay.state_dict()}

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state)
        self.replay.load_state_dict(state["replay"])
