"""Linear Q: the update on hand-computed transitions, the feature maps, divergence, batching."""

from __future__ import annotations

import itertools
import math

import gymnasium
import numpy as np
import pytest

from rl_lab.agents.base import DivergenceError, Transitions
from rl_lab.agents.features import FourierFeatures, PaperFeatures, RawFeatures, fourier_coefficients
from rl_lab.agents.linear_q import LinearQ
from rl_lab.config import ConfigError, DPOACConfig, LinearQConfig
from rl_lab.experiment import build, train
from tests.conftest import make_cfg

CARTPOLE_BOUNDS = [[-2.4, 2.4], [-3.0, 3.0], [-0.2095, 0.2095], [-3.5, 3.5]]


def make_agent(runs=2, n_dims=1, env_config=None, **cfg):
    space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(n_dims,))
    rngs = [np.random.default_rng(i) for i in range(runs)]
    return LinearQ(config=LinearQConfig(**cfg), observation_space=space, action_space=gymnasium.spaces.Discrete(2),
                   num_runs=runs, rngs=rngs, env_config=env_config)


def batch(obs, action, reward, next_obs, terminated=None, truncated=None, mask=None):
    obs, next_obs = np.array(obs, dtype=float), np.array(next_obs, dtype=float)
    if obs.ndim == 1:
        obs, next_obs = obs[:, None], next_obs[:, None]
    n = len(obs)
    return Transitions(
        obs, np.array(action), np.array(reward, dtype=float), next_obs,
        np.zeros(n, bool) if terminated is None else np.array(terminated),
        np.zeros(n, bool) if truncated is None else np.array(truncated),
        np.ones(n, bool) if mask is None else np.array(mask),
    )


# ------------------------------------------------------------- the update
def test_raw_update_matches_hand_computation():
    # phi(s) = [s, 1]; run 0 takes action 1 in s = 2, lands in s' = -1
    agent = make_agent(features="raw", alpha=0.1, gamma=0.9)
    agent.w_RAF[:] = [[[1.0, 0.5], [-1.0, 2.0]]]  # w_0 = [1, 0.5], w_1 = [-1, 2] for both runs
    agent.learn(batch([2.0, 2.0], [1, 0], [1.0, 0.0], [-1.0, -1.0]))
    # run 0: Q(s, 1) = -2 + 2 = 0; Q(s', .) = [-0.5, 3]; delta = 1 + 0.9 * 3 - 0 = 3.7
    np.testing.assert_allclose(agent.w_RAF[0, 1], [-1.0 + 0.1 * 3.7 * 2.0, 2.0 + 0.1 * 3.7 * 1.0])
    # run 1: Q(s, 0) = 2.5; delta = 0 + 0.9 * 3 - 2.5 = 0.2
    np.testing.assert_allclose(agent.w_RAF[1, 0], [1.0 + 0.1 * 0.2 * 2.0, 0.5 + 0.1 * 0.2 * 1.0])
    # the actions not taken keep their weights
    np.testing.assert_array_equal(agent.w_RAF[0, 0], [1.0, 0.5])
    np.testing.assert_array_equal(agent.w_RAF[1, 1], [-1.0, 2.0])


def test_fourier_update_matches_hand_computation_with_per_feature_steps():
    # order 2 on [0, 1]: phi(s) = [1, cos(pi s), cos(2 pi s)], steps alpha * [1, 1, 1/2]
    agent = make_agent(runs=1, features="fourier", order=2, bounds=[[0.0, 1.0]], alpha=0.2, gamma=0.5)
    agent.w_RAF[0] = [[1.0, 2.0, 3.0], [0.0, 1.0, 0.0]]
    agent.learn(batch([0.5], [0], [1.0], [0.0]))
    # phi(0.5) = [1, 0, -1], phi(0) = [1, 1, 1]; Q(s, 0) = 1 - 3 = -2
    # Q(s', .) = [6, 1]; delta = 1 + 0.5 * 6 + 2 = 6
    step = 0.2 * np.array([1.0, 1.0, 0.5])
    np.testing.assert_allclose(agent.w_RAF[0, 0], [1.0, 2.0, 3.0] + step * 6.0 * np.array([1.0, 0.0, -1.0]), atol=1e-12)
    np.testing.assert_array_equal(agent.w_RAF[0, 1], [0.0, 1.0, 0.0])


