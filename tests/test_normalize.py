"""agent.normalize_obs / normalize_reward (rl_lab/kit/normalize.py): SB3's VecNormalize per run.
The statistics against numpy and SB3's RunningMeanStd over a stream, the rewards against the
hand-computed discounted-return scaling, batch invariance, frozen evaluation statistics, saved
agents, and bit-identical resume."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.running_mean_std import RunningMeanStd as SB3RunningMeanStd

from rl_lab.experiment import build
from rl_lab.kit.normalize import Normalizer, RunningMeanStd
from rl_lab.runner import Runner
from rl_lab.saving import load_agents, save_agents
from tests.conftest import RecordedCheckpoints, make_cfg

NORMALIZE = ["agent.normalize_obs=true", "agent.normalize_reward=true"]
SMALL = {"ppo": ["agent.n_steps=16", "agent.batch_size=32", "agent.n_epochs=2"], "a2c": [],
         "reinforce": ["agent.n_steps=32"]}


def test_running_statistics_are_sb3s_and_numpys_over_a_stream():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 2, 4)) for n in rng.integers(1, 6, size=200)]  # (rows, runs, dim)
    ours = RunningMeanStd(2, (4,))
    theirs = [SB3RunningMeanStd(shape=(4,)) for _ in range(2)]
    for b in batches:
        ours.update(b.transpose(1, 0, 2))
        for k in range(2):
            theirs[k].update(b[:, k])
    for k in range(2):  # the same formulas in the same order: equal bit for bit
        np.testing.assert_array_equal(ours.mean[k], theirs[k].mean)
        np.testing.assert_array_equal(ours.var[k], theirs[k].var)
        assert ours.count[k] == theirs[k].count
    # masked rows (a run's stale or finished envs), a run with none left at times: still SB3's bits
    masked, theirs = RunningMeanStd(2, (4,)), [SB3RunningMeanStd(shape=(4,)) for _ in range(2)]
    for b in batches:
        mask = rng.random(b.shape[:2]) < 0.6  # (rows, runs)
        masked.update(b.transpose(1, 0, 2), mask.T)
        for k in range(2):
            if mask[:, k].any():
                theirs[k].update(b[mask[:, k], k])
    for k in range(2):
        np.testing.assert_array_equal(masked.mean[k], theirs[k].mean)
        np.testing.assert_array_equal(masked.var[k], theirs[k].var)
        assert masked.count[k] == theirs[k].count
    stream = np.concatenate(batches)
    # the prior (mean 0, var 1, count 1e-4) weighs 1e-4 against the stream's count
    np.testing.assert_allclose(ours.mean, stream.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(ours.var, stream.var(axis=0), rtol=1e-6)
    np.testing.assert_allclose(ours.count, len(stream) + 1e-4)


def test_observations_and_rewards_are_vecnormalizes_arithmetic():
    """By hand, as vec_normalize.py's step_wait: update, then normalise; G = gamma G + r; G = 0 at an end."""
    rng = np.random.default_rng(1)
    norm = Normalizer(1, 2, 3, obs=True, reward=True, gamma=0.9, clip_obs=2.0, clip_reward=3.0)
    obs_rms, ret_rms, returns = SB3RunningMeanStd(shape=(3,)), SB3RunningMeanStd(shape=()), np.zeros(2)
    stale = np.zeros(2, dtype=bool)
    for t in range(300):
        obs = rng.normal(1.0, 3.0, size=(2, 3))
        got = norm.observe(obs[None])[0]
        if (~stale).any():
            obs_rms.update(obs[~stale])
        expected = np.clip((obs - obs_rms.mean) / np.sqrt(obs_rms.var + 1e-8), -2.0, 2.0)
        np.testing.assert_array_equal(got, expected)
        reward, ended = rng.normal(0.0, 5.0, size=2), rng.random(2) < 0.05
        got_r = norm.scale_reward(reward[None], np.ones((1, 2), dtype=bool), ended[None])[0]
        returns = returns * 0.9 + reward
        ret_rms.update(returns)
        np.testing.assert_array_equal(got_r, np.clip(reward / np.sqrt(ret_rms.var + 1e-8), -3.0, 3.0))
        returns[ended] = 0.0
        stale = ended
    assert (np.abs(got) <= 2.0).all() and norm.obs_rms.count[0] < 600  # the stale observations left out


