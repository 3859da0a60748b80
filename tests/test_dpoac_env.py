"""Tests of the DPOAC envs (rl_lab/envs/dpoac/): settings, Gymnasium API, vector env, rendering."""

from __future__ import annotations

import doctest
import math
import os
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame for the render tests

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from omegaconf import OmegaConf

from rl_lab.agents import lqr
from rl_lab.agents.lqr import lqr_action, lqr_force, lqr_gain
from rl_lab.config import DPOACConfig
from rl_lab.envs import dpoac
from rl_lab.envs.dpoac import DPOACEnv, DPOACParams, DPOACVectorEnv, dop853_step, make_vector, rk4_step
from rl_lab.envs.dpoac import env as dpoac_env
from rl_lab.envs.dpoac import model as dpoac_model
from rl_lab.envs.dpoac import rendering as dpoac_rendering
from rl_lab.envs.dpoac import vector as dpoac_vector

PARAMS = DPOACParams()


# ---------------------------------------------------------- Gymnasium API
def test_check_env_passes():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(DPOACEnv(), skip_render_check=True)
        check_env(DPOACEnv(integrator="dop853", force_levels=3, reward="shaped"), skip_render_check=True)
        check_env(DPOACEnv(render_mode="rgb_array"))


def _rollout(env, seed: int, n: int = 200, action_seed: int = 99) -> np.ndarray:
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(n):
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        out.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs)
    return np.array(out)


def test_same_seed_same_rollout_and_different_seeds_differ():
    a = _rollout(DPOACEnv(), seed=3)
    b = _rollout(DPOACEnv(), seed=3)
    c = _rollout(DPOACEnv(), seed=4)
    assert np.array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    assert not np.array_equal(a[0], c[0])


def test_start_state_distribution():
    env = DPOACEnv()
    starts = np.array([env.reset(seed=s)[0] for s in range(200)])
    assert np.all(starts[:, [0, 3, 4, 5]] == 0)
    assert np.all(np.abs(starts[:, 1:3]) <= 0.1) and starts[:, 1:3].std() > 0.04
    env = DPOACEnv(perturb_all=True, init_noise=0.05)
    starts = np.array([env.reset(seed=s)[0] for s in range(50)])
    assert np.all(np.abs(starts) <= 0.05) and np.all(starts.std(axis=0) > 0.01)


def test_termination_and_truncation():
    env = DPOACEnv(max_steps=5)
    env.reset(seed=0)
    env.unwrapped.state = np.array([2.399, 0.0, 0.0, 1.0, 0.0, 0.0])  # leaving the track
    _, reward, terminated, truncated, _ = env.step(1)
    assert terminated and not truncated and reward == 1.0
    env.reset(seed=0)
    env.unwrapped.state = np.array([0.0, math.pi / 2 - 1e-3, 0.0, 0.0, 2.0, 0.0])  # rod 1 falling
    assert env.step(0)[2]
    env.reset(seed=0)
    env.unwrapped.state = np.zeros(6)
    for _ in range(4):
        assert env.step(0)[3] is False
    assert env.step(0)[3] is True


def test_shaped_reward():
    env = DPOACEnv(reward="shaped")
    env.reset(seed=0)
    env.unwrapped.state = np.zeros(6)
    r0 = env.step(0)[1]
    assert 0.99 < r0 <= 1.0
    env.unwrapped.state = np.array([1.2, 0.4, -0.4, 0.0, 0.0, 0.0])
    r1 = env.step(0)[1]
    assert 0.0 <= r1 < r0