def test_paper_update_matches_hand_computation():
    env_cfg = DPOACConfig()  # L1 = 0.5, L2 = 0.75
    agent = make_agent(runs=1, n_dims=6, env_config=env_cfg, features="paper", alpha=0.1, gamma=0.9)
    s = [0.1, 0.0, 0.0, 0.2, -0.3, 0.4]  # upright rods: y2 - y1 = L2, 2L - y2 = 0
    s_next = [0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0]  # lower rod horizontal: y1 = 0, y2 = L2
    agent.w_RAF[0, :, -1] = [1.0, 2.0]  # bias weights only: Q(., a) = [1, 2]
    agent.learn(batch([s], [0], [1.0], [s_next]))
    phi = np.array([0.1, 0.0, 0.0, 0.2, -0.3, 0.4, 0.75, 0.0, 1.0])
    delta = 1.0 + 0.9 * 2.0 - 1.0
    expected = np.zeros(9)
    expected[-1] = 1.0
    np.testing.assert_allclose(agent.w_RAF[0, 0], expected + 0.1 * delta * phi)
    np.testing.assert_allclose(agent.w_RAF[0, 1, -1], 2.0)


def test_termination_does_not_bootstrap_truncation_does():
    agent = make_agent(features="raw", alpha=0.5, gamma=0.9)
    agent.w_RAF[:, :, 1] = [0.0, 4.0]  # Q(., 0) = 0, Q(., 1) = 4 (bias weights; phi = [0, 1] at s = 0)
    agent.learn(batch([0.0, 0.0], [0, 0], [1.0, 1.0], [0.0, 0.0], terminated=[True, False], truncated=[False, True]))
    assert agent.w_RAF[0, 0, 1] == pytest.approx(0.5 * 1.0)  # terminated: delta = 1
    assert agent.w_RAF[1, 0, 1] == pytest.approx(0.5 * (1.0 + 0.9 * 4.0))  # truncated: bootstraps


def test_masked_rows_do_not_learn():
    agent = make_agent(features="raw", alpha=0.5, init_q=1.0)
    before = agent.w_RAF.copy()
    agent.learn(batch([0.3, 0.3], [0, 1], [5.0, 5.0], [0.1, 0.1], mask=[False, True]))
    np.testing.assert_array_equal(agent.w_RAF[0], before[0])
    assert not np.array_equal(agent.w_RAF[1, 1], before[1, 1])
    agent.learn(batch([0.3, 0.3], [0, 1], [5.0, 5.0], [0.1, 0.1], mask=[False, False]))


def test_init_q_is_the_value_everywhere():
    agent = make_agent(runs=3, n_dims=4, features="fourier", bounds=CARTPOLE_BOUNDS, init_q=7.0)
    obs = np.random.default_rng(0).uniform(-1, 1, (3, 5, 4))
    np.testing.assert_allclose(agent.q_values(obs), 7.0)
    assert agent.q_values(obs).shape == (3, 5, 2)


def test_q_values_at_many_states_match_the_acting_values():
    agent = make_agent(runs=2, n_dims=4, features="fourier", bounds=CARTPOLE_BOUNDS)
    agent.w_RAF[:] = np.random.default_rng(1).normal(size=agent.w_RAF.shape)
    obs_RNO = np.random.default_rng(2).uniform(-1, 1, (2, 3, 4))
    q_RNA = agent.q_values(obs_RNO)
    for n in range(3):
        np.testing.assert_allclose(q_RNA[:, n], agent.action_values(obs_RNO[:, n]), rtol=1e-12)


