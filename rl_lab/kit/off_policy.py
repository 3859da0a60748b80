"""The off-policy algorithm base: act, store every transition, and every ``train_freq`` vector
steps run ``gradient_steps`` updates on minibatches from the replay buffer.

An algorithm built on :class:`OffPolicyAgent` writes its networks in ``__init__``, its
exploring and greedy actions (:meth:`~OffPolicyAgent.policy_action`,
:meth:`~OffPolicyAgent.greedy_action`) and ``update(batch, active_R) -> metrics``:
Stable-Baselines3's ``OffPolicyAlgorithm`` and ``train()``, batched over runs.

What the base does:

* **Units.** For a Box the policy acts in [-1, 1]; the env gets ``low + (a + 1) (high - low)
  / 2`` (SB3's ``unscale_action``) and the buffer keeps the policy's own ``a``. A Discrete
  space's actions are indices, as they are.
* **Epsilon.** An algorithm with ``uses_epsilon = True`` (a value-based one) gets the
  runner's epsilon schedule in ``policy_action``, and its transitions carry it.
* **Warm-up.** Until a run has ``learning_starts`` transitions it does not learn, and acts
  uniformly at random (SB3's ``_sample_action``) unless it explores by epsilon.
* **Streams.** Each run's generator is split into children (:meth:`OffPolicyAgent.stream`):
  the warm-up actions, the minibatch slots, those the algorithm asks for (``n_streams``) and,
  with ``agent.prioritized``, the stratified draws, in the order of :attr:`~OffPolicyAgent.stream_order`.
  Every stream is drawn at every call for every run, learning or not, so a run's draws never
  depend on the other runs.
* **Prioritized replay** (``agent.prioritized``, an algorithm's config that has it: DQN's):
  minibatches drawn by the replay's priorities carry ``weight`` and ``slot``
  (:mod:`rl_lab.kit.replay`); the algorithm hands its TD errors back with
  ``self.replay.update_priorities``.
* **State.** ``state_dict`` holds the networks and optimizers the algorithm lists in
  :meth:`~OffPolicyAgent.tensors`, the counters and the streams; ``checkpoint_state`` adds
  the replay buffer, so a resumed run continues bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from rl_lab.agents.base import Agent, NormalStreams, Transitions, UniformStreams
from rl_lab.batched.stacked import resolve_device
from rl_lab.config import ConfigError
from rl_lab.kit.replay import ReplayBuffer
from rl_lab.batched.numerics import flush_denormals
from rl_lab.schedules import make_schedule


SLOT_BLOCK = 16384  # minibatch-slot uniforms drawn per run at a time (whole minibatches)


def _numpy(x: Any) -> np.ndarray:
    return x.cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


class OffPolicyAgent(Agent):
    """Base of ``sac``, ``td3`` and the plugin guide's expected SARSA (see the module docstring)."""

    action_spaces = ("box", "discrete")  # an algorithm narrows it to what its policy can act in
    uses_epsilon = False  # True: the runner's epsilon schedule reaches policy_action (a value-based agent)
    wants_envs_per_run = True
    steps_all_envs = True  # act, greedy and learn take every env of a run at once: (R, E, ...) arrays
    n_streams = 0  # the algorithm's own child streams per run (weights, noise)
    # the order each run's child streams are spawned in: the base's by name, the algorithm's own by
    # number; an agent that explores by epsilon has no "warmup" (DQN keeps the order it had before the kit)
    stream_order: tuple[str | int, ...] = ("warmup", "slots", "own", "prioritized")

    @classmethod
    def memory_bytes(cls, *, config: Any, observation_space: Any, action_space: Any, num_runs: int,
                     envs_per_run: int, **kwargs: Any) -> int:
        discrete = isinstance(action_space, spaces.Discrete)  # int64 indices, else float32 components
        slot_blocks = 2 if getattr(config, "prioritized", False) else 1  # the minibatch uniforms, one block each
        return ReplayBuffer.nbytes(num_runs=num_runs, capacity=config.buffer_size, obs_shape=observation_space.shape,
                                   action_shape=action_space.shape, action_itemsize=8 if discrete else 4) \
            + num_runs * slot_blocks * SLOT_BLOCK * 8

    def __init__(self, *, envs_per_run: int = 1, **kwargs: Any):
        super().__init__(**kwargs)
        cfg = self.config
        space = self.action_space
        self.discrete = isinstance(space, spaces.Discrete)
        if not self.discrete and (len(space.shape) != 1 or not (np.isfinite(space.low).all()
                                                               and np.isfinite(space.high).all())):
            raise ConfigError(f"agent={cfg.name} needs a 1-d Box action space with finite bounds, got {space}")
        self.n_obs = int(np.prod(self.observation_space.shape))
        self.n_actions = int(space.n) if self.discrete else int(space.shape[0])  # choices, or dimensions
        self.action_shape: tuple[int, ...] = () if self.discrete else (self.n_actions,)
        self.envs_per_run = envs_per_run
        self.device = resolve_device(cfg.device)
        if not self.discrete:
            self._low, self._high = (np.asarray(b, dtype=np.float64) for b in (space.low, space.high))
        order = [r for role in self.stream_order for r in (range(self.n_streams) if role == "own" else [role])]
        children = [rng.spawn(len(order)) for rng in self.rngs]
        self._children = {role: [c[i] for c in children] for i, role in enumerate(order)}
        # one act per env of a run, or (uses_epsilon: the runner acts env by env) one per call
        per_act = (1 if self.uses_epsilon else envs_per_run) * (1 if self.discrete else self.n_actions)
        self._warmup_u = UniformStreams(self._children["warmup"], per_step=per_act,
                                        block=max(1, 4096 // per_act)) if "warmup" in order else None
        block = max(1, SLOT_BLOCK // cfg.batch_size)
        slot_streams = [UniformStreams(self._children[role], per_step=cfg.batch_size, block=block)
                        for role in ("slots", "prioritized") if role == "slots" or getattr(cfg, "prioritized", False)]
        self._slots_u, self._per_u = slot_streams[0], (slot_streams[1:] or [None])[0]
        per = {"alpha": cfg.per_alpha, "eps": cfg.per_eps} if self._per_u is not None else None
        self._beta = make_schedule(cfg.per_beta, "agent.per_beta") if per else None
        self.replay = ReplayBuffer(num_runs=self.num_runs, capacity=cfg.buffer_size, obs_shape=(self.n_obs,),
                                   action_shape=self.action_shape, action_dtype=np.int64 if self.discrete else np.float32,
                                   prioritized=per)
        self.learning_starts = cfg.learning_starts
        self.env_steps_R = np.zeros(self.num_runs, dtype=np.int64)  # transitions stored, per run
        self.vector_steps = 0
        self.gradient_steps = 0
        self.metrics: dict[str, np.ndarray] = {}  # the last update's (R,) terms
        self.epsilon_R = np.full(self.num_runs, np.nan)  # the runner's epsilon at the last step learned from
        self._acted: tuple[np.ndarray, np.ndarray] | None = None  # (env actions, the policy's [-1, 1] actions)

    # ------------------------------------------------------------ streams and units
    def clock(self) -> np.ndarray:
        """Each run's env steps so far: the counter of a schedule in unit ``steps``."""
        return self.env_steps_R

    def stream(self, i: int) -> list[np.random.Generator]:
        """Child generator ``i`` (< ``n_streams``) of every run: an algorithm's own stream."""
        return self._children[i]

    def normals(self, i: int, per_step: int) -> NormalStreams:
        return NormalStreams(self.stream(i), per_step=per_step, block=max(1, 16384 // per_step))

    def to_env(self, a: np.ndarray) -> np.ndarray:
        """[-1, 1] actions in the env's units, float32 (a Discrete space's indices as they are)."""
        if self.discrete:
            return np.asarray(a, dtype=np.int64)
        return (self._low + (np.asarray(a, dtype=np.float64) + 1.0) * 0.5 * (self._high - self._low)).astype(np.float32)

    def from_env(self, a: np.ndarray) -> np.ndarray:
        if self.discrete:
            return np.asarray(a, dtype=np.int64)
        return (2.0 * (np.asarray(a, dtype=np.float64) - self._low) / (self._high - self._low) - 1.0).astype(np.float32)

    def tensor(self, x: np.ndarray) -> torch.Tensor:
        x = np.asarray(x, dtype=np.float32)
        return torch.as_tensor(x if x.flags.writeable else x.copy(), device=self.device)  # an env's buffer may be read-only

    def _by_run(self, obs: np.ndarray) -> np.ndarray:
        """``(R, ...)`` or ``(R, E, ...)`` observations as ``(R, B, O)``."""
        return np.asarray(obs, dtype=np.float32).reshape(self.num_runs, -1, self.n_obs)

    def _shaped(self, a_RB: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``(R, B, ...)`` actions as the observations came: ``(R, ...)`` or ``(R, E, ...)``."""
        return a_RB.reshape(*np.shape(obs)[:-len(self.observation_space.shape)], *self.action_shape)

    # ------------------------------------------------------------ acting
    def policy_action(self, obs_RBO: torch.Tensor, epsilon_R: np.ndarray) -> np.ndarray | torch.Tensor:
        """``(R, B, ...)`` exploring actions (a Box: in [-1, 1]; a Discrete space: indices) at the
        runner's ``epsilon_R`` (NaN for an agent with ``uses_epsilon = False``): the algorithm's."""
        raise NotImplementedError

    def greedy_action(self, obs_RBO: torch.Tensor) -> np.ndarray | torch.Tensor:
        """``(R, B, ...)`` deterministic actions: the algorithm's."""
        raise NotImplementedError

    def act(self, obs_REO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        obs = self._by_run(obs_REO)
        with torch.no_grad():
            policy = np.asarray(_numpy(self.policy_action(self.tensor(obs), epsilon_R)))
        a = policy.astype(self.replay.action.dtype)
        if self._warmup_u is not None:
            u = self._warmup_u.next().reshape(policy.shape)
            random = np.minimum((u * self.n_actions).astype(np.int64), self.n_actions - 1) if self.discrete else 2.0 * u - 1.0
            warm = (self.env_steps_R < self.learning_starts).reshape(-1, *[1] * (policy.ndim - 1))
            a = np.where(warm, random, policy).astype(self.replay.action.dtype)
        env_a = self._shaped(self.to_env(a), obs_REO)
        self._acted = (env_a, a)
        return env_a

    def greedy(self, obs_REO: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = np.asarray(_numpy(self.greedy_action(self.tensor(self._by_run(obs_REO)))))
        return self._shaped(self.to_env(a), obs_REO)

    # ------------------------------------------------------------ learning
    def learn(self, batch: Transitions) -> None:
        """Stores each env's transition (env by env, as from one env), then the updates when due."""
        R, E = self.num_runs, self.envs_per_run
        acted = self._acted
        policy_a = acted[1] if acted is not None and acted[0] is batch.action_R else self.from_env(batch.action_R)
        self._acted = None
        mask = np.asarray(batch.mask_R, dtype=bool).reshape(R, E)
        columns = (self._by_run(batch.obs_RO), np.asarray(policy_a).reshape(R, E, *self.action_shape),
                   np.asarray(batch.reward_R).reshape(R, E), self._by_run(batch.next_obs_RO),
                   np.asarray(batch.terminated_R, dtype=bool).reshape(R, E),
                   (np.asarray(batch.terminated_R, dtype=bool) | np.asarray(batch.truncated_R, dtype=bool)).reshape(R, E))
        for e in range(E):
            self.replay.add(mask[:, e], *(c[:, e] for c in columns))
        active_R = self.count_step(mask, batch.epsilon_R)
        if active_R is None:
            return
        for _ in range(self.config.gradient_steps):
            u_RB = self.slot_uniforms()
            if active_R.any():
                with flush_denormals():  # dead ReLU units' Adam moments would slow every update (rl_lab.batched.numerics)
                    terms = self.update(self.minibatch(u_RB), active_R)
                self.metrics = {k: v.detach().cpu().numpy() for k, v in terms.items()}
            self.gradient_steps += 1

    def count_step(self, mask_RE: np.ndarray, epsilon_R: np.ndarray | None) -> np.ndarray | None:
        """A vector step's counters, its transitions ``mask_RE`` (``(R, E)``) stored: env steps,
        the epsilon it acted at (for a target that needs it: expected SARSA), vector steps. Returns
        the runs that update at this step (a transition stored, ``learning_starts`` reached), or
        None where no update is due (``train_freq``)."""
        R = self.num_runs
        self.env_steps_R += mask_RE.sum(axis=1)
        if epsilon_R is not None:
            self.epsilon_R = np.asarray(epsilon_R, dtype=np.float64).reshape(R, -1)[:, -1]
        self.vector_steps += 1
        if self.vector_steps % self.config.train_freq:
            return None
        return mask_RE.any(axis=1) & (self.env_steps_R >= self.learning_starts)

    def slot_uniforms(self) -> np.ndarray:
        """One minibatch's ``(R, B)`` uniforms, drawn for every run, learning or not (prioritized:
        the stratified draws, which replace the uniform ones)."""
        u_RB = self._slots_u.next()
        return u_RB if self._per_u is None else self._per_u.next()

    def minibatch(self, u_RB: np.ndarray) -> dict[str, Any]:
        """The ``(R, B, ...)`` tensors of a minibatch drawn by the uniforms ``u_RB``
        (prioritized: with ``weight`` and the replay ``slot`` of each sample)."""
        slot, weight = self.draw(u_RB)
        sample = self.replay.gather(slot, n_step=self.config.n_step, gamma=self.config.gamma)
        tensors = {k: self.tensor(v) if v.dtype != np.int64 else torch.as_tensor(v, device=self.device)
                   for k, v in sample.items()}
        return tensors if weight is None else {**tensors, "weight": self.tensor(weight), "slot": slot}

    def draw(self, u_RB: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """A minibatch's ``(R, B)`` replay slots and (prioritized) importance weights, at each run's beta."""
        return self.replay.draw(u_RB, None if self._beta is None else self._beta(self.env_steps_R))

    def update(self, batch: dict[str, torch.Tensor], active_R: np.ndarray) -> dict[str, torch.Tensor]:
        """One gradient step of the runs in ``active_R`` on ``(R, B, ...)`` minibatches
        (``obs``, ``action`` (a Box's in [-1, 1], float; a Discrete space's int64), ``reward``,
        ``next_obs``, ``terminated`` as float, and ``discount``: gamma, or gamma^m of an m-step
        return with ``agent.n_step``; a target is ``reward + discount (1 - terminated) V``); returns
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
        streams = {f"{name}_stream": u.state_dict() for name, u in self._streams().items()}
        return {**out, "env_steps_R": self.env_steps_R.copy(), "vector_steps": self.vector_steps,
                "gradient_steps": self.gradient_steps, **streams}

    def _streams(self) -> dict[str, UniformStreams]:
        named = {"warmup": self._warmup_u, "slots": self._slots_u, "prioritized": self._per_u}
        return {name: u for name, u in named.items() if u is not None}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name, value in self.tensors().items():
            if hasattr(value, "load_state_dict"):
                value.load_state_dict(state[name])
            else:
                value.copy_(torch.as_tensor(state[name]))
        self.env_steps_R[...] = np.asarray(state["env_steps_R"])
        self.vector_steps, self.gradient_steps = int(state["vector_steps"]), int(state["gradient_steps"])
        for name, u in self._streams().items():
            u.load_state_dict(state[f"{name}_stream"])

    def checkpoint_state(self) -> dict[str, Any]:
        return {**self.state_dict(), "replay": self.replay.state_dict()}

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.replay.load_state_dict(state["replay"])  # first: it names what a checkpoint of other settings lacks
        self.load_state_dict(state)
