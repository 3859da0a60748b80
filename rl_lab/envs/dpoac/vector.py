"""The numpy-vectorised DPOAC env (all sub-envs in one batch) and rl-lab's factory for it."""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from omegaconf import OmegaConf

from rl_lab.envs.dpoac.env import SettingsViews, _Core, check_render_mode, make_settings
from rl_lab.envs.dpoac.rendering import draw, frame, import_pygame

__all__ = ["DPOACVectorEnv", "make_vector"]


class DPOACVectorEnv(SettingsViews, VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` DPOAC sub-envs stepped together in numpy (see :class:`DPOACEnv`).

    Same keyword settings as :class:`DPOACEnv` plus ``num_envs``. Gymnasium
    1.x next-step autoreset (as ``CartPoleVectorEnv``): the step after a
    sub-env returned ``terminated`` or ``truncated`` resets it, ignores its
    action and returns its start observation with reward 0, terminated and
    truncated False.

    One RNG per sub-env: ``reset(seed=[s_0, ..., s_{N-1}])`` seeds sub-env i
    with ``s_i``, ``reset(seed=s)`` with ``s + i``; every later (auto)reset of
    sub-env i draws only from its own generator. Sub-env i seeded with ``s``
    follows exactly the trajectory of ``DPOACEnv().reset(seed=s)`` under the
    same actions. ``state`` is the (N, 6) float64 state, readable and
    settable.

    With ``force_levels=None`` the single action space is ``Box(-force_max,
    force_max, (1,), float32)`` and ``step`` takes an (N, 1) batch of forces
    (an (N,) array is accepted too), every entry finite, each clipped to
    ``[-force_max, force_max]`` as the single env clips it.

    ``render()`` (``render_mode="rgb_array"``) returns one frame per sub-env.

    >>> from rl_lab.envs.dpoac import DPOACEnv, DPOACVectorEnv
    >>> venv = DPOACVectorEnv(num_envs=3)
    >>> obs, info = venv.reset(seed=[1, 2, 3])
    >>> obs.shape
    (3, 6)
    >>> single_obs, _ = DPOACEnv().reset(seed=2)
    >>> bool((obs[1] == single_obs).all())
    True
    """

    metadata: dict[str, Any] = {
        "render_modes": ["rgb_array"],
        "render_fps": 50,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(self, num_envs: int = 1, *, render_mode: str | None = None, **settings: Any):
        if operator.index(num_envs) < 1:
            raise ValueError(f"num_envs={num_envs!r} is out of range: allowed 1 <= value")
        self.num_envs = int(num_envs)
        self._settings = dict(settings)  # for side_by_side, a sibling with more sub-envs
        self._core = _Core(make_settings(settings))
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self._core.settings.dt))}
        self.single_action_space = self._core.action_space()
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = self._core.observation_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.sub_rngs: list[np.random.Generator] | None = None
        self._state: np.ndarray | None = None
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=bool)
        self._last_force = np.zeros(self.num_envs)
        self._surfaces: list[Any] | None = None

    def _state_shape(self) -> tuple[int, ...]:
        return (self.num_envs, 6)

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ):
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(self.num_envs)]  # Gymnasium's convention
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} sub-envs")
        if self.sub_rngs is None or seed is not None:
            # an unseeded reset keeps existing generators (like Env.reset(seed=None))
            old = self.sub_rngs
            self.sub_rngs = [
                seeding.np_random(s)[0] if (s is not None or old is None) else old[i] for i, s in enumerate(seeds)
            ]
        self._state = np.stack([self._core.start_state(rng) for rng in self.sub_rngs])
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=bool)
        self._last_force = np.zeros(self.num_envs)
        return self._state.astype(np.float32), {}

    def step(self, actions: Any):
        if self._state is None:
            raise RuntimeError("Call reset before using step method.")
        n = self.num_envs
        if self._core.continuous:
            u = self._core.box_forces(actions, ((n, 1), (n,)), n)
            if u is None:
                raise ValueError(f"{actions!r} is not a valid action batch for {self.action_space}")
        else:
            a = np.asarray(actions)
            if (
                a.shape != (n,)
                or not np.issubdtype(a.dtype, np.integer)
                or (a < 0).any()
                or (a >= self._core.settings.force_levels).any()
            ):
                raise ValueError(f"{actions!r} is not a valid action batch for {self.action_space}")
            u = self._core.forces[a.astype(np.int64, copy=False)]
        resetting = self._prev_done
        self._state = self._core.advance(self._state, u, active=~resetting)
        self._last_force = u
        self._steps += 1
        terminated = self._core.terminated(self._state)
        truncated = self._steps >= self._core.settings.max_steps
        reward = self._core.rewards(self._state)
        # next-step autoreset: sub-envs done at the previous step restart now
        for i in np.flatnonzero(resetting):
            self._state[i] = self._core.start_state(self.sub_rngs[i])
        self._steps[resetting] = 0
        self._last_force[resetting] = 0.0
        reward[resetting] = 0.0
        terminated[resetting] = False
        truncated[resetting] = False
        self._prev_done = terminated | truncated
        return self._state.astype(np.float32), reward, terminated, truncated, {}

    def side_by_side(self, seeds: Sequence[int], episodes: int) -> tuple["DPOACVectorEnv", np.ndarray]:
        """A new env of ``len(seeds) * episodes`` sub-envs, sub-env ``k * episodes + m`` at the
        start of episode m of a sub-env reset with ``seeds[k]``, and its observations.

        Every (auto)reset draws a start from the sub-env's own generator and a step draws
        nothing, so episode m played one after another starts from the m-th start drawn from
        ``np_random(seeds[k])``, and its steps depend only on that start (see
        :meth:`rl_lab.envs.cartpole.PerRunCartPoleVectorEnv.side_by_side`, the same contract).
        """
        wide = type(self)(num_envs=len(seeds) * episodes, **self._settings)
        wide.reset(seed=[0] * wide.num_envs)  # generators for autoresets nobody uses
        starts = []
        for seed in seeds:
            rng = seeding.np_random(int(seed))[0]
            starts += [self._core.start_state(rng) for _ in range(episodes)]
        wide._state = np.stack(starts)
        return wide, wide._state.astype(np.float32)

    def get_state(self) -> dict[str, Any]:
        """Everything the next steps depend on (rl-lab checkpoints): plain arrays and RNG states."""
        return {
            "state": self._state.copy(),
            "steps": self._steps.copy(),
            "prev_done": self._prev_done.copy(),
            "last_force": self._last_force.copy(),
            "sub_rngs": [rng.bit_generator.state for rng in self.sub_rngs],
        }

    def set_state(self, saved: dict[str, Any]) -> None:
        self._state = np.array(saved["state"], dtype=np.float64)
        self._steps = np.array(saved["steps"], dtype=np.int64)
        self._prev_done = np.array(saved["prev_done"], dtype=bool)
        self._last_force = np.array(saved["last_force"], dtype=np.float64)
        for rng, st in zip(self.sub_rngs, saved["sub_rngs"], strict=True):
            rng.bit_generator.state = st

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode, "
                'e.g. gym.make_vec("rl_lab/DPOAC-v0", render_mode="rgb_array")'
            )
            return None
        if self._state is None:
            raise RuntimeError("Call reset before rendering.")
        pygame, gfxdraw = import_pygame()
        self._surfaces = [
            draw(pygame, gfxdraw, self._state[i], float(self._last_force[i]), self._core.settings)
            for i in range(self.num_envs)
        ]
        return tuple(frame(pygame, s) for s in self._surfaces)

    def close_extras(self, **kwargs: Any) -> None:
        if self._surfaces is not None:
            import pygame

            pygame.quit()
            self._surfaces = None


def make_vector(config: Any, num_envs: int, render_mode: str | None = None) -> DPOACVectorEnv:
    """rl-lab's env factory: a :class:`DPOACVectorEnv` with one sub-env per run.

    ``config`` is rl-lab's env config (a ``DPOACConfig``, a ``DictConfig`` or
    a plain mapping of its keys); its values go through the same
    :func:`~rl_lab.envs.dpoac.env.make_settings` as keyword settings, so an
    unknown key raises ``TypeError`` rather than being ignored.
    """
    settings = OmegaConf.to_container(OmegaConf.create(config))
    return DPOACVectorEnv(num_envs, render_mode=render_mode, **settings)
