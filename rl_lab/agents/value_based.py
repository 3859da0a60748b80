"""Acting on action values: epsilon-greedy with per-run streams and random tie-breaking.

:class:`ValueBasedAgent` is the one place where an agent that has Q values
turns them into actions. A subclass supplies :meth:`ValueBasedAgent.action_values`,
the ``(R, A)`` values of every run at its current observation, and gets

* ``act(obs_RO, epsilon_R)``: :func:`epsilon_greedy` on those values, fed
  by one exploration stream per run (two uniforms per run per call);
* ``greedy(obs_RO)``: the first maximiser of each row, with no random number
  drawn, so evaluation leaves the exploration streams where training left them;
* ``state_dict()`` / ``load_state_dict()``: the stream's position under the key
  ``"explore"`` (subclasses add their learned state and call ``super()``).

Used by ``tabular_q``, ``linear_q`` and the SARSA example plugin; ``dqn`` (on the off-policy
base) and the plugin guide's expected SARSA act with :func:`epsilon_greedy`.
"""

from __future__ import annotations

import sys
from typing import Any, Sequence

import numpy as np

from rl_lab.agents.base import Agent, UniformStreams


def explore(action_R: np.ndarray, epsilon_R: np.ndarray | float, u_R2: np.ndarray, n_actions: int) -> np.ndarray:
    """Each run's ``action_R``, or with probability ``epsilon_R`` a uniformly random action
    of ``n_actions``: column 0 of ``u_R2`` decides, column 1 picks the random action.

    >>> explore(np.array([1, 1]), 0.5, np.array([[0.2, 0.1], [0.7, 0.1]]), 3).tolist()
    [0, 1]
    """
    random_R = np.minimum((u_R2[:, 1] * n_actions).astype(np.int64), n_actions - 1)
    return np.where(u_R2[:, 0] < epsilon_R, random_R, action_R)


def epsilon_greedy(q_RA: np.ndarray, epsilon_R: np.ndarray, u_R2: np.ndarray) -> np.ndarray:
    """Epsilon-greedy actions with uniform tie-breaking among maximal Q values.

    The DPOAC paper (sec. 5.2.1) breaks ties at random; argmax would always
    pick the first action, which biases an all-zero initial table. ``u_R2``
    holds two uniforms per run: column 0 decides explore vs exploit, column 1
    picks the random action or the tied maximiser.

    >>> q = np.array([[1.0, 3.0, 3.0], [5.0, 0.0, 0.0]])
    >>> epsilon_greedy(q, np.zeros(2), np.array([[0.5, 0.9], [0.5, 0.1]])).tolist()
    [2, 0]
    >>> epsilon_greedy(q, np.ones(2), np.array([[0.5, 0.1], [0.5, 0.9]])).tolist()
    [0, 2]
    """
    n_actions = q_RA.shape[1]
    if n_actions == 2:
        return two_action_epsilon_greedy(q_RA, epsilon_R, u_R2)
    return explore(tie_broken_greedy(q_RA, u_R2[:, 1]), epsilon_R, u_R2, n_actions)


def tie_broken_greedy(q_RA: np.ndarray, u_R: np.ndarray) -> np.ndarray:
    """Each row's maximiser; among tied ones, the ``int(u n_ties)``-th (uniform for u ~ U[0, 1)).

    >>> tie_broken_greedy(np.array([[1.0, 3.0, 3.0], [5.0, 0.0, 0.0]]), np.array([0.9, 0.1])).tolist()
    [2, 0]
    """
    ties_RA = q_RA == np.maximum.reduce(q_RA, axis=1, keepdims=True)
    count_RA = np.cumsum(ties_RA, axis=1)  # the last column counts the ties
    n_ties_R = count_RA[:, -1]
    pick_R = np.minimum((u_R * n_ties_R).astype(np.int64), n_ties_R - 1)
    # index of the pick_R-th True in each row
    return np.argmax(count_RA > pick_R[:, None], axis=1)


