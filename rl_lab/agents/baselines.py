"""Non-learning agents: their "curves" go through the same runner and plots."""

from __future__ import annotations

import numpy as np
from gymnasium.spaces import Box

from rl_lab.agents.base import Agent, UniformStreams, require_discrete
from rl_lab.config import ConfigError


class RandomAgent(Agent):
    """Uniform random actions, one stream per run: an index of a ``Discrete`` space, or a
    point of a bounded ``Box`` (low + u (high - low) per component)."""

    action_spaces = ("discrete", "box")

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        space = self.action_space
        if isinstance(space, Box):
            self.low, self.high = (np.asarray(b, dtype=np.float64) for b in (space.low, space.high))
            if not (np.isfinite(self.low).all() and np.isfinite(self.high).all()):
                raise ConfigError(f"agent=random needs a bounded action space, got {space}")
            self.n_actions = None
            self._u = UniformStreams(self.rngs, per_step=int(np.prod(space.shape)))
        else:
            self.n_actions = require_discrete(space, "random")
            self._u = UniformStreams(self.rngs, per_step=1)

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        u = self._u.next()
        if self.n_actions is None:
            shape = (self.num_runs, *self.action_space.shape)
            return (self.low + u.reshape(shape) * (self.high - self.low)).astype(self.action_space.dtype)
        return np.minimum((u[:, 0] * self.n_actions).astype(np.int64), self.n_actions - 1)

    def greedy(self, obs_RO: np.ndarray) -> np.ndarray:
        return self.act(obs_RO, np.ones(self.num_runs))

    def state_dict(self) -> dict:
        return {"stream": self._u.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self._u.load_state_dict(state["stream"])


class HeuristicAgent(Agent):
    """The overview document's basic CartPole policy.

    Push left (the lowest force level) when the angle is negative, else push
    right (the highest): on CartPole the pole angle, on DPOAC the lower rod's
    angle (absolute, positive towards +x, so pushing towards the lean moves
    the hinge back under the rod). A rule does not explore: epsilon is ignored.
    """

    observations = "any Box with an angle (the env's, or agent.angle_index)"  # rl-lab-info's column

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.n_actions = require_discrete(self.action_space, "heuristic")
        index = self.config.angle_index
        if index is None:
            index = getattr(self.env_config, "angle_index", None)
        if index is None:
            raise ConfigError(
                f"agent.angle_index is null and env {getattr(self.env_config, 'name', '?')!r} names no angle; set it"
            )
        n_dims = int(np.prod(self.observation_space.shape))
        if not 0 <= index < n_dims:
            raise ConfigError(f"agent.angle_index={index} is out of range: the observation has {n_dims} components")
        self.index = index

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        return np.where(obs_RO[:, self.index] < 0, 0, self.n_actions - 1).astype(np.int64)
