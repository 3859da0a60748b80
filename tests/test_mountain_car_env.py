"""rl_lab.envs.mountain_car: the batched MountainCar-v0 and MountainCarContinuous-v0 equal
Gymnasium's, sub-env by sub-env, bit for bit."""

from __future__ import annotations

import pickle

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from rl_lab.config import ConfigError
from rl_lab.envs.gym import make_gym_vector
from rl_lab.envs.mountain_car import MountainCarContinuousVectorEnv, MountainCarVectorEnv

DISCRETE, CONTINUOUS = "MountainCar-v0", "MountainCarContinuous-v0"
CLASSES = {DISCRETE: MountainCarVectorEnv, CONTINUOUS: MountainCarContinuousVectorEnv}


def gymnasium_vector(env_id, n, **kwargs):
    """Gymnasium's own vector env of ``gymnasium.make(env_id)`` sub-envs, next-step autoreset."""
    return SyncVectorEnv([lambda: gymnasium.make(env_id, **kwargs)] * n, autoreset_mode=AutoresetMode.NEXT_STEP)


def actions(env_id, rng, obs, dtype=np.float32):
    """Mostly a push along the velocity, which builds up the swing (episodes reach the flag and hit
    the left wall), the rest random; continuous forces of 0.3-1.6 (beyond 1: clipped) or -2..2."""
    n = len(obs)
    along = obs[:, 1] > 0
    if env_id == DISCRETE:
        return np.where(rng.random(n) < 0.3, rng.integers(3, size=n), np.where(along, 2, 0))
    force = np.where(along, 1.0, -1.0) * rng.uniform(0.3, 1.6, size=n)
    return np.where(rng.random(n) < 0.3, rng.uniform(-2, 2, size=n), force)[:, None].astype(dtype)


def step_both(env_id, ours, theirs, steps, rng, obs, dtype=np.float32):
    """Step both with the same actions; every array equal (no tolerance). Returns the numbers of
    terminations and truncations, and of observations at the left wall and at top speed."""
    counts = np.zeros(4, dtype=int)
    for _ in range(steps):
        a = actions(env_id, rng, obs, dtype)
        got, want = ours.step(a), theirs.step(a)
        for g, w in zip(got[:4], want[:4]):
            assert g.dtype == w.dtype and g.shape == w.shape
            np.testing.assert_array_equal(g, w)
        obs = got[0]
        counts += [got[2].sum(), got[3].sum(), (obs[:, 0] == np.float32(-1.2)).sum(),
                   (np.abs(obs[:, 1]) == np.float32(0.07)).sum()]
    return counts


@pytest.mark.parametrize("env_id,dtype,kwargs", [
    (DISCRETE, None, {}), (DISCRETE, None, {"goal_velocity": 0.01}),
    (CONTINUOUS, np.float32, {"max_episode_steps": 150}), (CONTINUOUS, np.float64, {"max_episode_steps": 150}),
    (CONTINUOUS, np.float32, {"goal_velocity": 0.02, "max_episode_steps": 150})])
def test_equals_gymnasium_step_for_step_through_autoresets(env_id, dtype, kwargs):
    """Observations, rewards, terminations and truncations equal SyncVectorEnv's of gymnasium.make
    sub-envs exactly (np.array_equal; no tolerance) over 2,500 steps of 6 sub-envs, through the
    flag (terminations), the left wall and the time limit. The continuous env under float32 and
    float64 forces: Gymnasium's numbers change dtype along its step, and the batched env's with them.
    About 85 flags, 6 truncations and 73 wall stops (discrete), 52, 53 and 75 (continuous, at 150 steps)."""
    n = 6
    ours, theirs = CLASSES[env_id](n, **kwargs), gymnasium_vector(env_id, n, **kwargs)
    seeds = [3 * i + 11 for i in range(n)]
    obs, _ = ours.reset(seed=seeds)
    want, _ = theirs.reset(seed=seeds)
    assert obs.dtype == np.float32 and np.array_equal(obs, want)
    terminated, truncated, wall, _ = step_both(env_id, ours, theirs, 2500, np.random.default_rng(0), obs, dtype)
    assert terminated > 20 and truncated > 0 and wall > 20  # the goal, autoresets, time limit and wall exercised


@pytest.mark.parametrize("env_id,dtype", [(DISCRETE, None), (CONTINUOUS, np.float32), (CONTINUOUS, np.float64)])
@pytest.mark.parametrize("goal_velocity", [0, 0.0700000001])
def test_the_edges_of_the_state_as_gymnasiums(env_id, dtype, goal_velocity):
    """States set at the edges, stepped with random actions for a few steps: at top speed either
    way, at the wall moving left, at the flag, beyond the bounds. A goal velocity between 0.07 and
    float32(0.07): Gymnasium's clipped velocity (the Python float 0.07) falls short of it, a
    float32 0.07 would not."""
    edges = np.array([[-0.5, 0.0699], [-0.5, -0.0699], [-1.19, -0.02], [-1.2, 0.0], [0.44, 0.01], [0.5, 0.0],
                      [0.59, 0.07], [0.6, -0.07], [-1.2, -0.07], [0.3, 0.0700001]], dtype=np.float32)
    n = len(edges)
    ours = CLASSES[env_id](n, goal_velocity=goal_velocity)
    theirs = gymnasium_vector(env_id, n, goal_velocity=goal_velocity)
    ours.reset(seed=0)
    theirs.reset(seed=0)
    ours.state, ours.fresh[:] = edges.T.astype(np.float64), False
    for e, s in zip(theirs.envs, edges):  # as a stepped env holds it (continuous: a float32 array)
        e.unwrapped.state = s.copy() if env_id == CONTINUOUS else tuple(np.float64(v) for v in s)
    for seed in range(6):
        rng = np.random.default_rng(seed)
        a = (rng.integers(3, size=n) if env_id == DISCRETE
             else rng.choice([-1.5, -1.0, -0.3, 0.0, 0.7, 1.0, 3.0], size=(n, 1)).astype(dtype))
        for g, w in zip(ours.step(a)[:4], theirs.step(a)[:4]):
            np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("env_id", [DISCRETE, CONTINUOUS])