def two_action_epsilon_greedy(q_R2: np.ndarray, epsilon_R: np.ndarray | float, u_R2: np.ndarray) -> np.ndarray:
    """:func:`epsilon_greedy` for two actions (CartPole's hot path), the same action for every
    input (tests/test_value_based.py) in fewer array operations. With two actions the random
    action ``int(2 u)`` and a tie's pick are both ``u >= 0.5`` of the same uniform (column 1),
    so exploring and a tie give one expression, and otherwise the larger value's action.

    >>> two_action_epsilon_greedy(np.array([[1.0, 3.0], [2.0, 2.0], [1.0, 3.0]]), np.array([0.0, 0.0, 1.0]),
    ...                           np.array([[0.5, 0.2], [0.5, 0.7], [0.5, 0.2]])).tolist()
    [1, 1, 0]
    """
    q0, q1, u_R = q_R2[:, 0], q_R2[:, 1], u_R2[:, 1]
    return np.where((u_R2[:, 0] < epsilon_R) | (q0 == q1), u_R >= 0.5, q1 > q0).astype(np.int64)


def _torch_tensor(q_RA: Any) -> bool:
    # a torch tensor can only exist if torch was imported: this keeps torch out of
    # the import of the numpy agents
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(q_RA, torch.Tensor)


def first_maximiser(q_RA: Any) -> np.ndarray:
    """Index of the first maximal value of each row, as int64 numpy.

    A torch tensor is reduced by torch on its own device (``argmax`` over
    ``dim=1``) and only the ``(R,)`` indices are copied back.

    >>> first_maximiser(np.array([[0.0, 2.0, 2.0], [1.0, 1.0, 0.0]])).tolist()
    [1, 0]
    """
    if _torch_tensor(q_RA):
        return q_RA.argmax(dim=1).cpu().numpy()
    return np.asarray(q_RA).argmax(axis=1)


def as_numpy(q_RA: Any) -> np.ndarray:
    """``q_RA`` as a numpy array (a torch tensor is copied to the CPU, dtype kept)."""
    return q_RA.cpu().numpy() if _torch_tensor(q_RA) else np.asarray(q_RA)


class ValueBasedAgent(Agent):
    """An :class:`~rl_lab.agents.base.Agent` that acts epsilon-greedily on its action values.

    Constructed with the :class:`Agent` keywords plus, optionally,
    ``explore_rngs``: the generators of the exploration stream, one per run
    (default: the runs' own ``rngs``; DQN passes a spawned child of each, so
    that its weight init and replay sampling have streams of their own).

    Subclasses implement :meth:`action_values`; one that needs the chosen
    actions for more than acting (SARSA's pending update) calls
    :meth:`choose` on values it computed itself.
    """

    def __init__(self, *, explore_rngs: Sequence[np.random.Generator] | None = None, **agent_kwargs: Any):
        super().__init__(**agent_kwargs)
        rngs = self.rngs if explore_rngs is None else list(explore_rngs)
        if len(rngs) != self.num_runs:
            raise ValueError(f"got {len(rngs)} exploration generators for {self.num_runs} runs")
        # two uniforms per run per act: explore-or-not, then the action (see epsilon_greedy)
        self._explore = UniformStreams(rngs, per_step=2)

    @classmethod
    def memory_bytes(cls, *, num_runs: int, **kwargs: Any) -> int:
        return num_runs * UniformStreams.BLOCK * 2 * 8  # the exploration stream's block of uniforms

    def action_values(self, obs_RO: np.ndarray) -> Any:
        """``(R, A)`` action values of every run at its own observation: a numpy
        array, or a torch tensor (the greedy action is then its torch argmax)."""
        raise NotImplementedError(f"{type(self).__name__} must implement action_values")

    def choose(self, q_RA: Any, epsilon_R: np.ndarray) -> np.ndarray:
        """Epsilon-greedy actions for the values ``q_RA``; draws this call's two
        uniforms per run from the exploration stream."""
        return epsilon_greedy(as_numpy(q_RA), epsilon_R, self._explore.next())

    def act(self, obs_RO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        return self.choose(self.action_values(obs_RO), epsilon_R)

    def greedy(self, obs_RO: np.ndarray) -> np.ndarray:
        # deterministic, the first maximiser: no exploration stream consumed, so
        # evaluating between training episodes does not shift training's draws
        return first_maximiser(self.action_values(obs_RO))

    def state_dict(self) -> dict[str, Any]:
        return {"explore": self._explore.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        # optional: a saved single run (agents/run-<k>.npz) has no stream position
        if "explore" in state:
            self._explore.load_state_dict(state["explore"])