def test_repeated_terminal_updates_converge_geometrically():
    # raw features at s = 1: phi = [1, 1], ||phi||^2 = 2, so Q's gap shrinks by (1 - 2 alpha) each time
    agent = make_agent(runs=1, features="raw", alpha=0.1)
    for _ in range(10):
        agent.learn(batch([1.0], [0], [1.0], [1.0], terminated=[True]))
    assert agent.q_values(np.array([[[1.0]]]))[0, 0, 0] == pytest.approx(1 - 0.8**10)


# ------------------------------------------------------------ feature maps
def direct_fourier(obs, low, high, order, max_coupling=None):
    """cos(pi c . s) by plain loops, in itertools.product order of c."""
    rows = []
    for o in obs:
        s = [min(max((x - lo) / (hi - lo), 0.0), 1.0) for x, lo, hi in zip(o, low, high)]
        feats = []
        for c in itertools.product(range(order + 1), repeat=len(s)):
            if max_coupling is not None and sum(ci > 0 for ci in c) > max_coupling:
                continue
            feats.append(math.cos(math.pi * sum(ci * si for ci, si in zip(c, s))))
        rows.append(feats)
    return np.array(rows)


@pytest.mark.parametrize(
    "n_dims,order,max_coupling,size",
    [(4, 3, None, 256), (3, 2, None, 27), (1, 5, None, 6), (6, 3, 2, 154), (4, 3, 1, 13)],
)
def test_fourier_features_match_direct_formula(n_dims, order, max_coupling, size):
    rng = np.random.default_rng(n_dims * 10 + order)
    low, high = -rng.uniform(0.5, 2.0, n_dims), rng.uniform(0.5, 2.0, n_dims)
    f = FourierFeatures(low=low, high=high, order=order, max_coupling=max_coupling)
    obs = rng.uniform(1.3 * low, 1.3 * high, (7, n_dims))  # some outside the bounds: clipped
    assert f.n_features == size
    np.testing.assert_allclose(f(obs), direct_fourier(obs, low, high, order, max_coupling), atol=1e-12)


def test_fourier_sizes_and_step_scales():
    assert len(fourier_coefficients(4, 3)) == 256  # CartPole, order 3
    assert len(fourier_coefficients(6, 3)) == 4096  # DPOAC, order 3
    f = FourierFeatures(low=[0.0] * 4, high=[1.0] * 4, order=3)
    for c, scale in zip(f.coeffs_FD, f.step_scale_F):
        norm = math.sqrt(sum(ci * ci for ci in c))
        assert scale == pytest.approx(1.0 if norm == 0 else 1.0 / norm)
    assert f.bias_index == 0 and not f.coeffs_FD[0].any()


def test_fourier_rows_do_not_depend_on_the_batch():
    f = FourierFeatures(low=[-1.0] * 4, high=[1.0] * 4, order=3)
    obs = np.random.default_rng(3).uniform(-1, 1, (9, 4))
    np.testing.assert_array_equal(f(obs)[4], f(obs[4:5])[0])


def test_raw_features_append_a_bias():
    np.testing.assert_array_equal(RawFeatures(3)(np.array([[1.0, 2.0, 3.0]])), [[1.0, 2.0, 3.0, 1.0]])


@pytest.mark.parametrize(
    "th1,th2,y1,y2",
    [
        (0.0, 0.0, 0.5, 1.25),  # upright: y1 = L1, y2 = L1 + L2
        (math.pi / 2, 0.0, 0.0, 0.75),  # lower rod horizontal, upper rod up
        (0.0, -math.pi / 2, 0.5, 0.5),  # upper rod horizontal
        (math.pi / 3, math.pi / 3, 0.25, 0.625),  # both at 60 degrees: half heights
    ],
)
def test_paper_features_follow_link_geometry(th1, th2, y1, y2):
    f = PaperFeatures(L1=0.5, L2=0.75)
    state = np.array([[0.3, th1, th2, -0.1, 0.2, -0.4]])
    phi = f(state)[0]
    np.testing.assert_array_equal(phi[:6], state[0])
    assert phi[6] == pytest.approx(y2 - y1)
    assert phi[7] == pytest.approx(0.5 + 0.75 - y2)  # 2L = L1 + L2: the tip's drop below upright
    assert phi[8] == 1.0


