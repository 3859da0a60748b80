"""What rl-lab's batched classic-control envs share: seeding, autoreset, snapshots, rendering.

:class:`ClassicVectorEnv` is the frame of :class:`rl_lab.envs.acrobot.AcrobotVectorEnv`,
:class:`rl_lab.envs.mountain_car.MountainCarVectorEnv`,
:class:`rl_lab.envs.mountain_car.MountainCarContinuousVectorEnv` and
:class:`rl_lab.envs.pendulum.PendulumVectorEnv`. A subclass supplies
the physics of one step of all N sub-envs (Gymnasium's equations as array expressions),
its start-state draw and its observation; the frame keeps, as ``SyncVectorEnv`` of
``gymnasium.make(id)`` sub-envs does:

* one generator per sub-env (``gymnasium.utils.seeding``): ``reset(seed=[s_0, ...])``
  seeds sub-env ``i`` with ``s_i`` (``None``: it keeps its generator), ``reset(seed=s)``
  with ``s + i``; an autoreset continues that sub-env's generator;
* ``TimeLimit``'s truncation after ``max_episode_steps`` steps (``None``: never);
* next-step autoreset: the step after a sub-env's episode ended returns its reset
  observation with reward 0, terminated and truncated False, and ignores its action.

``get_state``/``set_state`` snapshot every sub-env (rl-lab's checkpoints); ``side_by_side``
serves rl-lab's greedy evaluation (:func:`rl_lab.runner.evaluate`); ``render()`` returns
one ``rgb_array`` frame per sub-env, drawn by Gymnasium's own single env.
"""

from __future__ import annotations

import importlib
from typing import Any, ClassVar, Optional, Sequence

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

__all__ = ["ClassicVectorEnv", "reseeded"]


def reseeded(rngs: list[np.random.Generator], seed: int | Sequence[Optional[int]] | None) -> list[np.random.Generator]:
    """The sub-envs' generators after ``reset(seed=seed)``, as each single env's would be: an int seeds
    sub-env i with ``seed + i`` (a vector env's convention), a list one seed per sub-env (None keeps that
    sub-env's generator), None keeps them all (Gymnasium's ``seeding.np_random``)."""
    if seed is None:
        return rngs
    seeds = [int(seed) + i for i in range(len(rngs))] if isinstance(seed, (int, np.integer)) else list(seed)
    if len(seeds) != len(rngs):
        raise ValueError(f"reset got {len(seeds)} seeds for {len(rngs)} sub-envs")
    return [rng if s is None else seeding.np_random(int(s))[0] for rng, s in zip(rngs, seeds)]