def test_state_is_settable_and_used():
    env = DPOACEnv()
    env.reset(seed=0)
    s = np.array([0.1, 0.05, -0.02, 0.3, 0.1, -0.2])
    env.unwrapped.state = s
    obs = env.step(1)[0]
    expected = rk4_step(s, 30.0, 0.02, env.substeps, PARAMS)
    assert np.array_equal(env.unwrapped.state, expected)
    assert np.array_equal(obs, expected.astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.unwrapped.state = np.zeros(5)


def test_params_and_forces_exposed():
    env = DPOACEnv(m1=0.6, force_max=12.0, force_levels=4)
    assert env.unwrapped.params == DPOACParams(m1=0.6)
    assert np.allclose(env.unwrapped.forces, [-12, -4, 4, 12])
    assert env.action_space == gym.spaces.Discrete(4)
    with pytest.raises(Exception):
        env.unwrapped.params.m1 = 1.0  # frozen


# ------------------------------------------------------- parameter checks
BAD = [
    ("m_cart", 0.0), ("m1", -1.0), ("m2", 0.0), ("L1", 0.0), ("L2", -0.5), ("g", -9.81),
    ("dt", 0.0), ("max_steps", 0), ("x_threshold", -1.0), ("theta_threshold", 4.0),
    ("force_max", 0.0), ("force_max", float("nan")), ("force_levels", 1), ("force_levels", 2.5),
    ("integrator", "euler"), ("substeps", 0), ("init_noise", -0.1), ("init_noise", 2.0),
    ("perturb_all", "maybe"), ("reward", "sparse"), ("render_mode", "ansi"), ("m1", math.inf),
    ("force_levels", "many"),
]  # fmt: skip
# ("perturb_all", "yes") is not here: OmegaConf reads "yes" as True, as rl-lab's env.perturb_all=yes does


@pytest.mark.parametrize("cls", [DPOACEnv, DPOACVectorEnv])
@pytest.mark.parametrize("name,value", BAD, ids=[f"{n}={v}" for n, v in BAD])
def test_bad_params_raise_naming_parameter(cls, name, value):
    with pytest.raises(ValueError, match=name):
        cls(**{name: value})


def test_bad_num_envs():
    with pytest.raises(ValueError, match="num_envs"):
        DPOACVectorEnv(num_envs=0)


def test_error_message_gives_range():
    with pytest.raises(ValueError, match=r"^force_levels=1 is out of range: allowed 2 <= value$"):
        DPOACEnv(force_levels=1)
    with pytest.raises(ValueError, match=r"^integrator='rk45' is out of range: allowed one of 'rk4', 'dop853'$"):
        DPOACEnv(integrator="rk45")
    with pytest.raises(ValueError, match=r"^theta_threshold=4.0 is out of range: allowed 0.0 < value <= 3.14159"):
        DPOACEnv(theta_threshold=4.0)
    with pytest.raises(ValueError, match=r"^force_levels=2.5: .*could not be converted to Integer"):
        DPOACEnv(force_levels=2.5)


def test_init_noise_must_keep_starts_inside_the_failure_bounds():
    below = r"^init_noise: {} is out of range: allowed 0.0 <= value < {} \({}\), so that starts lie inside"
    with pytest.raises(ValueError, match=below.format("0.2", "0.1", "theta_threshold")):
        DPOACEnv(theta_threshold=0.1, init_noise=0.2)
    DPOACEnv(x_threshold=0.05, init_noise=0.1)  # only the angles are perturbed: fine
    with pytest.raises(ValueError, match=below.format("0.1", "0.05", "x_threshold")):
        DPOACVectorEnv(x_threshold=0.05, init_noise=0.1, perturb_all=True)


def test_unknown_setting_is_a_type_error():
    with pytest.raises(TypeError, match="unknown DPOAC setting 'force_level'; known: .*force_levels"):
        DPOACEnv(force_level=3)


# ------------------------------------------------------- one source of truth
def test_settings_are_the_config_schema():
    assert DPOACEnv().settings == DPOACConfig()
    env = DPOACVectorEnv(num_envs=2, m1=0.6, force_levels=np.int64(3), init_noise=np.float64(0.05))
    assert env.settings == DPOACConfig(m1=0.6, force_levels=3, init_noise=0.05)
    assert env.params == DPOACParams.of(env.settings)
    assert type(DPOACEnv(max_steps=7, dt=1).settings.dt) is float  # OmegaConf converts to the field's type
    env.settings.m1 = 99.0  # a copy: the env's own settings do not change
    assert env.settings.m1 == 0.6


def test_make_vector_takes_the_composed_config():
    cfg = DPOACConfig(force_levels=4, bounds=[[-1.0, 1.0]] * 6)
    for config in (cfg, OmegaConf.structured(cfg)):
        venv = make_vector(config, num_envs=2)
        assert venv.settings == cfg and venv.single_action_space.n == 4


# -------------------------------------------------------------- vector env
def test_vector_env_spaces_and_metadata():
    venv = DPOACVectorEnv(num_envs=4, force_levels=3)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.single_observation_space.shape == (6,) and venv.single_observation_space.dtype == np.float32
    assert venv.single_action_space == gym.spaces.Discrete(3)
    assert venv.observation_space.shape == (4, 6)
    assert venv.action_space.shape == (4,)
    obs, _ = venv.reset(seed=0)
    assert obs.dtype == np.float32 and venv.state.shape == (4, 6)
    assert venv.observation_space.contains(obs)


def test_vector_int_seed_convention():
    obs, _ = DPOACVectorEnv(num_envs=3).reset(seed=10)
    for i in range(3):
        assert np.array_equal(obs[i], DPOACEnv().reset(seed=10 + i)[0])


def _policy_actions(rng, states, K, forces, eps):
    # LQR with a per-sub-env chance eps of a random action: eps 0 balances to
    # truncation, eps 1 falls within ~25 steps
    a = lqr_action(states, K, forces)
    rand = rng.random(len(a)) < eps
    a[rand] = rng.integers(len(forces), size=rand.sum())
    return a


@pytest.mark.parametrize("force_levels", [3, None])
@pytest.mark.parametrize("integrator,steps", [("rk4", 400), ("dop853", 60)])
def test_vector_env_equals_single_envs_step_for_step(integrator, steps, force_levels):
    """Three levels, and the continuous force (LQR forces, some beyond force_max, in both accepted
    batch shapes: (N, 1) as the Box holds it, and (N,))."""
    n = 4
    kwargs = dict(integrator=integrator, max_steps=30, force_levels=force_levels)
    seeds = [11, 5, 2024, 7]
    venv = DPOACVectorEnv(num_envs=n, **kwargs)
    singles = [DPOACEnv(**kwargs) for _ in range(n)]
    v_obs, _ = venv.reset(seed=seeds)
    s_obs = [env.reset(seed=s)[0] for env, s in zip(singles, seeds)]
    K = lqr_gain(venv.params)
    rng = np.random.default_rng(0)
    done = [False] * n
    n_term = n_trunc = 0
    eps = np.array([0.0, 0.3, 1.0, 1.0])
    for t in range(steps):
        assert np.array_equal(v_obs, np.array(s_obs))
        if force_levels is None:
            actions = _force_actions(rng, venv.state, K, eps=eps)
            v_obs, v_rew, v_term, v_trunc, _ = venv.step(actions if t % 2 else actions[:, 0])
        else:
            actions = _policy_actions(rng, venv.state, K, venv.forces, eps=eps)
            v_obs, v_rew, v_term, v_trunc, _ = venv.step(actions)
        for i, env in enumerate(singles):
            if done[i]:
                # next-step autoreset: the vector env ignored this action and reset sub-env i
                s_obs[i], _ = env.reset()
                assert v_rew[i] == 0.0 and not v_term[i] and not v_trunc[i]
                done[i] = False
                continue
            s_obs[i], r, term, trunc, _ = env.step(actions[i] if force_levels is None else int(actions[i]))
            assert (v_rew[i], bool(v_term[i]), bool(v_trunc[i])) == (r, term, trunc)
            done[i] = term or trunc
            n_term += term
            n_trunc += trunc and not term
    assert np.array_equal(v_obs, np.array(s_obs))
    assert n_term > 0 and n_trunc > 0  # both kinds of episode end were exercised


def test_sub_env_independent_of_batch():
    # sub-env 0's trajectory must not depend on what the other sub-envs do
    rng = np.random.default_rng(1)
    acts = rng.integers(2, size=(300, 5))
    v1 = DPOACVectorEnv(num_envs=1)
    v5 = DPOACVectorEnv(num_envs=5)
    o1, _ = v1.reset(seed=[42])
    o5, _ = v5.reset(seed=[42, 1, 2, 3, 4])
    for t in range(300):
        assert np.array_equal(o1[0], o5[0])
        o1 = v1.step(acts[t, :1])[0]
        o5 = v5.step(acts[t])[0]


def test_next_step_autoreset_semantics():
    venv = DPOACVectorEnv(num_envs=2)
    venv.reset(seed=[0, 1])
    venv.state[0] = [3.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # off the track: fails on this step
    obs, rew, term, trunc, _ = venv.step(np.array([0, 0]))
    assert term.tolist() == [True, False] and rew.tolist() == [1.0, 1.0]
    expected_start = DPOACEnv().reset(seed=0)[0]  # draw 1 of sub-env 0's generator
    obs, rew, term, trunc, _ = venv.step(np.array([1, 1]))
    assert rew[0] == 0.0 and not term[0] and not trunc[0]
    assert not np.array_equal(obs[0], expected_start)  # it is the *second* draw
    single = DPOACEnv()
    single.reset(seed=0)
    assert np.array_equal(obs[0], single.reset()[0])


def test_vector_state_settable():
    venv = DPOACVectorEnv(num_envs=3)
    venv.reset(seed=0)
    venv.state = np.zeros((3, 6))
    venv.step(np.array([0, 1, 0]))
    assert venv.state[0, 3] < 0 < venv.state[1, 3]
    with pytest.raises(ValueError, match="shape"):
        venv.state = np.zeros((2, 6))


def test_vector_reset_seed_list_length():
    with pytest.raises(ValueError, match="seeds"):
        DPOACVectorEnv(num_envs=3).reset(seed=[1, 2])


def test_make_vector_factory():
    venv = make_vector({"name": "dpoac", "bounds": None, "force_levels": 5, "max_steps": 100}, num_envs=3)
    assert venv.num_envs == 3 and venv.single_action_space.n == 5 and venv.max_steps == 100
    with pytest.raises(TypeError, match="max_episode_steps"):
        make_vector({"name": "dpoac", "max_episode_steps": 100}, num_envs=1)


@pytest.mark.parametrize("bad", [np.array([0, 2]), np.array([0.0, 1.0]), np.array([0, 1, 1]), np.array([-1, 0])])
def test_vector_step_rejects_bad_actions(bad):
    venv = DPOACVectorEnv(num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        venv.step(bad)


# ---------------------------------------------------- continuous force
BOX = gym.spaces.Box(-30.0, 30.0, shape=(1,), dtype=np.float32)


def test_continuous_spaces():
    import rl_lab  # noqa: F401  (registers rl_lab/DPOAC-v0)

    env = DPOACEnv(force_levels=None)
    assert env.action_space == BOX and env.unwrapped.forces is None
    assert DPOACEnv(force_levels=None, force_max=12.0).action_space == gym.spaces.Box(-12.0, 12.0, (1,), np.float32)
    assert gym.make("rl_lab/DPOAC-v0", force_levels=None).action_space == BOX
    venv = DPOACVectorEnv(num_envs=3, force_levels=None)
    assert venv.single_action_space == BOX and venv.forces is None
    assert venv.action_space == gym.spaces.Box(-30.0, 30.0, shape=(3, 1), dtype=np.float32)
    assert make_vector(DPOACConfig(force_levels=None), num_envs=2).single_action_space == BOX
    assert gym.make_vec("rl_lab/DPOAC-v0", num_envs=2, force_levels=None).single_action_space == BOX


def test_check_env_passes_continuous():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. "we recommend a normalized [-1, 1] Box": the force in N is the spec
        check_env(DPOACEnv(force_levels=None), skip_render_check=True)
        check_env(DPOACEnv(force_levels=None, integrator="dop853", reward="shaped"), skip_render_check=True)
        check_env(DPOACEnv(force_levels=None, render_mode="rgb_array"))


S = np.array([0.1, 0.05, -0.02, 0.3, 0.1, -0.2])


def _step_from(env, state, action):
    env.reset(seed=0)
    env.unwrapped.state = state
    obs = env.step(action)[0]
    return env.unwrapped.state.copy(), obs


@pytest.mark.parametrize("f", [12.5, -7.25, 0.0, 0.1, 30.0])
def test_continuous_step_is_the_model_under_that_force(f):
    # rk4: the same arithmetic as the model's rk4_step, so bit for bit; a float64 action is applied unrounded
    env = DPOACEnv(force_levels=None)
    for action in (np.array([f], dtype=np.float64), np.float64(f), [f]):
        state, obs = _step_from(env, S, action)
        assert np.array_equal(state, rk4_step(S, f, 0.02, env.substeps, PARAMS))
        assert np.array_equal(obs, state.astype(np.float32))
    state, _ = _step_from(DPOACEnv(force_levels=None, integrator="dop853"), S, np.array([f]))
    assert np.array_equal(state, dop853_step(S, f, 0.02, PARAMS))
    # a float32 action is the float32 number, exactly
    state, _ = _step_from(env, S, np.array([f], dtype=np.float32))
    assert np.array_equal(state, rk4_step(S, float(np.float32(f)), 0.02, env.substeps, PARAMS))


def test_continuous_force_equals_the_discrete_level():
    # the same force through either action space: the same next state, bit for bit
    for levels, k in ((2, 1), (2, 0), (5, 1), (5, 2)):
        level = DPOACEnv(force_levels=levels).unwrapped.forces[k]
        discrete, _ = _step_from(DPOACEnv(force_levels=levels), S, k)
        continuous, _ = _step_from(DPOACEnv(force_levels=None), S, np.array([level], dtype=np.float32))
        assert np.array_equal(discrete, continuous)


def test_continuous_actions_beyond_force_max_are_clipped():
    env = DPOACEnv(force_levels=None, force_max=12.0)
    at_max, _ = _step_from(env, S, np.array([12.0], dtype=np.float32))
    at_min, _ = _step_from(env, S, np.array([-12.0], dtype=np.float32))
    assert np.array_equal(_step_from(env, S, np.array([1e6], dtype=np.float32))[0], at_max)
    assert np.array_equal(_step_from(env, S, np.array([12.5]))[0], at_max)
    assert np.array_equal(_step_from(env, S, np.array([-1e6]))[0], at_min)
    assert not np.array_equal(at_max, at_min)
    venv = DPOACVectorEnv(num_envs=3, force_levels=None, force_max=12.0)
    venv.reset(seed=0)
    venv.state = np.tile(S, (3, 1))
    venv.step(np.array([[1e6], [12.0], [-1e6]], dtype=np.float32))
    assert np.array_equal(venv.state, np.stack([at_max, at_max, at_min]))


@pytest.mark.parametrize(
    "bad", [np.array([np.nan]), np.array([np.inf]), np.array([1.0, 2.0]), np.array([[1.0]]), "push", [None]]
)
def test_continuous_step_rejects_bad_actions(bad):
    env = DPOACEnv(force_levels=None)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not a valid action"):
        env.step(bad)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((2, 2)), np.zeros(3), np.zeros((3, 1)), np.array([[0.0], [np.nan]]), np.array([np.inf, 0.0]),
     np.array([["a"], ["b"]]), 1.0],
)  # fmt: skip
def test_continuous_vector_step_rejects_bad_actions(bad):
    venv = DPOACVectorEnv(num_envs=2, force_levels=None)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        venv.step(bad)


def _force_actions(rng, states, K, eps):
    # LQR force, replaced with a chance eps by a uniform draw in [-2 F, 2 F] (half of them clipped):
    # eps 0 balances to truncation, eps 1 falls within a few dozen steps
    u = lqr_force(states, K, 30.0)
    rand = rng.random(len(u)) < eps
    u[rand] = rng.uniform(-60.0, 60.0, size=rand.sum())
    return u.astype(np.float32)[:, None]


def test_continuous_vector_get_state_set_state_resumes_bit_identically():
    kwargs = dict(num_envs=4, force_levels=None, max_steps=40)
    K = lqr_gain(PARAMS)
    eps = np.array([0.0, 0.2, 1.0, 1.0])
    venv = DPOACVectorEnv(**kwargs)
    venv.reset(seed=[3, 1, 4, 1])
    rng = np.random.default_rng(5)
    for _ in range(50):  # past failures and truncations, so the sub-env generators have moved on
        venv.step(_force_actions(rng, venv.state, K, eps))
    saved = venv.get_state()
    actions, first = [], []
    for _ in range(100):
        actions.append(_force_actions(rng, venv.state, K, eps))
        first.append(venv.step(actions[-1])[:4])
    resumed = DPOACVectorEnv(**kwargs)
    resumed.reset(seed=99)  # other generators and states: set_state must replace all of them
    resumed.set_state(saved)
    n_reset = 0
    for a, (obs, rew, term, trunc) in zip(actions, first):
        r_obs, r_rew, r_term, r_trunc, _ = resumed.step(a)
        assert np.array_equal(r_obs, obs) and np.array_equal(r_rew, rew)
        assert np.array_equal(r_term, term) and np.array_equal(r_trunc, trunc)
        n_reset += int((term | trunc).sum())
    assert np.array_equal(resumed.state, venv.state) and n_reset > 0


# ------------------------------------------------------------ registration
def test_gym_make_and_make_vec():
    import rl_lab  # noqa: F401  (registers rl_lab/DPOAC-v0)

    env = gym.make("rl_lab/DPOAC-v0", force_levels=5)
    assert isinstance(env.unwrapped, DPOACEnv) and env.action_space.n == 5
    env.reset(seed=0)
    K = lqr_gain(env.unwrapped.params)
    for t in range(500):
        _, _, terminated, truncated, _ = env.step(int(lqr_action(env.unwrapped.state, K, env.unwrapped.forces)))
        if terminated or truncated:
            break
    assert truncated and not terminated and t == 499  # the env truncates itself at max_steps
    venv = gym.make_vec("rl_lab/DPOAC-v0", num_envs=3, max_steps=50)
    assert isinstance(venv.unwrapped, DPOACVectorEnv) and venv.num_envs == 3
    obs, _ = venv.reset(seed=[1, 2, 3])
    assert obs.shape == (3, 6)


# --------------------------------------------------------------- rendering
def test_render_rgb_array():
    pytest.importorskip("pygame")
    env = DPOACEnv(render_mode="rgb_array")
    env.reset(seed=0)
    env.step(1)
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert (frame != 255).any() and (frame == 255).any()
    env.close()
    venv = DPOACVectorEnv(num_envs=2, render_mode="rgb_array")
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 2 and frames[0].shape == (400, 600, 3)
    venv.close()


def test_render_human_headless():
    pytest.importorskip("pygame")
    env = DPOACEnv(render_mode="human")
    env.reset(seed=0)
    env.step(0)
    env.close()


def test_render_without_pygame_raises(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "pygame" or name.startswith("pygame."):
            raise ImportError("no pygame")
        return real_import(name, *args, **kwargs)

    env = DPOACEnv(render_mode="rgb_array")
    env.reset(seed=0)
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(gym.error.DependencyNotInstalled, match="pygame"):
        env.render()


# ----------------------------------------------------------------- doctest
def test_docstring_examples():
    attempted = 0
    for module in (dpoac, dpoac_model, dpoac_env, dpoac_vector, dpoac_rendering, lqr):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
        assert result.failed == 0, module.__name__
        attempted += result.attempted
    assert attempted >= 8

