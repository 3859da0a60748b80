"""Value-based acting (rl_lab/agents/value_based.py): epsilon-greedy with per-run
streams and random tie-breaking, the first-maximiser greedy, and which generator
feeds each agent's exploration stream."""

from __future__ import annotations

import copy

import gymnasium
import numpy as np
import pytest
import torch

from rl_lab.agents.base import UniformStreams
from rl_lab.agents.dqn import DQN
from rl_lab.agents.linear_q import LinearQ
from rl_lab.agents.tabular_q import TabularQ
from rl_lab.agents.value_based import ValueBasedAgent, epsilon_greedy, first_maximiser
from rl_lab.config import DQNConfig, LinearQConfig, TabularQConfig
from rl_lab_sarsa.agent import Sarsa
from rl_lab_sarsa.config import SarsaConfig

N = 20000  # samples for the frequency checks
RUNS = 500  # the agents' runs drawing them


class FixedQ(ValueBasedAgent):
    """The same action values at every observation."""

    def __init__(self, q_A, num_runs, seed=0, torch_values=False, **kwargs):
        super().__init__(config=None, observation_space=gymnasium.spaces.Box(-1.0, 1.0, (1,)),
                         action_space=gymnasium.spaces.Discrete(len(q_A)), num_runs=num_runs,
                         rngs=[np.random.default_rng(seed + k) for k in range(num_runs)], **kwargs)
        self.q_RA = np.tile(np.asarray(q_A, dtype=np.float32), (num_runs, 1))
        self.torch_values = torch_values

    def action_values(self, obs_RO):
        return torch.as_tensor(self.q_RA) if self.torch_values else self.q_RA


def counts(actions, n_actions):
    return np.bincount(actions, minlength=n_actions) / actions.size


# ------------------------------------------------------------- the function
def test_greedy_tie_break_is_uniform():
    q = np.zeros((N, 4))
    q[:, 3] = -1.0  # three tied maxima
    u = np.random.default_rng(0).random((N, 2))
    c = np.bincount(epsilon_greedy(q, np.zeros(N), u), minlength=4)
    assert c[3] == 0
    np.testing.assert_allclose(c[:3] / N, 1 / 3, atol=0.02)


def test_exploration_rate_follows_epsilon():
    q = np.tile([0.0, 1.0], (N, 1))  # greedy action is 1
    u = np.random.default_rng(1).random((N, 2))
    actions = epsilon_greedy(q, np.full(N, 0.4), u)
    # action 0 only when exploring and the random draw picks 0: 0.4 * 0.5
    assert np.mean(actions == 0) == pytest.approx(0.2, abs=0.01)


def test_first_maximiser_of_numpy_and_torch_values():
    q = np.array([[0.0, 2.0, 2.0], [1.0, 1.0, 0.0], [-1.0, -3.0, -1.0]], dtype=np.float32)
    assert first_maximiser(q).tolist() == [1, 0, 0]
    assert first_maximiser(torch.as_tensor(q)).tolist() == [1, 0, 0]
    assert isinstance(first_maximiser(torch.as_tensor(q)), np.ndarray)