def test_reset_seeds_and_options_as_gymnasium(env_id):
    """reset(seed=s) seeds sub-env i with s + i; seed=None continues each generator; low/high
    bound the start draw as the single env's reset options do."""
    ours, theirs = CLASSES[env_id](4), gymnasium_vector(env_id, 4)
    np.testing.assert_array_equal(ours.reset(seed=5)[0], theirs.reset(seed=5)[0])
    np.testing.assert_array_equal(ours.reset()[0], theirs.reset()[0])
    options = {"low": -0.3, "high": 0.1}
    np.testing.assert_array_equal(ours.reset(seed=[1, 2, 3, 4], options=options)[0],
                                  theirs.reset(seed=[1, 2, 3, 4], options=options)[0])
    np.testing.assert_array_equal(ours.state, np.array([e.unwrapped.state for e in theirs.envs]).T)
    with pytest.raises(ValueError, match="3 seeds for 4 sub-envs"):
        ours.reset(seed=[1, 2, 3])


@pytest.mark.parametrize("env_id", [DISCRETE, CONTINUOUS])
@pytest.mark.parametrize("n", [1, 3, 64, 5000])  # 5000 sub-envs: past numerics.SMALL, constants broadcast
def test_a_sub_env_does_not_depend_on_its_neighbours_or_n(env_id, n):
    """Sub-env seeded 9, stepped with the same actions, follows the same trajectory whatever its
    neighbours do and however many there are (the last sub-env of n; others random)."""
    rng = np.random.default_rng(1)
    zeros = np.zeros((1, 2), dtype=np.float32)
    mine = [actions(env_id, np.random.default_rng(100 + t), zeros) for t in range(300)]
    env = CLASSES[env_id](n, max_episode_steps=100)
    obs, _ = env.reset(seed=[*rng.integers(1000, size=n - 1).tolist(), 9])
    trace, rewards = [obs[-1]], []
    for a in mine:
        action = actions(env_id, rng, obs)
        action[-1] = a[0]
        obs, reward, term, trunc, _ = env.step(action)
        trace.append(obs[-1])
        rewards.append((reward[-1], term[-1], trunc[-1]))
    alone = CLASSES[env_id](1, max_episode_steps=100)
    obs, _ = alone.reset(seed=[9])
    want, want_rewards = [obs[0]], []
    for a in mine:
        obs, reward, term, trunc, _ = alone.step(a)
        want.append(obs[0])
        want_rewards.append((reward[0], term[0], trunc[0]))
    np.testing.assert_array_equal(np.array(trace), np.array(want))
    assert rewards == want_rewards


@pytest.mark.parametrize("env_id", [DISCRETE, CONTINUOUS])
def test_get_state_set_state_resumes_bit_for_bit(env_id):
    """A snapshot (through pickle, as in a checkpoint) taken where every sub-env resets on the
    next step resumes the same numbers in a fresh env, generators and state dtypes included."""
    env = CLASSES[env_id](5, max_episode_steps=40)
    obs, _ = env.reset(seed=[1, 2, 3, 4, 5])
    rng = np.random.default_rng(3)
    for _ in range(40):  # the 40th step truncates every sub-env: the next one autoresets them all
        obs = env.step(actions(env_id, rng, obs))[0]
    saved = pickle.loads(pickle.dumps(env.get_state()))
    assert saved["prev_done"].all()
    steps, reference = [], []
    for _ in range(150):
        steps.append(actions(env_id, rng, obs))
        reference.append(env.step(steps[-1]))
        obs = reference[-1][0]
    fresh = CLASSES[env_id](5, max_episode_steps=40)
    fresh.set_state(saved)
    for a, want in zip(steps, reference):
        for g, w in zip(fresh.step(a)[:4], want[:4]):
            np.testing.assert_array_equal(g, w)



@pytest.mark.parametrize("env_id", [DISCRETE, CONTINUOUS])
def test_env_kwargs_reach_the_batched_env(env_id):
    env = make_gym_vector(env_id, 2, kwargs={"goal_velocity": 0.01})
    assert isinstance(env, CLASSES[env_id]) and env.goal_velocity == 0.01
    with pytest.raises(ConfigError, match="env.kwargs="):
        make_gym_vector(env_id, 2, kwargs={"gravity": 0.1})


def test_continuous_forces_of_other_dtypes_are_refused():
    env = MountainCarContinuousVectorEnv(2)
    env.reset(seed=0)
    with pytest.raises(TypeError, match="float32 or float64"):
        env.step(np.zeros((2, 1), dtype=np.float16))



@pytest.mark.parametrize("env_id", [DISCRETE, CONTINUOUS])
def test_side_by_side_keeps_the_goal_velocity(env_id):
    """tests/test_batched_classic.py holds side_by_side to episodes one after another; the wide env keeps
    the constructor's goal_velocity."""
    wide, _ = CLASSES[env_id](2, max_episode_steps=10, goal_velocity=0.01).side_by_side([7, 8], episodes=3)
    assert wide.goal_velocity == 0.01
