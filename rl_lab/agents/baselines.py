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
    """The overview document's basic CartPole policy (001 seed).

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

    def greedy(self, obs_RO: np.ndarray) -> np.ndarray:
        return self.act(obs_RO, np.zeros(self.num_runs))


class LQRAgent(Agent):
    """u = -K s from the DPOAC model's continuous-time LQR, snapped to the nearest force level.

    A controller does not explore: ``act`` ignores epsilon.
    """

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        from rl_lab.envs import dpoac

        env_cfg = self.env_config
        if getattr(env_cfg, "name", None) != "dpoac":
            raise ConfigError(f"agent 'lqr' controls env=dpoac only, not env={getattr(env_cfg, 'name', None)}")
        if len(self.config.q_diag) != 6:
            raise ConfigError(f"agent.q_diag needs 6 entries, got {len(self.config.q_diag)}")
        params = dpoac.DPOACParams(
            m_cart=env_cfg.m_cart, m1=env_cfg.m1, m2=env_cfg.m2, L1=env_cfg.L1, L2=env_cfg.L2, g=env_cfg.g
        )
        self.K = dpoac.lqr_gain(params, Q=np.diag(self.config.q_diag), R=self.config.r)
        self.forces = dpoac.force_values(env_cfg.force_max, env_cfg.force_levels)
        self._lqr_action = dpoac.lqr_action

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        return self._lqr_action(obs_RO, self.K, self.forces).astype(np.int64)

    def greedy(self, obs_RO: np.ndarray) -> np.ndarray:
        return self.act(obs_RO, np.zeros(self.num_runs))
