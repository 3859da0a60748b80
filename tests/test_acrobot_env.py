"""rl_lab.envs.acrobot: the batched Acrobot-v1 equals Gymnasium's, sub-env by sub-env, bit for bit."""

from __future__ import annotations

import pickle

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from rl_lab.config import ConfigError
from rl_lab.envs.acrobot import AcrobotVectorEnv
from rl_lab.envs.gym import make_gym_vector


def gymnasium_vector(n, **kwargs):
    """Gymnasium's own vector env of ``gymnasium.make("Acrobot-v1")`` sub-envs, next-step autoreset."""
    return SyncVectorEnv([lambda: gymnasium.make("Acrobot-v1", **kwargs)] * n, autoreset_mode=AutoresetMode.NEXT_STEP)


def actions(rng, obs):
    """Mostly torque against link 1's swing, which pumps energy (episodes end by swing-up, not
    only by the time limit), a fifth of them random."""
    n = len(obs)
    pump = np.where(obs[:, 4] > 0, 0, 2)
    return np.where(rng.random(n) < 0.2, rng.integers(3, size=n), pump)


def step_both(ours, theirs, steps, rng, obs):
    """Step both with the same actions; every array equal (no tolerance), the float64 physics
    state too. Returns the number of terminations and truncations."""
    ends = np.zeros(2, dtype=int)
    for _ in range(steps):
        a = actions(rng, obs)
        got, want = ours.step(a), theirs.step(a)
        for g, w in zip(got[:4], want[:4]):
            assert g.dtype == w.dtype and g.shape == w.shape
            np.testing.assert_array_equal(g, w)
        np.testing.assert_array_equal(ours.state, np.array([e.unwrapped.state for e in theirs.envs]).T)
        obs = got[0]
        ends += [int(got[2].sum()), int(got[3].sum())]
    return ends


@pytest.mark.parametrize("limit", [500, 100])
def test_equals_gymnasium_step_for_step_through_autoresets(limit):
    """Observations, rewards, terminations, truncations and the physics state equal SyncVectorEnv's
    of gymnasium.make sub-envs exactly over 2,500 steps of 6 sub-envs, through swing-ups
    (terminations) and, at a 100-step limit, truncations: no last-bit difference anywhere (the
    squares are libm's pow, as numpy scalars' ** 2 is; sin and cos are numpy's on both sides):
    139 swing-ups at the 500-step limit, 82 swing-ups and 73 truncations at 100."""
    n = 6
    ours, theirs = AcrobotVectorEnv(n, max_episode_steps=limit), gymnasium_vector(n, max_episode_steps=limit)
    seeds = [5 * i + 3 for i in range(n)]
    obs, _ = ours.reset(seed=seeds)
    want, _ = theirs.reset(seed=seeds)
    assert obs.dtype == np.float32 and np.array_equal(obs, want)
    terminated, truncated = step_both(ours, theirs, 2500, np.random.default_rng(0), obs)
    assert terminated > 20  # swing-ups: the terminal test and the autoresets after it exercised
    assert truncated > 20 if limit == 100 else truncated == 0


def test_nips_dynamics_and_another_dt_as_gymnasiums():
    """book_or_nips and dt set on the instance, as Gymnasium's docstring sets them on its env."""
    ours, theirs = AcrobotVectorEnv(4), gymnasium_vector(4)
    ours.book_or_nips, ours.dt = "nips", 0.1
    for e in theirs.envs:
        e.unwrapped.book_or_nips, e.unwrapped.dt = "nips", 0.1
    obs, _ = ours.reset(seed=[1, 2, 3, 4])
    theirs.reset(seed=[1, 2, 3, 4])
    step_both(ours, theirs, 300, np.random.default_rng(1), obs)


def test_angles_wrap_and_velocities_bound_as_gymnasiums():
    """States at the edges: angles past pi (several turns), velocities past 4 pi and 9 pi."""
    edges = np.array([[3.1, -3.1, 9.0, 0.0], [3.14159, 3.14159, 12.5, -28.2], [-3.1, 0.2, -12.6, 28.3],
                      [0.0, 0.0, 0.0, 0.0], [2.0, -2.0, -30.0, 40.0]])
    ours, theirs = AcrobotVectorEnv(len(edges)), gymnasium_vector(len(edges))
    ours.reset(seed=0)
    theirs.reset(seed=0)
    ours.state, ours.fresh[:] = edges.T.copy(), False
    for e, s in zip(theirs.envs, edges):
        e.unwrapped.state = s.copy()
    obs = ours._observe()
    step_both(ours, theirs, 5, np.random.default_rng(2), obs)