class ClassicVectorEnv(VectorEnv):
    """N sub-envs of one classic-control id, their state an (rows, N) float64 array.

    Subclasses set :attr:`state_rows`, :attr:`single_env` (Gymnasium's class, for rendering)
    and the two spaces, and define :meth:`_starts`, :meth:`_physics` and :meth:`_observe`.
    :attr:`fresh` says which sub-envs are where their last reset left them (Gymnasium's
    single envs hold that state in other dtypes than a stepped one, and some subclasses
    need to know).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 30,
                                "autoreset_mode": AutoresetMode.NEXT_STEP}
    per_sub_env_seeding = True  # rl_lab.envs.gym: this vector env seeds each sub-env
    state_rows: ClassVar[int]
    single_env: ClassVar[str]  # "module:Class" of Gymnasium's env, which draws the frames
    single_action_space: gymnasium.Space
    single_observation_space: gymnasium.Space

    def __init__(self, num_envs: int, render_mode: Optional[str], max_episode_steps: Optional[int],
                 kwargs: dict[str, Any]):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs={num_envs!r} is out of range: allowed 1 <= value")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise NotImplementedError(
                f"render_mode={render_mode!r}: {type(self).__name__} renders rgb_array frames only; "
                "for other modes use Gymnasium's envs (env.vectorization=sync)")
        self.num_envs, self.render_mode = int(num_envs), render_mode
        self.max_episode_steps = max_episode_steps
        self._kwargs = {**kwargs, "max_episode_steps": max_episode_steps}  # for side_by_side's sibling
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        n = self.num_envs
        self._limit = np.iinfo(np.int64).max if max_episode_steps is None else int(max_episode_steps)
        self.sub_rngs: list[np.random.Generator] = [seeding.np_random(None)[0] for _ in range(n)]
        self.state = np.zeros((self.state_rows, n))
        self.steps = np.zeros(n, dtype=np.int64)
        self.prev_done = np.zeros(n, dtype=bool)
        self.fresh = np.ones(n, dtype=bool)
        self._started = False
        self._renderer: Any = None

    def _starts(self, which: np.ndarray, options: Optional[dict[str, Any]] = None) -> np.ndarray:
        """(rows, k) start states of sub-envs ``which``, drawn from their generators in order."""
        raise NotImplementedError

    def _physics(self, actions: Any) -> tuple[np.ndarray, np.ndarray]:
        """One step of every sub-env from :attr:`state`: updates it, returns (reward, terminated)."""
        raise NotImplementedError

    def _observe(self) -> np.ndarray:
        raise NotImplementedError

    def _paint(self, renderer: gymnasium.Env, i: int) -> None:
        """Give Gymnasium's single env sub-env ``i``'s state, for its ``render``."""
        renderer.state = self.state[:, i].copy()

    def reset(self, *, seed: int | Sequence[Optional[int]] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        self.sub_rngs = reseeded(self.sub_rngs, seed)
        self.state = self._starts(np.arange(self.num_envs), options)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.prev_done = np.zeros(self.num_envs, dtype=bool)
        self.fresh = np.ones(self.num_envs, dtype=bool)
        self._started = True
        return self._observe(), {}

    def step(self, actions: Any):
        """Gymnasium's step of every sub-env (the subclass's physics), then the next-step autoresets."""
        if not self._started:
            raise RuntimeError("Call reset before using step method.")
        reward, terminated = self._physics(actions)
        self.fresh[:] = False
        self.steps += 1
        truncated = self.steps >= self._limit
        resetting = self.prev_done.nonzero()[0]
        if resetting.size:  # next-step autoreset: these sub-envs start a new episode instead
            self.state[:, resetting] = self._starts(resetting)
            self.steps[resetting] = 0
            self.fresh[resetting] = True
            reward[resetting] = 0.0
            terminated[resetting] = False
            truncated[resetting] = False
        self.prev_done = terminated | truncated
        return self._observe(), reward, terminated, truncated, {}

    def side_by_side(self, seeds: Sequence[int], episodes: int) -> tuple["ClassicVectorEnv", np.ndarray]:
        """A new env of ``len(seeds) * episodes`` sub-envs, sub-env ``k * episodes + m`` at the
        start of episode m of a sub-env reset with ``seeds[k]``, and its observations: a reset
        draws from the sub-env's generator and a step draws nothing, so episode m starts from
        the m-th draw (the contract of ``PerRunCartPoleVectorEnv.side_by_side``). Each sub-env
        is meant for one episode: its autoresets draw from one generator shared by all."""
        wide = type(self)(num_envs=len(seeds) * episodes, **self._kwargs)
        self._copy_settings(wide)
        spare = seeding.np_random(0)[0]
        wide.sub_rngs = [rng for seed in seeds for rng in [seeding.np_random(int(seed))[0]] * episodes]
        obs, _ = wide.reset()  # sub-env k M + m: the m-th draw of seeds[k]'s generator (they share it, in order)
        wide.sub_rngs = [spare] * wide.num_envs
        return wide, obs

    def _copy_settings(self, other: "ClassicVectorEnv") -> None:
        """Settings made on this instance after construction (Gymnasium's class attributes)."""

    def get_state(self) -> dict[str, Any]:
        """Everything the next steps depend on (rl-lab checkpoints): plain arrays and RNG states."""
        return {"state": self.state.copy(), "steps": self.steps.copy(), "prev_done": self.prev_done.copy(),
                "fresh": self.fresh.copy(), "started": self._started,
                "sub_rngs": [rng.bit_generator.state for rng in self.sub_rngs]}

    def set_state(self, saved: dict[str, Any]) -> None:
        self.state = np.array(saved["state"], dtype=np.float64).reshape(self.state_rows, self.num_envs)
        self.steps = np.array(saved["steps"], dtype=np.int64)
        self.prev_done = np.array(saved["prev_done"], dtype=np.bool_)
        self.fresh = np.array(saved["fresh"], dtype=np.bool_)
        self._started = bool(saved["started"])
        for rng, st in zip(self.sub_rngs, saved["sub_rngs"], strict=True):
            rng.bit_generator.state = st

    def render(self) -> Optional[tuple[np.ndarray, ...]]:
        """One rgb_array frame per sub-env, each drawn by Gymnasium's single env's ``render``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: make the env with render_mode='rgb_array'")
            return None
        if self._renderer is None:
            module, _, name = self.single_env.partition(":")
            self._renderer = getattr(importlib.import_module(module), name)(render_mode="rgb_array",
                                                                            **self._render_kwargs())
        frames = []
        for i in range(self.num_envs):
            self._paint(self._renderer, i)
            frames.append(self._renderer.render())
        return tuple(frames)

    def _render_kwargs(self) -> dict[str, Any]:
        return {}

    def close_extras(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
