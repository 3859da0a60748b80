"""SARSA's update, rl-lab's agent contract, and learning CartPole (in-process)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from hydra import compose, initialize_config_module

import rl_lab  # noqa: F401  (registers rl-lab's envs and agents)
from rl_lab.agents.base import Transitions
from rl_lab.config import ConfigError, register_configs, to_object
from rl_lab.experiment import build, train
from rl_lab.saving import load_agents, save_agents
from rl_lab_sarsa.agent import Sarsa
from rl_lab_sarsa.config import SarsaConfig

register_configs()


def make_cfg(*overrides: str):
    """Composed and validated the way `rl-lab <overrides>` does it."""
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        return to_object(compose("config", overrides=["agent=sarsa", *overrides]))


def tiny_agent(runs=1, **cfg):
    """Two cells ([0, 0.5) and [0.5, 1]) of a 1-D observation, two actions."""
    config = SarsaConfig(bins=[2], bounds=[[0.0, 1.0]], alpha=0.5, gamma=0.9, **cfg)
    return Sarsa(
        config=config,
        observation_space=gymnasium.spaces.Box(0.0, 1.0, (1,)),
        action_space=gymnasium.spaces.Discrete(2),
        num_runs=runs,
        rngs=[np.random.default_rng(k) for k in range(runs)],
    )


def step(s, a, r, s_next, *, term=False, trunc=False, mask=True):
    obs = lambda v: np.array([[0.25 + 0.5 * v]])  # noqa: E731  (cell v's centre)
    return Transitions(obs(s), np.array([a]), np.array([float(r)]), obs(s_next),
                       np.array([term]), np.array([trunc]), np.array([mask]))


def test_update_waits_for_the_next_action_and_uses_it_not_the_max():
    agent = tiny_agent()
    agent.q_RSA[0] = [[0.0, 0.0], [10.0, 2.0]]  # in cell 1, action 0 is the greedy one
    agent.learn(step(0, 1, 1.0, 1))
    assert agent.q_RSA[0, 0, 1] == 0.0  # a' is not chosen yet: nothing updated
    # fixed exploration draws: explore (0.0 < epsilon), random action int(0.9 * 2) = 1, the worse one
    agent._explore.next = lambda: np.array([[0.0, 0.9]])
    a_next = agent.act(np.array([[0.75]]), np.ones(1))
    assert a_next.tolist() == [1]
    # on-policy: target 1 + 0.9 * Q(s', a'=1) = 2.8, not Q-learning's 1 + 0.9 * 10
    assert agent.q_RSA[0, 0, 1] == pytest.approx(0.5 * 2.8)


def test_terminal_does_not_bootstrap_and_truncation_bootstraps_the_policy_value():
    agent = tiny_agent()
    agent.q_RSA[0] = [[0.0, 0.0], [4.0, 2.0]]
    agent.act(np.array([[0.25]]), np.array([0.2]))  # records this run's epsilon 0.2
    agent.learn(step(0, 0, 1.0, 1, term=True))
    assert agent.q_RSA[0, 0, 0] == pytest.approx(0.5 * 1.0)
    assert not agent.pending_R.any()
    agent.learn(step(0, 1, 1.0, 1, trunc=True))
    v = 0.8 * 4.0 + 0.2 * 3.0  # (1 - eps) max + eps mean over the actions in s'
    assert agent.q_RSA[0, 0, 1] == pytest.approx(0.5 * (1.0 + 0.9 * v))
    assert not agent.pending_R.any()


def test_masked_rows_are_not_learned():
    agent = tiny_agent()
    agent.learn(step(0, 1, 5.0, 1, term=True, mask=False))
    agent.learn(step(0, 1, 5.0, 1, mask=False))
    assert not agent.q_RSA.any() and not agent.pending_R.any()


def test_default_bins_follow_the_env_and_mismatch_is_a_config_error():
    assert build(make_cfg("runner.runs=1")).agent.q_RSA.shape == (1, 3 * 3 * 8 * 10, 2)
    assert build(make_cfg("env=dpoac", "runner.runs=1")).agent.q_RSA.shape == (1, 3 * 6**4 * 3, 2)
    # neither the agent nor the env gives bins: rl-lab's default grid, 10 per dimension
    assert build(make_cfg("env.bins=null", "runner.runs=1")).agent.q_RSA.shape == (1, 10**4, 2)
    with pytest.raises(ConfigError, match="agent.bins has 2 entries but the observation has 4"):
        build(make_cfg("agent.bins=[3,3]"))
    with pytest.raises(ConfigError, match=r"agent.alpha=0.0 is out of range"):
        make_cfg("agent.alpha=0.0")


@pytest.mark.parametrize("env", ["cartpole", "dpoac"])
def test_tiny_run_is_reproducible(env):
    overrides = [f"env={env}", "runner.runs=2", "runner.episodes=3", "schedule.horizon=100"]
    a = train(build(make_cfg(*overrides)), 3)
    b = train(build(make_cfg(*overrides)), 3)
    assert a.returns_RE.shape == (2, 3) and not np.isnan(a.returns_RE).any()
    np.testing.assert_array_equal(a.returns_RE, b.returns_RE)


def test_run_alone_matches_the_same_run_in_a_batch():
    """Run 2 of seeds 0..3 is seed 2 run alone: nothing leaks between runs."""
    schedule = ["runner.episodes=40", "schedule.horizon=2000"]
    batch = build(make_cfg("runner.runs=4", "runner.seed=0", *schedule))
    alone = build(make_cfg("runner.runs=1", "runner.seed=2", *schedule))
    res_batch, res_alone = train(batch, 40), train(alone, 40)
    np.testing.assert_array_equal(res_batch.returns_RE[2], res_alone.returns_RE[0])
    np.testing.assert_array_equal(batch.agent.q_RSA[2], alone.agent.q_RSA[0])


def test_saved_runs_load_back_with_the_same_greedy_policy(tmp_path):
    cfg = make_cfg("runner.runs=3", "runner.episodes=20", "schedule.horizon=500")
    built = build(cfg)
    train(built, 20)
    paths = save_agents(built.agent, tmp_path, agent_name="sarsa", seeds=built.seeds)
    fresh = build(cfg).agent
    fresh.load_state_dict(load_agents(paths, agent_name="sarsa"))
    np.testing.assert_array_equal(fresh.q_RSA, built.agent.q_RSA)
    obs = np.random.default_rng(0).uniform(-0.2, 0.2, size=(3, 4))
    np.testing.assert_array_equal(fresh.greedy(obs), built.agent.greedy(obs))


def test_full_state_dict_resumes_mid_episode_exactly():
    """The in-memory state (pending transition, exploration stream) continues identically."""
    agent, copy = tiny_agent(runs=2), tiny_agent(runs=2)
    obs = np.array([[0.1], [0.9]])
    agent.act(obs, np.full(2, 0.5))
    agent.learn(Transitions(obs, np.array([0, 1]), np.ones(2), obs[::-1], np.zeros(2, bool), np.zeros(2, bool),
                            np.ones(2, bool)))
    copy.load_state_dict(agent.state_dict())
    assert copy.pending_R.all()
    for _ in range(5):
        np.testing.assert_array_equal(agent.act(obs, np.full(2, 0.5)), copy.act(obs, np.full(2, 0.5)))
    np.testing.assert_array_equal(agent.q_RSA, copy.q_RSA)


def test_learns_cartpole():
    """4 runs x 300 episodes (~2 s): the last 50 episodes average well above random's ~22."""
    res = train(build(make_cfg("runner.runs=4", "runner.episodes=300", "schedule.horizon=15000")), 300)
    first, last = res.returns_RE[:, :20].mean(), res.returns_RE[:, -50:].mean(axis=1)
    assert first < 30
    assert last.mean() > 55 and (last > 40).all(), last
