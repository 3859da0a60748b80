"""Greedy evaluation played side by side: the same episodes as one after another, in fewer steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_lab.envs.cartpole import PerRunCartPoleVectorEnv
from rl_lab.envs.dpoac import DPOACVectorEnv
from rl_lab.experiment import build, train
from rl_lab.runner import Evaluation, Runner, evaluate, evaluate_side_by_side, side_by_side_applies
from tests.conftest import make_cfg


def episode_starts_in_a_row(make, seed: int, episodes: int) -> np.ndarray:
    """The start observation of each of ``episodes`` episodes played in a row in one sub-env."""
    env = make(1)
    obs, _ = env.reset(seed=[seed])
    starts, rng = [obs[0]], np.random.default_rng(1)
    while len(starts) < episodes:
        obs, _, term, trunc, _ = env.step(rng.integers(env.single_action_space.n, size=1))
        if term[0] or trunc[0]:
            obs, *_ = env.step(np.zeros(1, dtype=np.int64))  # the autoreset step returns the next start
            starts.append(obs[0])
    return np.array(starts)


ENVS = {"cartpole": lambda n: PerRunCartPoleVectorEnv(num_envs=n, max_episode_steps=50),
        "dpoac": lambda n: DPOACVectorEnv(num_envs=n, max_steps=40)}


@pytest.mark.parametrize("name", sorted(ENVS))
def test_side_by_side_sub_envs_start_where_episodes_in_a_row_start(name):
    make = ENVS[name]
    wide, obs_NO = make(2).side_by_side([11, 12], 6)
    assert wide.num_envs == 12
    np.testing.assert_array_equal(obs_NO[:6], episode_starts_in_a_row(make, 11, 6))
    np.testing.assert_array_equal(obs_NO[6:], episode_starts_in_a_row(make, 12, 6))
    # the sibling keeps the settings: the same time limit
    limit = wide.max_episode_steps if name == "cartpole" else wide._core.settings.max_steps
    assert limit == (50 if name == "cartpole" else 40)


def dqn(runs=3, episodes=40, *overrides, env="cartpole"):
    cfg = make_cfg(f"env={env}", "agent=dqn", "schedule=constant", f"runner.runs={runs}",
                   f"runner.episodes={episodes}", "agent.workers=1", *overrides)
    built = build(cfg)
    train(built, episodes)
    return built, cfg


def test_forward_rows_equals_one_row_at_a_time_where_a_batch_rounds_otherwise():
    built, _ = dqn(runs=2, episodes=5)
    net, p = built.agent.net, built.agent.net.views(built.agent.online)
    x = torch.randn(2, 64, 4, generator=torch.Generator().manual_seed(0))
    one_by_one = torch.stack([torch.cat([net.forward(p, x[:, j : j + 1]) for j in range(64)], dim=1)[k]
                              for k in range(2)])
    rows = torch.stack([net.forward_rows(p, k, x[k]) for k in range(2)])
    assert torch.equal(rows, one_by_one)
    # a batch of 64 rows is a matrix product: it rounds differently, which is why forward_rows exists
    assert not torch.equal(net.forward(p, x), one_by_one)


@pytest.mark.parametrize("env, train_episodes", [("cartpole", 40), ("dpoac", 5)])
def test_side_by_side_evaluation_equals_episodes_in_a_row_for_a_trained_dqn(env, train_episodes):
    built, cfg = dqn(3, train_episodes, env=env)
    assert_side_by_side_equals_in_a_row(built, cfg)


def assert_side_by_side_equals_in_a_row(built, cfg, episodes=12):
    from rl_lab.experiment import make_env

    agent, seeds, env_seeds = built.agent, built.seeds, [101, 202, 303]
    in_a_row = Runner(env=make_env(cfg.env, 3), agent=agent, schedule=None, episodes=episodes,
                      seeds=seeds, env_seeds=env_seeds, acting=Evaluation(agent, runs=3)).run()
    vec = make_env(cfg.env, 3)
    assert side_by_side_applies(agent, vec, episodes, 0.0)
    wide = evaluate(agent, vec, episodes=episodes, env_seeds=env_seeds, seeds=seeds)
    assert len(np.unique(in_a_row.lengths_RE)) >= 3  # episodes of different lengths: a real check
    for name in ("returns_RE", "lengths_RE", "epsilon_RE", "env_steps_RE", "episodes_R", "seeds"):
        np.testing.assert_array_equal(getattr(wide, name), getattr(in_a_row, name), err_msg=name)
    assert wide.env_steps == in_a_row.env_steps
    assert wide.vector_steps == in_a_row.lengths_RE.max() < in_a_row.vector_steps


@pytest.mark.parametrize("env, share", [("cartpole", False), ("cartpole", True), ("dpoac", False)])
def test_side_by_side_evaluation_equals_episodes_in_a_row_for_a_trained_ppo(env, share):
    cfg = make_cfg(f"env={env}", "agent=ppo", "runner.runs=3", "runner.episodes=60",
                   "runner.envs_per_run=2", f"agent.share_trunk={str(share).lower()}", "agent.n_steps=16",
                   "agent.batch_size=16", "agent.n_epochs=2", *(["env.max_steps=60"] if env == "dpoac" else []))
    built = build(cfg)
    train(built, 60)
    assert_side_by_side_equals_in_a_row(built, cfg)
    # why rows one at a time: the logits of a batch of rows round differently
    agent, x = built.agent, torch.randn(3, 64, built.agent.n_obs, generator=torch.Generator().manual_seed(0))
    obs = x.numpy()
    with torch.no_grad():
        one_by_one = np.stack([agent.greedy(obs[:, j]) for j in range(64)], axis=1)
        logits = agent.net.device_module.policy(agent.param_views, x)
        singles = torch.cat([agent.net.device_module.policy(agent.param_views, x[:, j : j + 1]) for j in range(64)], 1)
    np.testing.assert_array_equal(agent.greedy_rows(obs, np.ones((3, 64), bool)), one_by_one)
    assert not torch.equal(logits, singles)


def test_side_by_side_is_not_used_where_it_would_change_numbers():
    built, _ = dqn(runs=2, episodes=2)
    env = PerRunCartPoleVectorEnv(num_envs=2)
    assert not side_by_side_applies(built.agent, env, 10, 0.05)  # exploration: drawn in the order of steps
    assert not side_by_side_applies(built.agent, env, 1, 0.0)
    assert not side_by_side_applies(built.agent, PerRunCartPoleVectorEnv(num_envs=4), 10, 0.0)
    generic = dqn(2, 2, "agent.backprop=autograd")[0].agent  # vmap rounds a batch of rows as a batch
    assert not side_by_side_applies(generic, env, 10, 0.0)
    linear = build(make_cfg("env=cartpole", "agent=linear_q", "runner.runs=2")).agent  # a matrix product per batch
    assert not side_by_side_applies(linear, env, 10, 0.0)


@pytest.mark.parametrize("env", ["cartpole", "dpoac"])
def test_side_by_side_evaluation_equals_episodes_in_a_row_for_a_trained_tabular_q(env):
    cfg = make_cfg(f"env={env}", "agent=tabular_q", "runner.runs=3", "runner.episodes=200",
                   *(["env.max_steps=60"] if env == "dpoac" else []))
    built = build(cfg)
    train(built, 200)
    assert_side_by_side_equals_in_a_row(built, cfg, episodes=20)
