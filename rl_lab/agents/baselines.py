"""Non-learning agents: their "curves" go through the same runner and plots."""

from __future__ import annotations

import numpy as np

from rl_lab.agents.base import Agent, UniformStreams, require_discrete
from rl_lab.config import ConfigError


class RandomAgent(Agent):
    """Uniform random actions, one stream per run."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.n_actions = require_discrete(self.action_space, "random")
        self._u = UniformStreams(self.rngs, per_step=1)

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        return np.minimum((self._u.next()[:, 0] * self.n_actions).astype(np.int64), self.n_actions - 1)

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
