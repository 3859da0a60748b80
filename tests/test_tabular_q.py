"""Tabular Q: the update on hand-computed transitions, discretisation, exploration."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from rl_lab.agents.base import Transitions, UniformStreams
from rl_lab.agents.tabular_q import Discretizer, TabularQ
from rl_lab.config import ConfigError, TabularQConfig


def make_agent(runs=2, alpha=0.5, gamma=0.9, bins=(2,), init_q=0.0):
    space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,))
    cfg = TabularQConfig(alpha=alpha, gamma=gamma, bins=list(bins), bounds=[[-1.0, 1.0]], init_q=init_q)
    rngs = [np.random.default_rng(i) for i in range(runs)]
    return TabularQ(config=cfg, observation_space=space, action_space=gymnasium.spaces.Discrete(2), num_runs=runs, rngs=rngs)


def batch(obs, action, reward, next_obs, terminated, truncated, mask):
    return Transitions(
        np.array(obs, dtype=float)[:, None],
        np.array(action),
        np.array(reward, dtype=float),
        np.array(next_obs, dtype=float)[:, None],
        np.array(terminated),
        np.array(truncated),
        np.array(mask),
    )


def test_update_matches_hand_computation():
    agent = make_agent()
    # state cells: obs -0.5 -> cell 0, obs +0.5 -> cell 1
    agent.q_RSA[:, 1] = [2.0, 4.0]  # Q(s', .) of both runs
    agent.learn(batch([-0.5, -0.5], [1, 0], [1.0, 1.0], [0.5, 0.5], [False, False], [False, False], [True, True]))
    # (1 - 0.5) * 0 + 0.5 * (1 + 0.9 * max(2, 4)) = 2.3
    assert agent.q_RSA[0, 0, 1] == pytest.approx(2.3)
    assert agent.q_RSA[1, 0, 0] == pytest.approx(2.3)
    assert agent.q_RSA[0, 0, 0] == 0.0 and agent.q_RSA[1, 0, 1] == 0.0


def test_termination_does_not_bootstrap_truncation_does():
    agent = make_agent()
    agent.q_RSA[:, 1] = [2.0, 4.0]
    agent.learn(batch([-0.5, -0.5], [1, 1], [1.0, 1.0], [0.5, 0.5], [True, False], [False, True], [True, True]))
    assert agent.q_RSA[0, 0, 1] == pytest.approx(0.5)  # terminated: 0.5 * 1
    assert agent.q_RSA[1, 0, 1] == pytest.approx(2.3)  # truncated: bootstraps


def test_masked_rows_do_not_learn():
    agent = make_agent(init_q=1.0)
    before = agent.q_RSA.copy()
    agent.learn(batch([-0.5, 0.5], [0, 1], [5.0, 5.0], [0.5, 0.5], [False, False], [False, False], [False, True]))
    np.testing.assert_array_equal(agent.q_RSA[0], before[0])
    assert agent.q_RSA[1, 1, 1] != before[1, 1, 1]


def test_repeated_updates_converge_to_fixed_point():
    # a terminal self-transition with reward 1: Q -> 1 geometrically, (1 - alpha)^n gap
    agent = make_agent(runs=1, alpha=0.5)
    for _ in range(10):
        agent.learn(batch([0.5], [0], [1.0], [0.5], [True], [False], [True]))
    assert agent.q_RSA[0, 1, 0] == pytest.approx(1 - 0.5**10)


def test_discretizer_cells_and_clipping():
    d = Discretizer(bins=[3, 2], low=[0.0, -1.0], high=[3.0, 1.0])
    cells = d(np.array([[0.5, -0.5], [1.5, 0.5], [2.99, 0.99], [-10.0, 10.0]]))
    assert cells.tolist() == [0, 3, 5, 1]
    assert d.n_states == 6


def test_bins_must_match_observation():
    space = gymnasium.spaces.Box(-1.0, 1.0, shape=(3,))
    cfg = TabularQConfig(bins=[2, 2], bounds=[[-1.0, 1.0]] * 3)
    with pytest.raises(ConfigError, match="agent.bins has 2 entries but the observation has 3"):
        TabularQ(config=cfg, observation_space=space, action_space=gymnasium.spaces.Discrete(2), num_runs=1,
                 rngs=[np.random.default_rng(0)])


def test_uniform_streams_depend_only_on_own_generator():
    a = UniformStreams([np.random.default_rng(5)], per_step=2, block=7)
    b = UniformStreams([np.random.default_rng(9), np.random.default_rng(5)], per_step=2, block=7)
    for _ in range(20):  # crosses block refills
        np.testing.assert_array_equal(a.next()[0], b.next()[1])
