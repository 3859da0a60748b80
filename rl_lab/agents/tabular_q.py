"""Tabular Q-learning on a uniform grid of bins, for all runs at once.

Each observation dimension d is clipped to ``[low_d, high_d]`` and cut into
``bins_d`` equal cells; the cell indices form one flat state index. The
update is the DPOAC paper's eq. (5) (Duby, Runions-Kahler, Enerson and
Susanto, "Machine Learning Methods for Control of a Double Pendulum on A
Cart", 2022, sec. 5.2.2) with a discount:

    Q(s, a) <- (1 - alpha) Q(s, a) + alpha (r + gamma max_a' Q(s', a'))

with no bootstrap when the episode terminated (a time-limit truncation does
bootstrap: the state after it is not terminal).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rl_lab.agents.base import Transitions, per_dimension, require_discrete
from rl_lab.agents.value_based import ValueBasedAgent
from rl_lab.config import ConfigError, TabularQConfig
from rl_lab.batched.numerics import like


DEFAULT_BINS = 10  # per dimension, where neither agent.bins nor env.bins is given


class Discretizer:
    """Maps (..., D) observations to flat cell indices of a ``bins`` grid.

    >>> d = Discretizer(bins=[2, 3], low=[0.0, 0.0], high=[1.0, 3.0])
    >>> d(np.array([[0.1, 0.5], [0.9, 2.5], [5.0, -1.0]])).tolist()
    [0, 5, 3]
    """

    def __init__(self, *, bins: list[int], low: list[float], high: list[float]):
        self.bins = np.asarray(bins, dtype=np.int64)
        self.low = np.asarray(low, dtype=np.float64)
        self.width = np.asarray(high, dtype=np.float64) - self.low
        # row-major strides: the last dimension varies fastest
        self.strides = np.concatenate([np.cumprod(self.bins[::-1])[::-1][1:], [1]])
        self.n_states = int(np.prod(self.bins))
        # the cell arithmetic in floats, which hold these whole numbers exactly (one dot product
        # instead of an integer matrix product); the floats' product stays below 2**53
        self._bins_f, self._last_f, self._strides_f = (self.bins.astype(np.float64), (self.bins - 1).astype(np.float64),
                                                      self.strides.astype(np.float64))
        self._by_shape: dict[tuple[int, ...], tuple[np.ndarray, ...]] = {}
        if self.n_states >= 2**53:
            raise ValueError(f"a grid of {self.n_states} cells cannot be indexed")

    @classmethod
    def for_agent(cls, config: Any, env_config: Any, observation_space) -> "Discretizer":
        """From an agent config's ``bins``/``bounds`` (null: the env's; bins neither gives:
        ``DEFAULT_BINS`` per dimension), checked against the observation."""
        n_dims = int(np.prod(observation_space.shape))
        low, high = zip(*per_dimension("bounds", config.bounds, env_config, n_dims, space=observation_space))
        if config.bins is None and getattr(env_config, "bins", None) is None:
            bins = [DEFAULT_BINS] * n_dims
        else:
            bins = per_dimension("bins", config.bins, env_config, n_dims, broadcast=True)
        return cls(bins=bins, low=list(low), high=list(high))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.cells(obs).dot(self._strides_f).astype(np.int64)

    def cells(self, obs: np.ndarray) -> np.ndarray:
        """Each dimension's cell index, ``(..., D)``, as floats (which hold them exactly)."""
        low, width, bins, zero, last = self._operands(obs.shape)
        cell = np.floor((obs.astype(np.float64) - low) / width * bins)
        return np.minimum(np.maximum(cell, zero), last)

    def _operands(self, shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
        """The grid's per-dimension numbers, as arrays of the observations' ``shape`` where that
        is small (:func:`rl_lab.batched.numerics.like`); the same values, so the same cells."""
        got = self._by_shape.get(shape)
        if got is None:
            got = like((self.low, self.width, self._bins_f, np.zeros_like(self.low), self._last_f), shape)
            if len(self._by_shape) < 64:  # the few shapes a run meets (all runs, some, evaluation's)
                self._by_shape[shape] = got
        return got


class TabularQ(ValueBasedAgent):
    """Q table ``q_RSA`` (runs x states x actions) over a discretised state."""

    observations = "bounded Box, or env.bounds"  # the grid needs [low, high] per dimension (rl-lab-info)

    def __init__(self, **kwargs):
        # keyword-only: config, observation_space, action_space, num_runs, rngs, env_config;
        # the exploration stream draws from the runs' own generators
        super().__init__(**kwargs)
        config: TabularQConfig = self.config
        self.discretize = Discretizer.for_agent(config, self.env_config, self.observation_space)
        n_actions = require_discrete(self.action_space, "tabular_q")
        n_cells = self.discretize.n_states * n_actions * self.num_runs
        if n_cells > 200_000_000:
            raise ConfigError(
                f"agent.bins={self.discretize.bins.tolist()} makes a table of {n_cells:,} entries over "
                f"{self.num_runs} runs; use fewer bins"
            )
        if config.bins is None and getattr(self.env_config, "bins", None) is None:  # the summary says so
            self.notes = [f"agent.bins: neither agent.bins nor env.bins is set, so a grid of {DEFAULT_BINS} bins per "
                          f"dimension ({self.discretize.n_states:,} states) over env.bounds; set agent.bins to change it"]
        self.alpha, self.gamma = config.alpha, config.gamma
        # the update's numbers for a step where every run learns, one per run (rl_lab.batched.numerics.like);
        # the discount by termination, looked up (index 1: terminated, no bootstrap)
        self._every_run = like((np.array([1.0 - config.alpha]), np.array([config.alpha])), (self.num_runs,))
        self._discount = np.array([config.gamma, 0.0])
        self.q_RSA = np.full((self.num_runs, self.discretize.n_states, n_actions), config.init_q, dtype=np.float64)
        # the hot path indexes the table as one flat array (a view): numpy's one-index take and put
        # cost a fraction of its (run, state, action) fancy indexing. Row k's cell s, action a is
        # k S A + s A + a; the first two terms come out of the grid's dot product (exact in floats)
        self._q = self.q_RSA.reshape(-1)
        self.n_actions = n_actions
        self._strides_A = self.discretize.strides.astype(np.float64) * n_actions
        self._offset_R = np.arange(self.num_runs) * float(self.discretize.n_states * n_actions)
        self._actions_A = np.arange(n_actions)
        self._run_R = np.arange(self.num_runs)
        # the flat indices last found, and of which array: act's, for the learn of the same step, and
        # learn's next observations, for the act of the next step. The runner hands on the very
        # arrays (the env makes new ones each step), so the same object holds the same
        # observations; a memo is used once, by the next call, then forgotten
        self._memo: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def memory_bytes(cls, *, config: Any, observation_space: Any, action_space: Any, num_runs: int,
                     env_config: Any, **kwargs: Any) -> int:
        cells = Discretizer.for_agent(config, env_config, observation_space).n_states * int(action_space.n)
        return super().memory_bytes(num_runs=num_runs) + num_runs * cells * 8

    def action_values(self, obs_RO: np.ndarray) -> np.ndarray:
        i_R = self._first(obs_RO)
        self._memo = (obs_RO, i_R)
        return self._q[i_R[:, None] + self._actions_A]

    def _first(self, obs_RO: np.ndarray, offset_R: np.ndarray | None = None) -> np.ndarray:
        """Each row's flat index of (its run, its cell, action 0), or the memo's if it was found
        for this very array; ``offset_R``: the rows' runs' offsets, where they are not all runs."""
        memo, self._memo = self._memo, None
        if memo is not None and memo[0] is obs_RO:
            return memo[1]
        offset_R = self._offset_R if offset_R is None else offset_R
        return (self.discretize.cells(obs_RO).dot(self._strides_A) + offset_R).astype(np.int64)

    def q_values(self, obs_RNO: np.ndarray) -> np.ndarray:
        return self.q_RSA[self._run_R[:, None], self.discretize(obs_RNO)]

    # a greedy action is a table lookup and an argmax per observation: no float arithmetic that a
    # batch of rows could round differently, so greedy evaluation plays its episodes side by side
    greedy_rows_exact = True

    def greedy_rows(self, obs_RMO: np.ndarray, live_RM: np.ndarray) -> np.ndarray:
        return np.where(live_RM, self.q_values(obs_RMO).argmax(axis=-1), 0)

    def learn(self, batch: Transitions) -> None:
        learning = np.count_nonzero(batch.mask_R)
        if learning == 0:
            return
        if learning == self.num_runs:  # every run has a transition: no rows to pick out
            obs, next_obs, a, term, reward = (batch.obs_RO, batch.next_obs_RO, batch.action_R, batch.terminated_R,
                                              batch.reward_R)
            offset, (keep, alpha) = None, self._every_run
        else:
            run = batch.mask_R.nonzero()[0]
            obs, next_obs, a, term, reward = (batch.obs_RO[run], batch.next_obs_RO[run], batch.action_R[run],
                                              batch.terminated_R[run], batch.reward_R[run])
            offset, keep, alpha = self._offset_R[run], 1.0 - self.alpha, self.alpha
        i, i_next = self._first(obs, offset), self._first(next_obs, offset)
        if offset is None:  # the arrays the next act will see
            self._memo = (next_obs, i_next)
        if self.n_actions == 2:
            best = np.maximum(self._q[i_next], self._q[i_next + 1])
        else:
            best = np.maximum.reduce(self._q[i_next[:, None] + self._actions_A], axis=1)
        # r + gamma (1 - terminated) max_a' Q(s', a'): no bootstrap from a terminal state
        target = reward.astype(np.float64) + self._discount[np.asarray(term, dtype=bool).view(np.uint8)] * best
        # one transition per run, so (run, s, a) never repeats within a step
        sa = i + a
        self._q[sa] = keep * self._q[sa] + alpha * target

    def state_dict(self) -> dict[str, Any]:
        return {"q_RSA": self.q_RSA.copy(), **super().state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.q_RSA[...] = state["q_RSA"]
        super().load_state_dict(state)
