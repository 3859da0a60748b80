"""The rollout buffer of the on-policy agents: a ``(R, T, E)`` grid of every run's envs.

R runs, T vector steps, E envs per run. :meth:`RolloutBuffer.add` writes one vector step
(column t) of every env of every run; once T columns are written the buffer is full, the
agent updates on it, and :meth:`RolloutBuffer.reset` starts the next. A cell that is not a
transition (an autoreset step, a run past its budget or stopped learning) is kept with
``valid`` false, reward 0 and ``ended`` true: it carries no weight and cuts the return
recursions (:mod:`rl_lab.kit.returns`, whose GAE, n-step and Monte-Carlo returns read this
grid). ``terminated`` is a terminal state (no bootstrap); ``ended`` is terminated or truncated
(the recursion stops, a truncation bootstraps from ``V(next_obs)``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

class RolloutBuffer:
    """``data``: the grid's arrays by field, ``(R, T, E, ...)``; ``t``: the next column."""

    def __init__(self, *, num_runs: int, n_steps: int, envs_per_run: int, obs_size: int,
                 action_shape: tuple[int, ...], action_dtype: Any):
        self.shape = (num_runs, n_steps, envs_per_run)
        self.obs_size, self.action_shape, self.action_dtype = obs_size, action_shape, action_dtype
        self.reset()

    def reset(self) -> None:
        R, T, E = self.shape
        self.data = {"obs": np.zeros((R, T, E, self.obs_size), np.float32),
                     "next_obs": np.zeros((R, T, E, self.obs_size), np.float32),
                     "action": np.zeros((R, T, E, *self.action_shape), self.action_dtype),
                     "reward": np.zeros((R, T, E)),
                     "terminated": np.zeros((R, T, E), bool), "ended": np.ones((R, T, E), bool),
                     "valid": np.zeros((R, T, E), bool)}
        self.t = 0

    @property
    def full(self) -> bool:
        return self.t == self.shape[1]

    def add(self, *, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            terminated: np.ndarray, truncated: np.ndarray, valid: np.ndarray) -> None:
        """Column t from ``(R, E, ...)`` arrays; a cell that is not ``valid`` keeps reward 0
        and counts as ended."""
        b, t, (R, _, E) = self.data, self.t, self.shape
        b["obs"][:, t] = np.asarray(obs).reshape(R, E, -1)
        b["next_obs"][:, t] = np.asarray(next_obs).reshape(R, E, -1)
        b["action"][:, t] = np.asarray(action).reshape(R, E, *self.action_shape)
        b["reward"][:, t] = np.where(valid, np.asarray(reward).reshape(R, E), 0.0)
        b["terminated"][:, t] = terminated & valid
        b["ended"][:, t] = terminated | truncated | ~valid
        b["valid"][:, t] = valid
        self.t += 1

    def flat(self, device: torch.device | str) -> dict[str, torch.Tensor]:
        """The grid as ``(R, T E, ...)`` tensors, time-major within a run."""
        R = self.shape[0]
        return {k: torch.as_tensor(v.reshape(R, -1, *v.shape[3:]), device=device) for k, v in self.data.items()}

    def state_dict(self) -> dict[str, Any]:
        """The grid and its next column (entries of the agent's checkpoint state)."""
        return {"rollout": {k: v.copy() for k, v in self.data.items()}, "rollout_pos": self.t}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.data = {k: np.array(v) for k, v in state["rollout"].items()}
        self.t = int(state["rollout_pos"])