# ---------------------------------------------------------------- the agent
def acts(agent, epsilon, steps=N // RUNS):
    """N actions: ``steps`` acts of the agent's RUNS runs (N runs each with a 4096-step stream
    block would allocate 1.3 GB)."""
    return np.concatenate([agent.act(np.zeros((RUNS, 1)), np.full(RUNS, epsilon)) for _ in range(steps)])


def test_act_breaks_ties_uniformly_over_the_maximisers_only():
    agent = FixedQ([1.0, 3.0, 0.0, 3.0, 3.0], num_runs=RUNS)
    c = counts(acts(agent, 0.0), 5)
    assert c[0] == c[2] == 0
    np.testing.assert_allclose(c[[1, 3, 4]], 1 / 3, atol=0.02)


@pytest.mark.parametrize("torch_values", [False, True])
def test_act_with_epsilon_one_is_uniform_over_all_actions(torch_values):
    agent = FixedQ([0.0, 5.0, 1.0, 2.0], num_runs=RUNS, torch_values=torch_values)
    c = counts(acts(agent, 1.0), 4)
    np.testing.assert_allclose(c, 1 / 4, atol=0.02)  # the maximiser no more often than the others


@pytest.mark.parametrize("torch_values", [False, True])
def test_greedy_is_the_first_maximiser_and_consumes_no_stream(torch_values):
    agent = FixedQ([1.0, 3.0, 3.0], num_runs=3, torch_values=torch_values)
    before = copy.deepcopy(agent._explore.state_dict())
    for _ in range(5):
        assert agent.greedy(np.zeros((3, 1))).tolist() == [1, 1, 1]
    after = agent._explore.state_dict()
    assert after["pos"] == before["pos"] and after["rngs"] == before["rngs"]
    # and acting afterwards draws exactly what it would have without the greedy calls
    fresh = FixedQ([1.0, 3.0, 3.0], num_runs=3, torch_values=torch_values)
    eps = np.array([0.0, 0.5, 1.0])
    for _ in range(10):
        np.testing.assert_array_equal(agent.act(np.zeros((3, 1)), eps), fresh.act(np.zeros((3, 1)), eps))


def test_act_draws_two_uniforms_per_run_from_the_given_generators():
    own = FixedQ([0.0, 0.0, 0.0], num_runs=2, seed=0)
    given = FixedQ([0.0, 0.0, 0.0], num_runs=2, seed=0,
                   explore_rngs=[np.random.default_rng(7), np.random.default_rng(8)])
    mirror = UniformStreams([np.random.default_rng(7), np.random.default_rng(8)], per_step=2)
    eps = np.array([0.3, 0.9])
    for _ in range(5):
        np.testing.assert_array_equal(given.act(np.zeros((2, 1)), eps), epsilon_greedy(given.q_RA, eps, mirror.next()))
    assert own._explore.rngs[0] is own.rngs[0]  # default: the runs' own generators
    with pytest.raises(ValueError, match="1 exploration generators for 2 runs"):
        FixedQ([0.0], num_runs=2, explore_rngs=[np.random.default_rng(0)])


def test_the_stream_state_round_trips_under_explore():
    a = FixedQ([0.0, 0.0], num_runs=3)
    obs, eps = np.zeros((3, 1)), np.full(3, 0.5)
    a.act(obs, eps)
    state = copy.deepcopy(a.state_dict())
    assert set(state) == {"explore"}
    expected = [a.act(obs, eps) for _ in range(5)]
    b = FixedQ([0.0, 0.0], num_runs=3, seed=100)
    b.load_state_dict(state)
    np.testing.assert_array_equal([b.act(obs, eps) for _ in range(5)], expected)


# --------------------------------------- each agent's generator (numbers unchanged)
def _box(d):
    return gymnasium.spaces.Box(-1.0, 1.0, shape=(d,))


def _agents(runs):
    rngs = lambda: [np.random.default_rng(10 + k) for k in range(runs)]  # noqa: E731
    common = dict(observation_space=_box(2), action_space=gymnasium.spaces.Discrete(3), num_runs=runs)
    grid = dict(bins=[2, 2], bounds=[[-1.0, 1.0]] * 2)
    return {
        "tabular_q": (TabularQ(config=TabularQConfig(**grid), rngs=rngs(), **common), rngs()),
        "linear_q": (LinearQ(config=LinearQConfig(features="raw"), rngs=rngs(), **common), rngs()),
        "sarsa": (Sarsa(config=SarsaConfig(**grid), rngs=rngs(), **common), rngs()),
        # dqn: the second of three spawned children of each run's generator
        "dqn": (DQN(config=DQNConfig(hidden=[8], batch_size=2, buffer_size=10), rngs=rngs(), **common),
                [rng.spawn(3)[1] for rng in rngs()]),
    }


@pytest.mark.parametrize("name", ["tabular_q", "linear_q", "sarsa", "dqn"])
def test_each_agent_explores_from_its_own_stream_with_the_shared_rule(name):
    """act == epsilon_greedy(action values, epsilon, the stream of the agent's generator):
    tabular_q, linear_q and sarsa draw from the runs' generators, dqn from a spawned child."""
    runs = 4
    agent, explore_rngs = _agents(runs)[name]
    assert isinstance(agent, ValueBasedAgent) or name == "dqn"  # dqn: the off-policy base, the same rule
    mirror = UniformStreams(explore_rngs, per_step=2)
    rng = np.random.default_rng(0)
    for _ in range(6):
        obs = rng.uniform(-1.0, 1.0, size=(runs, 2)).astype(np.float32)
        eps = rng.uniform(size=runs)
        q_RA = np.asarray(agent.q_values(obs[:, None, :])[:, 0])
        expected = epsilon_greedy(q_RA.astype(np.float32) if name == "dqn" else q_RA, eps, mirror.next())
        np.testing.assert_array_equal(agent.act(obs, eps), expected)
        np.testing.assert_array_equal(agent.greedy(obs), q_RA.argmax(axis=1))
    assert "explore" in agent.state_dict()


def test_the_two_action_epsilon_greedy_picks_what_explore_and_the_general_greedy_pick():
    """Ties, NaNs, strict orders; epsilon 0, 1 and between; u on both sides of 0.5 and at it."""
    from rl_lab.agents.value_based import explore, tie_broken_greedy, two_action_epsilon_greedy

    rng = np.random.default_rng(1)
    n = 20_000
    q = rng.integers(-2, 3, size=(n, 2)).astype(np.float64)
    q[rng.random(n) < 0.1, rng.integers(2)] = np.nan
    u = rng.random((n, 2))
    u[:4, 1] = [0.0, 0.4999999999, 0.5, 0.9999999999]
    epsilon = rng.choice([0.0, 1.0, 0.3], size=n)
    want = explore(tie_broken_greedy(q, u[:, 1]), epsilon, u, 2)
    np.testing.assert_array_equal(two_action_epsilon_greedy(q, epsilon, u), want)
    explored = u[:, 0] < epsilon
    assert explored.sum() > 1000 and (~explored & (q[:, 0] == q[:, 1])).sum() > 1000  # both shortcuts taken
