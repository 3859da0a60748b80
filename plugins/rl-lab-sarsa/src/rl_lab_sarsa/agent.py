"""Tabular SARSA for all runs at once, through rl-lab's agent interface.

SARSA (Sutton and Barto 2018, sec. 6.4) is on-policy TD control: the target
of ``Q(s, a)`` uses the action ``a'`` that the epsilon-greedy policy actually
takes next in ``s'``:

    Q(s, a) <- Q(s, a) + alpha (r + gamma Q(s', a') - Q(s, a))

rl-lab calls ``act`` -> env step -> ``learn`` for every step, so ``a'`` is not
known yet when ``learn`` sees the transition. The agent therefore keeps each
run's last transition *pending* and completes its update in the next ``act``,
once ``a'`` is drawn; a' is chosen before Q(s, a) is updated, as in the
textbook's loop. Episode ends are settled in ``learn`` right away:

* terminated: no bootstrap, target ``r``;
* truncated (time limit): the state after it is not terminal, but no action
  will be taken there in this episode, so the target bootstraps with the
  policy's expected value ``(1 - eps) max_a Q(s', a) + eps mean_a Q(s', a)``
  (expected SARSA at the cut; eps is the run's epsilon of that step).

Every array has the run axis first and every operation is vectorised over
runs; run k draws only from ``rngs[k]`` (the exploration stream of
:class:`rl_lab.agents.value_based.ValueBasedAgent`, which also supplies ``greedy``
and random tie-breaking), so run k alone gives bit-for-bit the numbers of run k
in any batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rl_lab.agents.base import Transitions, require_discrete
from rl_lab.agents.tabular_q import Discretizer
from rl_lab.agents.value_based import ValueBasedAgent
from rl_lab.config import ConfigError
from rl_lab_sarsa.config import SarsaConfig

# learned and in-flight state that state_dict() returns, all (R, ...) arrays
_PENDING_KEYS = ("pending_R", "pending_s_R", "pending_a_R", "pending_r_R", "epsilon_R")


class Sarsa(ValueBasedAgent):
    """Q table ``q_RSA`` (runs x states x actions) over a discretised state."""

    def __init__(self, *, config: SarsaConfig, observation_space, action_space, num_runs, rngs, env_config=None):
        super().__init__(
            config=config,
            observation_space=observation_space,
            action_space=action_space,
            num_runs=num_runs,
            rngs=rngs,
            env_config=env_config,
        )
        n_actions = require_discrete(action_space, "sarsa")
        # the same grid as tabular_q: agent.bins / agent.bounds, null taking the env's
        self.discretize = Discretizer.for_agent(config, env_config, observation_space)
        n_cells = self.discretize.n_states * n_actions * num_runs
        if n_cells > 200_000_000:
            raise ConfigError(f"agent.bins={self.discretize.bins.tolist()} makes a table of {n_cells:,} entries over {num_runs} runs; use fewer bins")
        self.alpha, self.gamma = config.alpha, config.gamma
        self.q_RSA = np.full((num_runs, self.discretize.n_states, n_actions), config.init_q, dtype=np.float64)
        self._run_R = np.arange(num_runs)
        # each run's transition waiting for its next action: (s, a, r) of it
        self.pending_R = np.zeros(num_runs, dtype=bool)
        self.pending_s_R = np.zeros(num_runs, dtype=np.int64)
        self.pending_a_R = np.zeros(num_runs, dtype=np.int64)
        self.pending_r_R = np.zeros(num_runs)
        self.epsilon_R = np.ones(num_runs)  # each run's epsilon at its last act (truncation bootstrap)

    def _update(self, run: np.ndarray, s: np.ndarray, a: np.ndarray, target: np.ndarray) -> None:
        # at most one transition per run, so (run, s, a) never repeats within a call
        self.q_RSA[run, s, a] += self.alpha * (target - self.q_RSA[run, s, a])

    def action_values(self, obs_RO: np.ndarray) -> np.ndarray:
        return self.q_RSA[self._run_R, self.discretize(obs_RO)]

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        # not action_values: the pending update below needs the cells s_R too
        s_R = self.discretize(obs_RO)
        action_R = self.choose(self.q_RSA[self._run_R, s_R], epsilon_R)
        self.epsilon_R[:] = epsilon_R
        run = np.flatnonzero(self.pending_R)
        if run.size:
            # obs_RO continues the pending transition's episode: s_R is its s', action_R its a'
            target = self.pending_r_R[run] + self.gamma * self.q_RSA[run, s_R[run], action_R[run]]
            self._update(run, self.pending_s_R[run], self.pending_a_R[run], target)
            self.pending_R[run] = False
        return action_R

    def q_values(self, obs_RNO: np.ndarray) -> np.ndarray:
        return self.q_RSA[self._run_R[:, None], self.discretize(obs_RNO)]

    def learn(self, batch: Transitions) -> None:
        run = np.flatnonzero(batch.mask_R)
        if run.size == 0:
            return
        s = self.discretize(batch.obs_RO[run])
        a = batch.action_R[run]
        r = batch.reward_R[run]
        terminated = batch.terminated_R[run]
        ended = terminated | batch.truncated_R[run]
        if ended.any():
            e = run[ended]
            q_next = self.q_RSA[e, self.discretize(batch.next_obs_RO[e])]
            eps = self.epsilon_R[e]
            v_next = (1.0 - eps) * q_next.max(axis=1) + eps * q_next.mean(axis=1)
            target = r[ended] + self.gamma * np.where(terminated[ended], 0.0, v_next)
            self._update(e, s[ended], a[ended], target)
        go_on = run[~ended]
        self.pending_R[go_on] = True
        self.pending_s_R[go_on] = s[~ended]
        self.pending_a_R[go_on] = a[~ended]
        self.pending_r_R[go_on] = r[~ended]

    def state_dict(self) -> dict[str, Any]:
        state = {"q_RSA": self.q_RSA.copy(), **super().state_dict()}
        state |= {k: getattr(self, k).copy() for k in _PENDING_KEYS}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.q_RSA[...] = state["q_RSA"]
        # the rest is optional: a saved agent (agents/run-<k>.npz) ends on a finished
        # episode, so nothing is pending; a full in-memory state_dict restores all of it
        for k in _PENDING_KEYS:
            if k in state:
                getattr(self, k)[...] = state[k]
        super().load_state_dict(state)
