"""rl_lab.envs.pendulum: the batched Pendulum-v1 equals Gymnasium's, sub-env by sub-env, bit for bit."""

from __future__ import annotations

import pickle

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from rl_lab.config import ConfigError
from rl_lab.envs.gym import make_gym_vector
from rl_lab.envs.pendulum import PendulumVectorEnv, scalar_square


def gymnasium_vector(n, **kwargs):
    """Gymnasium's own vector env of ``gymnasium.make("Pendulum-v1")`` sub-envs, next-step autoreset."""
    return SyncVectorEnv([lambda: gymnasium.make("Pendulum-v1", **kwargs)] * n, autoreset_mode=AutoresetMode.NEXT_STEP)


def torques(rng, n, dtype):
    """Random torques, a quarter of them beyond max_torque (the clipping is exercised)."""
    return rng.uniform(-2.5, 2.5, size=(n, 1)).astype(dtype)


@pytest.mark.parametrize("dtype,kwargs", [(np.float32, {}), (np.float64, {"g": 9.81, "max_episode_steps": 37})])
def test_equals_gymnasium_step_for_step_through_autoresets(dtype, kwargs):
    """Observations, rewards, terminations and truncations equal SyncVectorEnv's of gymnasium.make
    sub-envs exactly (np.array_equal; no tolerance), over 3,000 steps of 8 sub-envs: 14 truncations
    of 200-step episodes each at the defaults, 78 of 37 steps with g=9.81; actions float32 (the action
    space's) or float64 (the arithmetic on the torque follows its dtype, as Gymnasium's does)."""
    n, steps = 8, 3000
    ours, theirs = PendulumVectorEnv(n, **kwargs), gymnasium_vector(n, **kwargs)
    seeds = [3 * i + 11 for i in range(n)]
    obs, _ = ours.reset(seed=seeds)
    want, _ = theirs.reset(seed=seeds)
    assert obs.dtype == np.float32 and np.array_equal(obs, want)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        action = torques(rng, n, dtype)
        got, want = ours.step(action), theirs.step(action)
        for g, w in zip(got[:4], want[:4]):
            assert g.dtype == w.dtype and g.shape == w.shape
            np.testing.assert_array_equal(g, w)
        ends += int(got[3].sum())
    assert ends == n * (steps // (kwargs.get("max_episode_steps", 200) + 1))  # autoresets exercised
    assert not np.isclose(got[1], 0).all()


def test_reset_seeds_and_options_as_gymnasium():
    """reset(seed=s) seeds sub-env i with s + i; seed=None continues each generator; x_init/y_init
    bound the start draw as PendulumEnv.reset's options do."""
    ours, theirs = PendulumVectorEnv(4), gymnasium_vector(4)
    np.testing.assert_array_equal(ours.reset(seed=5)[0], theirs.reset(seed=5)[0])
    np.testing.assert_array_equal(ours.reset()[0], theirs.reset()[0])
    options = {"x_init": np.pi / 2, "y_init": 0.5}
    np.testing.assert_array_equal(ours.reset(seed=[1, 2, 3, 4], options=options)[0],
                                  theirs.reset(seed=[1, 2, 3, 4], options=options)[0])
    assert np.abs(ours.state[1]).max() <= 0.5
    single, _ = gymnasium.make("Pendulum-v1").reset(seed=123, options={"x_init": np.pi / 2, "y_init": 0.5})
    np.testing.assert_array_equal(ours.reset(seed=[123, 0, 0, 0], options=options)[0][0], single)
    with pytest.raises(ValueError, match="3 seeds for 4 sub-envs"):
        ours.reset(seed=[1, 2, 3])


@pytest.mark.parametrize("n", [1, 3, 64, 5000])  # 5000 sub-envs: past numerics.SMALL, constants broadcast
def test_a_sub_env_does_not_depend_on_its_neighbours_or_n(n):
    """Sub-env seeded 9, stepped with the same torques, follows the same trajectory whatever its
    neighbours do and however many there are (the last sub-env of n; others random)."""
    rng = np.random.default_rng(1)
    mine = torques(np.random.default_rng(2), 450, np.float32)
    env = PendulumVectorEnv(n, max_episode_steps=100)
    obs, _ = env.reset(seed=[*rng.integers(1000, size=n - 1).tolist(), 9])
    trace, rewards = [obs[-1]], []
    for a in mine:
        action = torques(rng, n, np.float32)
        action[-1] = a
        obs, reward, _, trunc, _ = env.step(action)
        trace.append(obs[-1])
        rewards.append((reward[-1], trunc[-1]))
    alone = PendulumVectorEnv(1, max_episode_steps=100)
    obs, _ = alone.reset(seed=[9])
    want, want_rewards = [obs[0]], []
    for a in mine:
        obs, reward, _, trunc, _ = alone.step(a[None])
        want.append(obs[0])
        want_rewards.append((reward[0], trunc[0]))
    np.testing.assert_array_equal(np.array(trace), np.array(want))
    assert rewards == want_rewards


def test_get_state_set_state_resumes_bit_for_bit():
    """A snapshot (through pickle, as in a checkpoint) taken where some sub-envs reset on the next
    step resumes the same numbers in a fresh env, generators included."""
    env = PendulumVectorEnv(5, max_episode_steps=40)
    env.reset(seed=[1, 2, 3, 4, 5])
    rng = np.random.default_rng(3)
    for _ in range(40):  # the 40th step truncates every sub-env: the next one autoresets them all
        env.step(torques(rng, 5, np.float32))
    saved = pickle.loads(pickle.dumps(env.get_state()))
    assert saved["prev_done"].all()
    actions = [torques(rng, 5, np.float32) for _ in range(150)]
    reference = [env.step(a) for a in actions]
    fresh = PendulumVectorEnv(5, max_episode_steps=40)
    fresh.set_state(saved)
    # a snapshot of the env before ClassicVectorEnv: no fresh/started, NaN torques where fresh
    old = {k: v for k, v in saved.items() if k not in ("fresh", "started")}
    old["last_u"] = np.where(saved["fresh"], np.nan, saved["last_u"])
    older = PendulumVectorEnv(5, max_episode_steps=40)
    older.set_state(old)
    for a, want in zip(actions, reference):
        for g, w, o in zip(fresh.step(a)[:4], want[:4], older.step(a)[:4]):
            np.testing.assert_array_equal(g, w)
            np.testing.assert_array_equal(o, w)


def test_scalar_square_is_numpys_scalar_power():
    """Gymnasium's reward squares numpy scalars (libm pow, about 1 in 1,000 results one ulp off
    x * x); scalar_square gives those bits from arrays, float64 and float32, edge values included."""
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform(-20, 20, 300_000), [0.0, -0.0, 1.0, 2.0 ** -30, 8.0, np.pi, np.nan]])
    assert np.count_nonzero(np.square(x[:300_000]) != [v ** 2 for v in x[:300_000]]) > 50  # the plain square differs
    for values in (x, x.astype(np.float32), rng.uniform(-2, 2, 300_000).astype(np.float32)):
        got = scalar_square(values)
        assert got.dtype == values.dtype
        np.testing.assert_array_equal(got, np.array([v ** 2 for v in values], dtype=values.dtype))



def test_env_kwargs_reach_the_batched_env():
    env = make_gym_vector("Pendulum-v1", 2, kwargs={"g": 3.0})
    assert isinstance(env, PendulumVectorEnv) and env.g == 3.0
    with pytest.raises(ConfigError, match="env.kwargs="):
        make_gym_vector("Pendulum-v1", 2, kwargs={"gravity": 3.0})