def test_a_runs_statistics_do_not_depend_on_its_neighbours():
    rng = np.random.default_rng(2)
    three = Normalizer(3, 2, 4, obs=True, reward=True, gamma=0.99)
    alone = Normalizer(1, 2, 4, obs=True, reward=True, gamma=0.99)
    for _ in range(100):
        obs, reward = rng.normal(size=(3, 2, 4)) * [[[1.0]], [[10.0]], [[0.1]]], rng.normal(size=(3, 2))
        valid, ended = rng.random((3, 2)) < 0.9, rng.random((3, 2)) < 0.1
        np.testing.assert_array_equal(three.observe(obs)[1], alone.observe(obs[1:2])[0])
        np.testing.assert_array_equal(three.scale_reward(reward, valid, ended)[1],
                                      alone.scale_reward(reward[1:2], valid[1:2], ended[1:2])[0])


def runner_of(built, steps, callbacks=()):
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                  seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)


def small(agent, *overrides, runs=2, steps=300):
    return build(make_cfg(f"agent={agent}", *SMALL[agent], *NORMALIZE, "runner.envs_per_run=2", "runner.episodes=null",
                          f"runner.runs={runs}", f"runner.steps={steps}", *overrides))


@pytest.mark.parametrize("agent", ["ppo", "a2c", "reinforce"])
def test_normalised_agents_are_batch_invariant_and_resume_bit_identically(agent, tmp_path, one_torch_thread):
    three = small(agent, "runner.seed=0", runs=3)
    res3 = runner_of(three, 300).run()
    # run 2 of seeds 0-2 is run 1 of seeds 1-2 (batches of two runs and more: their kernels round alike)
    two = small(agent, "runner.seed=1")
    res2 = runner_of(two, 300).run()
    n = res2.episodes_R[1]
    np.testing.assert_array_equal(res3.returns_RE[2, :n], res2.returns_RE[1, :n])
    np.testing.assert_array_equal(three.agent.normalizer.obs_rms.var[2], two.agent.normalizer.obs_rms.var[1])
    logged = res2.returns_RE[np.isfinite(res2.returns_RE)]
    assert (logged >= 8).all() and (np.mod(logged, 1) == 0).all()  # CartPole's raw returns: whole episode lengths

    checkpoints = RecordedCheckpoints(tmp_path, every=5)
    runner_of(small(agent, "runner.seed=1"), 300, [checkpoints]).run()
    resumed = runner_of(small(agent, "runner.seed=1"), 300)
    resumed.restore(checkpoints.saved[1])
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, res2.returns_RE)
    np.testing.assert_array_equal(resumed.agent.normalizer.ret_rms.var, two.agent.normalizer.ret_rms.var)


def test_evaluation_uses_the_frozen_statistics_and_saved_agents_keep_them(tmp_path):
    built = small("ppo")
    runner_of(built, 200).run()
    norm = built.agent.normalizer
    before = {k: v.copy() for k, v in norm.state_dict().items()}
    obs = np.random.default_rng(3).normal(size=(2, 2, 4)).astype(np.float32)
    greedy = built.agent.greedy(obs)
    assert all(np.array_equal(before[k], v) for k, v in norm.state_dict().items())  # greedy updates nothing
    paths = save_agents(built.agent, tmp_path, agent_name="ppo", seeds=built.seeds)
    fresh = small("ppo")
    fresh.agent.load_state_dict(load_agents(paths, agent_name="ppo"))
    np.testing.assert_array_equal(fresh.agent.normalizer.obs_rms.mean, norm.obs_rms.mean)
    np.testing.assert_array_equal(fresh.agent.greedy(obs), greedy)
    # off (the default): no statistics, the state as it was
    assert small("ppo", "agent.normalize_obs=false", "agent.normalize_reward=false").agent.normalizer is None
    assert not any(k.startswith(("obs_rms.", "ret_rms.", "norm_")) for k in
                   build(make_cfg("agent=ppo", "runner.runs=2")).agent.state_dict())
