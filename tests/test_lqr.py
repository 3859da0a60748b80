"""Tests of the LQR reference controller (rl_lab/agents/lqr.py) on the DPOAC model."""

from __future__ import annotations

import numpy as np
import pytest

from rl_lab.agents.lqr import BOGDANOV_Q, BOGDANOV_R, linearize, lqr_action, lqr_gain, nearest_level
from rl_lab.config import ConfigError, LQRConfig, validate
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
