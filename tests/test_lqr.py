"""Tests of the LQR reference controller (rl_lab/agents/lqr.py) on the DPOAC model."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from rl_lab.agents.lqr import (
    BOGDANOV_Q, BOGDANOV_R, LQRAgent, linearize, lqr_action, lqr_force, lqr_gain, nearest_level)
from rl_lab.config import ConfigError, DPOACConfig, LQRConfig, validate
from rl_lab.envs.dpoac import DPOACEnv, DPOACParams, DPOACVectorEnv, dop853_step, dynamics, rk4_step

PARAMS = DPOACParams()


# --------------------------------------------------------------------- LQR
def test_linearisation_unstable_and_lqr_closes_loop():
    A, B = linearize(PARAMS)
    assert A.shape == (6, 6) and B.shape == (6, 1)
    eig = np.linalg.eigvals(A)
    assert np.any((eig.real > 1.0) & (np.abs(eig.imag) < 1e-9))  # a positive real eigenvalue
    # the linearisation matches the full model near upright
    s = np.array([0.01, 0.002, -0.003, 0.004, -0.002, 0.001])
    assert np.allclose(dynamics(s, 0.3, PARAMS), A @ s + B[:, 0] * 0.3, atol=1e-5)
    K = lqr_gain(PARAMS)
    assert K.shape == (1, 6)
    assert np.all(np.linalg.eigvals(A - B @ K).real < 0)


def test_lqr_gain_follows_parameters():
    assert not np.allclose(lqr_gain(DPOACParams(m2=1.0)), lqr_gain(PARAMS))


@pytest.mark.parametrize("corner", [(a, b) for a in (-0.1, 0.1) for b in (-0.1, 0.1)])
def test_lqr_balances_nonlinear_from_corners(corner):
    env = DPOACEnv()
    env.reset(seed=0)
    env.unwrapped.state = np.array([0.0, corner[0], corner[1], 0.0, 0.0, 0.0])
    K = lqr_gain(env.unwrapped.params)
    for t in range(500):
        action = int(lqr_action(env.unwrapped.state, K, env.unwrapped.forces))
        _, _, terminated, truncated, _ = env.step(action)
        assert not terminated, f"fell at step {t}"
    assert truncated
    assert np.abs(env.unwrapped.state[1:3]).max() < 0.1


def test_lqr_success_rate_vectorised():
    venv = DPOACVectorEnv(num_envs=200)
    venv.reset(seed=list(range(200)))
    K = lqr_gain(venv.params)
    failed = np.zeros(200, dtype=bool)
    for _ in range(500):
        _, _, terminated, truncated, _ = venv.step(lqr_action(venv.state, K, venv.forces))
        failed |= terminated
    assert truncated.all()
    assert failed.mean() <= 0.01


def test_nearest_level_and_lqr_action_shapes():
    forces = np.linspace(-30, 30, 5)
    assert nearest_level(np.array([-100.0, -23.0, -22.0, 0.1, 29.0, 100.0]), forces).tolist() == [0, 0, 1, 2, 4, 4]
    K = lqr_gain(PARAMS)
    states = np.random.default_rng(0).uniform(-0.1, 0.1, (7, 6))
    a = lqr_action(states, K, forces)
    assert a.shape == (7,)
    assert a.tolist() == [int(lqr_action(s, K, forces)) for s in states]


def test_rk4_closed_loop_within_1e4_of_dop853():
    # the docstring's criterion for the default substeps, on one corner start:
    # smooth LQR (clipped, held per step) so both runs see the same control law
    sub = DPOACEnv().substeps
    K = lqr_gain(PARAMS)[0]
    y_rk = y_ref = np.array([0.0, 0.1, -0.1, 0.0, 0.0, 0.0])
    worst = 0.0
    for _ in range(500):
        y_rk = rk4_step(y_rk, float(np.clip(-K @ y_rk, -30, 30)), 0.02, sub, PARAMS)
        y_ref = dop853_step(y_ref, float(np.clip(-K @ y_ref, -30, 30)), 0.02, PARAMS, rtol=1e-12, atol=1e-12)
        worst = max(worst, np.abs(y_rk - y_ref).max())
    assert worst < 1e-4


# --------------------------------------------------------------------- agent
def test_default_weights_are_the_agent_config():
    assert np.array_equal(BOGDANOV_Q, np.diag(LQRConfig().q_diag)) and BOGDANOV_R.tolist() == [[LQRConfig().r]]


def test_q_diag_length_checked_at_validation():
    with pytest.raises(ConfigError, match=r"^agent\.q_diag: needs 6 entries .*got 5"):
        validate(LQRConfig(q_diag=[1.0] * 5), "agent.")


def test_agent_follows_env_config_and_ignores_epsilon():
    from rl_lab.experiment import build
    from tests.conftest import make_cfg

    agent = build(make_cfg("env=dpoac", "agent=lqr", "env.m2=1.0", "env.force_levels=5", "runner.runs=3")).agent
    assert np.array_equal(agent.K, lqr_gain(DPOACParams(m2=1.0)))
    assert agent.forces.tolist() == [-30.0, -15.0, 0.0, 15.0, 30.0]
    obs = np.random.default_rng(0).uniform(-0.1, 0.1, (3, 6)).astype(np.float32)
    expected = lqr_action(obs, agent.K, agent.forces)
    assert agent.act(obs, np.ones(3)).tolist() == agent.greedy(obs).tolist() == expected.tolist()


# ---------------------------------------------------- continuous force
def _agent(env, num_runs: int = 1, **env_settings) -> LQRAgent:
    # the agent as rl-lab's build() makes it (single-env spaces), without the runner, whose Box
    # handling is not under test here
    vector = isinstance(env, DPOACVectorEnv)
    return LQRAgent(
        config=LQRConfig(),
        observation_space=env.single_observation_space if vector else env.observation_space,
        action_space=env.single_action_space if vector else env.action_space,
        num_runs=num_runs,
        rngs=[np.random.default_rng(k) for k in range(num_runs)],
        env_config=DPOACConfig(**env_settings),
    )


def test_agent_declares_both_action_spaces():
    assert LQRAgent.action_spaces == ("discrete", "box")


def test_continuous_agent_action_is_minus_K_s():
    from scipy.linalg import solve_continuous_are

    agent = _agent(DPOACEnv(force_levels=None), num_runs=3, force_levels=None)
    A, B = linearize(PARAMS)
    Q, R = np.diag([5.0, 50.0, 50.0, 20.0, 700.0, 700.0]), np.array([[1.0]])  # Bogdanov (2004)
    K = B.T @ solve_continuous_are(A, B, Q, R) / R[0, 0]
    assert np.allclose(agent.K, K, rtol=1e-12, atol=0)
    obs = np.array([[0.01, 0.02, -0.01, 0.0, 0.05, -0.03],
                    [0.0, 0.3, -0.3, 0.0, 0.0, 0.0],  # far out: u beyond +-30 N, clipped
                    [0.0, -0.3, 0.3, 0.0, 0.0, 0.0]], dtype=np.float32)  # fmt: skip
    u0 = -sum(float(agent.K[0, j]) * float(obs[0, j]) for j in range(6))  # by hand, one state
    assert abs(u0) < 30.0
    a = agent.act(obs, np.ones(3))
    assert a.shape == (3, 1) and a.dtype == np.float32
    assert a[0, 0] == pytest.approx(u0, rel=1e-6)
    assert -(obs[1].astype(np.float64) @ agent.K[0]) > 30.0  # so the clip is exercised
    assert a[1:, 0].tolist() == [30.0, -30.0]
    assert np.array_equal(a, agent.greedy(obs))
    assert np.array_equal(a[:, 0], lqr_force(obs, agent.K, 30.0).astype(np.float32))
    assert gym.spaces.Box(-30.0, 30.0, (3, 1), np.float32).contains(a)


def test_discrete_agent_unchanged_and_mismatch_rejected():
    agent = _agent(DPOACEnv(force_levels=5), num_runs=2, force_levels=5)
    obs = np.array([[0.0, 0.05, -0.02, 0.0, 0.0, 0.0], [0.0, -0.05, 0.02, 0.0, 0.0, 0.0]], dtype=np.float32)
    a = agent.act(obs, np.zeros(2))
    assert a.dtype == np.int64 and a.tolist() == lqr_action(obs, agent.K, agent.forces).tolist()
    with pytest.raises(ConfigError, match="force_levels=None does not match"):
        _agent(DPOACEnv(), force_levels=None)
    with pytest.raises(ConfigError, match="force_levels=2 does not match"):
        _agent(DPOACEnv(force_levels=None))


@pytest.mark.parametrize("corner", [(a, b) for a in (-0.1, 0.1) for b in (-0.1, 0.1)])
def test_continuous_lqr_balances_from_corners(corner):
    env = DPOACEnv(force_levels=None)
    agent = _agent(env, force_levels=None)
    env.reset(seed=0)
    env.unwrapped.state = np.array([0.0, corner[0], corner[1], 0.0, 0.0, 0.0])
    obs = env.unwrapped.state.astype(np.float32)
    for t in range(500):
        action = agent.greedy(obs[None])[0]
        obs, _, terminated, truncated, _ = env.step(action)
        assert not terminated, f"fell at step {t}"
    assert truncated
    # unsnapped, the force dies away with the error: the rods settle to ~1e-3 rad, where the
    # 2-level (bang-bang) LQR keeps chattering at ~2e-2 rad (test_lqr_balances_nonlinear_from_corners)
    assert np.abs(env.unwrapped.state[1:3]).max() < 5e-3


def _success_rate(n: int, **settings) -> float:
    venv = DPOACVectorEnv(num_envs=n, **settings)
    agent = _agent(venv, num_runs=n, **settings)
    obs, _ = venv.reset(seed=list(range(n)))
    failed = np.zeros(n, dtype=bool)
    for _ in range(500):
        obs, _, terminated, _, _ = venv.step(agent.act(obs, np.zeros(n)))
        failed |= terminated
    return 1.0 - failed.mean()


def test_continuous_lqr_balances_at_least_as_often_as_two_levels():
    # the same 100 starts (sub-env i seeded i) for both action spaces
    continuous, two_level = _success_rate(100, force_levels=None), _success_rate(100, force_levels=2)
    assert continuous >= two_level and continuous >= 0.99