def test_paper_features_refuse_other_envs():
    cfg = make_cfg("agent=linear_q", "agent.features=paper", "env=cartpole")
    with pytest.raises(ConfigError, match="agent.features=paper .* needs env=dpoac"):
        build(cfg)


def test_fourier_basis_too_large_is_refused():
    with pytest.raises(ConfigError, match="agent.max_coupling"):
        make_agent(n_dims=6, features="fourier", order=9, bounds=[[0.0, 1.0]] * 6)


def test_bounds_must_match_observation():
    with pytest.raises(ConfigError, match="agent.bounds has 1 entries but the observation has 4"):
        make_agent(n_dims=4, features="fourier", bounds=[[0.0, 1.0]])


# ------------------------------------------------------- acting, divergence
def test_greedy_is_deterministic_and_consumes_no_stream():
    agent = make_agent(runs=2, features="raw")  # all-zero weights: both actions tie
    before = agent._explore.state_dict()
    a1 = agent.greedy(np.array([[0.5], [0.5]]))
    a2 = agent.greedy(np.array([[0.5], [0.5]]))
    np.testing.assert_array_equal(a1, [0, 0])  # ties: the first maximiser
    np.testing.assert_array_equal(a1, a2)
    after = agent._explore.state_dict()
    assert before["pos"] == after["pos"] and before["rngs"] == after["rngs"]


def test_divergence_names_the_run_and_the_others_still_learn():
    agent = make_agent(runs=3, features="raw", alpha=0.5)
    agent.w_RAF[1] = 1e308
    with pytest.raises(DivergenceError) as info:
        agent.learn(batch([1.0] * 3, [0, 0, 0], [1.0] * 3, [1.0] * 3))
    assert info.value.runs == [1] and info.value.quantity == "linear_q weights"
    # runs 0 and 2: delta = 1 from zero weights, w_0 = 0.5 * 1 * [1, 1]; run 1 keeps finite weights
    np.testing.assert_array_equal(agent.w_RAF[[0, 2], 0], [[0.5, 0.5], [0.5, 0.5]])
    assert np.isfinite(agent.w_RAF[1]).all()


def test_divergence_through_the_runner_names_run_and_episode():
    cfg = make_cfg("agent=linear_q", "agent.alpha=1000.0", "runner.runs=3", "runner.episodes=20")
    with pytest.raises(DivergenceError, match=r"linear_q weights is not finite in run \d \(episode \d+\)") as info:
        train(build(cfg), 20)
    assert info.value.runs and info.value.episodes is not None
    assert len(info.value.episodes) == len(info.value.runs)


# --------------------------------------------------------- batched training
def test_batch_invariance_run_alone_equals_run_in_batch_of_4():
    k, episodes = 2, 40
    common = ["agent=linear_q", f"runner.episodes={episodes}", "schedule.horizon=1000"]
    batch4 = build(make_cfg(*common, "runner.seed=0", "runner.runs=4"))
    res4 = train(batch4, episodes)
    alone = build(make_cfg(*common, f"runner.seed={k}", "runner.runs=1"))
    res1 = train(alone, episodes)
    np.testing.assert_array_equal(res4.returns_RE[k], res1.returns_RE[0])
    np.testing.assert_array_equal(res4.epsilon_RE[k], res1.epsilon_RE[0])
    np.testing.assert_array_equal(batch4.agent.w_RAF[k], alone.agent.w_RAF[0])
    assert res4.returns_RE[k, -10:].mean() > 30  # it learned something, so the weights are not trivial


@pytest.mark.slow  # a learning run of long episodes: make e2e
def test_short_cartpole_run_learns():
    episodes = 150
    cfg = make_cfg("agent=linear_q", "runner.runs=3", f"runner.episodes={episodes}", "schedule.horizon=3000")
    res = train(build(cfg), episodes)
    # uniform random actions last about 22 steps on CartPole-v1
    assert res.returns_RE[:, :10].mean() < 40
    assert res.returns_RE[:, -20:].mean() > 150