def test_reset_seeds_and_options_as_gymnasium():
    """reset(seed=s) seeds sub-env i with s + i; seed=None continues each generator; low/high
    bound the start draw as AcrobotEnv.reset's options do (the observation from a float32 state)."""
    ours, theirs = AcrobotVectorEnv(4), gymnasium_vector(4)
    np.testing.assert_array_equal(ours.reset(seed=5)[0], theirs.reset(seed=5)[0])
    np.testing.assert_array_equal(ours.reset()[0], theirs.reset()[0])
    options = {"low": -0.2, "high": 0.3}
    np.testing.assert_array_equal(ours.reset(seed=[1, 2, 3, 4], options=options)[0],
                                  theirs.reset(seed=[1, 2, 3, 4], options=options)[0])
    np.testing.assert_array_equal(ours.state, np.array([e.unwrapped.state for e in theirs.envs], dtype=np.float64).T)
    with pytest.raises(ValueError, match="3 seeds for 4 sub-envs"):
        ours.reset(seed=[1, 2, 3])
    with pytest.raises(RuntimeError, match="Call reset"):
        AcrobotVectorEnv(1).step(np.array([0]))


def test_float_power_is_numpys_scalar_power():
    """_dsdt squares numpy float64 scalars (libm pow, about 1 in 1,000 one ulp off x * x);
    np.float_power gives those bits for arrays (np.power and np.square do not)."""
    x = np.random.default_rng(4).uniform(-30, 30, 200_000)
    want = np.array([v ** 2 for v in x])
    assert np.count_nonzero(np.square(x) != want) > 50
    np.testing.assert_array_equal(np.float_power(x, 2.0), want)


@pytest.mark.parametrize("n", [1, 3, 64, 5000])  # 5000 sub-envs: past numerics.SMALL, constants broadcast
def test_a_sub_env_does_not_depend_on_its_neighbours_or_n(n):
    """Sub-env seeded 9, stepped with the same actions, follows the same trajectory whatever its
    neighbours do and however many there are (the last sub-env of n; others random)."""
    rng = np.random.default_rng(1)
    mine = np.random.default_rng(2).integers(3, size=250)
    env = AcrobotVectorEnv(n, max_episode_steps=100)
    obs, _ = env.reset(seed=[*rng.integers(1000, size=n - 1).tolist(), 9])
    trace, rewards = [obs[-1]], []
    for a in mine:
        action = rng.integers(3, size=n)
        action[-1] = a
        obs, reward, _, trunc, _ = env.step(action)
        trace.append(obs[-1])
        rewards.append((reward[-1], trunc[-1]))
    alone = AcrobotVectorEnv(1, max_episode_steps=100)
    obs, _ = alone.reset(seed=[9])
    want, want_rewards = [obs[0]], []
    for a in mine:
        obs, reward, _, trunc, _ = alone.step(np.array([a]))
        want.append(obs[0])
        want_rewards.append((reward[0], trunc[0]))
    np.testing.assert_array_equal(np.array(trace), np.array(want))
    assert rewards == want_rewards


def test_get_state_set_state_resumes_bit_for_bit():
    """A snapshot (through pickle, as in a checkpoint) taken where every sub-env resets on the
    next step resumes the same numbers in a fresh env, generators included."""
    env = AcrobotVectorEnv(5, max_episode_steps=40)
    env.reset(seed=[1, 2, 3, 4, 5])
    rng = np.random.default_rng(3)
    for _ in range(40):  # the 40th step truncates every sub-env: the next one autoresets them all
        env.step(rng.integers(3, size=5))
    saved = pickle.loads(pickle.dumps(env.get_state()))
    assert saved["prev_done"].all()
    steps = [rng.integers(3, size=5) for _ in range(120)]
    reference = [env.step(a) for a in steps]
    fresh = AcrobotVectorEnv(5, max_episode_steps=40)
    fresh.set_state(saved)
    for a, want in zip(steps, reference):
        for g, w in zip(fresh.step(a)[:4], want[:4]):
            np.testing.assert_array_equal(g, w)



def test_env_kwargs_gymnasium_does_not_take_are_refused():
    """Acrobot-v1 takes no keyword arguments in gymnasium.make; neither does the batched env."""
    with pytest.raises(ConfigError, match="env.kwargs="):
        make_gym_vector("Acrobot-v1", 2, kwargs={"book_or_nips": "nips"})
    with pytest.raises(ConfigError, match="env.kwargs="):
        make_gym_vector("Acrobot-v1", 2, kwargs={"book_or_nips": "nips"}, vectorization="sync")
    env = AcrobotVectorEnv(1)
    env.torque_noise_max = 0.1
    env.reset(seed=0)
    with pytest.raises(NotImplementedError, match="env.vectorization=sync"):
        env.step(np.array([0]))



def test_side_by_side_keeps_the_instances_settings():
    """tests/test_batched_classic.py holds side_by_side to episodes one after another; the wide env also
    keeps what was set on the instance, as Gymnasium's attributes are (dt here)."""
    env = AcrobotVectorEnv(2, max_episode_steps=10)
    env.dt = 0.1
    wide, _ = env.side_by_side([7, 8], episodes=3)
    assert wide.dt == 0.1
