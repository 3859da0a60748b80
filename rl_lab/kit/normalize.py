"""Observation normalisation and reward scaling per run, as Stable-Baselines3's ``VecNormalize``.

:class:`RunningMeanStd` is SB3's (``stable_baselines3/common/running_mean_std.py``) with a run
axis: each run's mean, variance and count, merged with each batch by the parallel algorithm
of Chan et al. (the formulas of SB3's ``update_from_moments``), the count starting at 1e-4 and
the variance at 1. A run's batch is its own rows only, reduced by ``np.mean``/``np.var`` over
them as SB3 reduces its ``n_envs`` rows: a run's numbers do not depend on R or its neighbours.

:class:`Normalizer` is ``VecNormalize``'s arithmetic (``vec_normalize.py``'s ``step_wait``):

* observations: ``clip((o - mean) / sqrt(var + eps), -clip_obs, clip_obs)``, the statistics
  updated with a step's observations before they are normalised (:meth:`Normalizer.observe`);
  evaluation normalises with the frozen statistics (:meth:`Normalizer.normalize_obs`);
* rewards: divided by the running std of the discounted return ``G = gamma G + r`` (the
  statistics updated with ``G`` first), clipped to ``clip_reward``; ``G`` restarts at an
  episode's end. The mean is not subtracted (SB3 neither).

rl-lab's vector envs reset on the next step, so an ended episode's last observation comes
back once more before its reset; it is not counted into the statistics (SB3's envs reset at
once, and its statistics never see it).
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np


class RunningMeanStd:
    """Each run's running mean and variance of ``shape``-d samples (SB3's, with a run axis)."""

    def __init__(self, num_runs: int, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros((num_runs, *shape), dtype=np.float64)
        self.var = np.ones((num_runs, *shape), dtype=np.float64)
        self.count = np.full(num_runs, epsilon, dtype=np.float64)

    def update(self, x_RN: np.ndarray, mask_RN: Optional[np.ndarray] = None) -> None:
        """Run k merges its rows ``x_RN[k]`` (those where ``mask_RN[k]``); a run without one keeps its statistics.

        All runs in one expression: a masked-out row is a 0 in the sums, which leaves each run's sums
        those of its own rows, added in the same order as ``np.mean``/``np.var`` over its batch (a
        reduction over the rows' axis adds them one after another), so the same numbers."""
        x_RN = np.asarray(x_RN, dtype=np.float64)
        mask_RN = np.ones(x_RN.shape[:2], dtype=bool) if mask_RN is None else np.asarray(mask_RN, dtype=bool)
        n_R = np.count_nonzero(mask_RN, axis=1)
        if not np.count_nonzero(n_R):
            return
        mask = mask_RN.reshape(*mask_RN.shape, *(1,) * (x_RN.ndim - 2))
        n = np.maximum(n_R, 1).reshape(-1, *(1,) * (x_RN.ndim - 2))  # a run without rows: anything finite
        batch_mean = np.where(mask, x_RN, 0.0).sum(axis=1) / n  # np.mean: the sum, then / count
        deviation = np.where(mask, x_RN - batch_mean[:, None], 0.0)  # np.var: (x - mean)^2 summed, / count
        batch_var = np.multiply(deviation, deviation).sum(axis=1) / n
        self._merge(n_R > 0, batch_mean, batch_var, n_R)

    def _merge(self, merging_R: np.ndarray, batch_mean: np.ndarray, batch_var: np.ndarray,
               batch_count_R: np.ndarray) -> None:
        # SB3's update_from_moments, term for term, so that the numbers round as SB3's
        column = (-1, *(1,) * (self.mean.ndim - 1))
        mean, var, count = self.mean, self.var, self.count.reshape(column)
        batch_count = batch_count_R.reshape(column)
        delta = batch_mean - mean
        tot_count = count + batch_count
        new_mean = mean + delta * batch_count / tot_count
        m_a = var * count
        m_b = batch_var * batch_count
        m_2 = m_a + m_b + np.square(delta) * count * batch_count / (count + batch_count)
        merging = merging_R.reshape(column)
        self.var = np.where(merging, m_2 / (count + batch_count), var)
        self.mean = np.where(merging, new_mean, mean)
        self.count = np.where(merging_R, batch_count_R + self.count, self.count)

    def state_dict(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}mean": self.mean.copy(), f"{prefix}var": self.var.copy(), f"{prefix}count": self.count.copy()}

    def load_state_dict(self, state: dict[str, Any], prefix: str) -> None:
        for name in ("mean", "var", "count"):
            getattr(self, name)[...] = np.asarray(state[f"{prefix}{name}"], dtype=np.float64)


class Normalizer:
    """``VecNormalize`` per run for ``(R, E, O)`` observations and ``(R, E)`` rewards (module
    docstring); ``obs``/``reward`` switch each part on."""

    def __init__(self, num_runs: int, envs_per_run: int, obs_size: int, *, obs: bool, reward: bool, gamma: float,
                 clip_obs: float = 10.0, clip_reward: float = 10.0, epsilon: float = 1e-8):
        self.obs, self.reward, self.gamma = obs, reward, gamma
        self.clip_obs, self.clip_reward, self.epsilon = clip_obs, clip_reward, epsilon
        self.obs_rms = RunningMeanStd(num_runs, (obs_size,))
        self.ret_rms = RunningMeanStd(num_runs)
        self.returns_RE = np.zeros((num_runs, envs_per_run))  # each env's discounted return so far
        # an env whose episode ended on the last step: its next observation is the ended one again
        self.stale_RE = np.zeros((num_runs, envs_per_run), dtype=bool)

    def observe(self, obs_REO: np.ndarray) -> np.ndarray:
        """A training step's observations normalised, the statistics first updated with them."""
        if not self.obs:
            return obs_REO
        self.obs_rms.update(obs_REO, ~self.stale_RE)
        return self.normalize_obs(obs_REO)

    def normalize_obs(self, obs_REO: np.ndarray) -> np.ndarray:
        """Normalised with the statistics as they are (evaluation, next observations)."""
        if not self.obs:
            return obs_REO
        std = np.sqrt(self.obs_rms.var + self.epsilon)[:, None]
        return np.clip((np.asarray(obs_REO, dtype=np.float64) - self.obs_rms.mean[:, None]) / std,
                       -self.clip_obs, self.clip_obs)

    def normalize_run(self, k: int, obs_NO: np.ndarray) -> np.ndarray:
        """Run k's statistics on N observations of its own (frozen)."""
        if not self.obs:
            return obs_NO
        std = np.sqrt(self.obs_rms.var[k] + self.epsilon)
        return np.clip((np.asarray(obs_NO, dtype=np.float64) - self.obs_rms.mean[k]) / std, -self.clip_obs, self.clip_obs)

    def scale_reward(self, reward_RE: np.ndarray, valid_RE: np.ndarray, ended_RE: np.ndarray) -> np.ndarray:
        """The step's rewards scaled (where ``valid_RE``: a transition), the return statistics
        first updated; ``ended_RE`` restarts the returns and marks the next observations stale."""
        valid_RE, ended_RE = np.asarray(valid_RE, dtype=bool), np.asarray(ended_RE, dtype=bool) & valid_RE
        self.stale_RE = ended_RE.copy()
        if not self.reward:
            return reward_RE
        reward = np.asarray(reward_RE, dtype=np.float64)
        self.returns_RE = np.where(valid_RE, self.returns_RE * self.gamma + reward, self.returns_RE)
        self.ret_rms.update(self.returns_RE, valid_RE)
        scaled = np.clip(reward / np.sqrt(self.ret_rms.var + self.epsilon)[:, None], -self.clip_reward, self.clip_reward)
        self.returns_RE[ended_RE] = 0.0
        return np.where(valid_RE, scaled, 0.0)

    def state_dict(self) -> dict[str, np.ndarray]:
        """Per-run arrays (run axis first): saved agents keep the statistics that evaluation uses."""
        return {**self.obs_rms.state_dict("obs_rms."), **self.ret_rms.state_dict("ret_rms."),
                "norm_returns_RE": self.returns_RE.copy(), "norm_stale_RE": self.stale_RE.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "obs_rms.mean" not in state:
            raise ValueError("the state has no normalisation statistics (obs_rms.*), which the agent's "
                             "normalize_obs/normalize_reward need")
        self.obs_rms.load_state_dict(state, "obs_rms.")
        self.ret_rms.load_state_dict(state, "ret_rms.")
        if "norm_returns_RE" in state:  # absent from a saved agent's file if evaluation drops it: not needed there
            self.returns_RE[...] = np.asarray(state["norm_returns_RE"])
            self.stale_RE[...] = np.asarray(state["norm_stale_RE"], dtype=bool)
