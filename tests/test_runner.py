"""The shared loop: lockstep runs, episode accounting, autoreset, reproducibility."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from rl_lab.agents.base import Agent
from rl_lab.envs.cartpole import PerRunCartPoleVectorEnv
from rl_lab.experiment import build, train
from tests.conftest import make_cfg


def tiny(*overrides, runs=3, episodes=30):
    cfg = make_cfg(f"runner.runs={runs}", f"runner.episodes={episodes}", "schedule.horizon=2000", *overrides)
    built = build(cfg)
    return built, train(built, episodes)


def test_batch_invariance_run_alone_equals_run_in_batch_of_8():
    """Run k's results (and learned table) do not depend on which runs share its batch."""
    k = 5
    batch8, res8 = tiny("runner.seed=0", runs=8, episodes=60)
    alone, res1 = tiny(f"runner.seed={k}", runs=1, episodes=60)
    np.testing.assert_array_equal(res8.returns_RE[k], res1.returns_RE[0])
    np.testing.assert_array_equal(res8.lengths_RE[k], res1.lengths_RE[0])
    np.testing.assert_array_equal(res8.epsilon_RE[k], res1.epsilon_RE[0])
    np.testing.assert_array_equal(batch8.agent.q_RSA[k], alone.agent.q_RSA[0])


def test_same_seed_same_numbers_different_seed_differs():
    _, a = tiny("runner.seed=3")
    _, b = tiny("runner.seed=3")
    _, c = tiny("runner.seed=4")
    np.testing.assert_array_equal(a.returns_RE, b.returns_RE)
    assert not np.array_equal(a.returns_RE, c.returns_RE)
    # run k of seed s is run k-1 of seed s+1
    np.testing.assert_array_equal(a.returns_RE[1:], c.returns_RE[:-1])


def test_every_run_logs_exactly_e_episodes_and_counts_only_transitions():
    _, res = tiny(runs=4, episodes=25)
    assert res.returns_RE.shape == (4, 25)
    assert not np.isnan(res.returns_RE).any()
    # CartPole pays 1 per transition, so return == length, and the lengths add
    # up to the transitions counted: autoreset steps are in neither
    np.testing.assert_array_equal(res.returns_RE, res.lengths_RE)
    assert res.lengths_RE.sum() == res.env_steps
    # lockstep: the vector env stepped for the slowest run, plus one reset step per episode
    slowest = (res.lengths_RE + 1).sum(axis=1).max()
    assert res.vector_steps == slowest - 1


class Recorder(Agent):
    """Random actions; records every batch the runner hands to learn()."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.rows = []
        self.ended = []

    def act(self, obs_RO, epsilon_R):
        return np.array([rng.integers(2) for rng in self.rngs])

    def learn(self, batch):
        self.rows.append(batch)

    def end_episodes(self, done_R):
        self.ended.append(done_R.copy())


def run_recorder(runs, episodes, max_steps):
    from rl_lab.runner import Runner
    from rl_lab.seeding import run_seeds, run_streams

    seeds = run_seeds(0, runs)
    env_seeds, rngs = run_streams(seeds)
    env = PerRunCartPoleVectorEnv(num_envs=runs, max_episode_steps=max_steps)
    agent = Recorder(config=None, observation_space=env.single_observation_space,
                     action_space=env.single_action_space, num_runs=runs, rngs=rngs)
    sched = lambda n: np.zeros(len(n))  # noqa: E731
    res = Runner(env=env, agent=agent, schedule=sched, episodes=episodes, seeds=seeds, env_seeds=env_seeds).run()
    return agent, res


def test_autoreset_step_is_masked_and_truncation_is_flagged():
    agent, res = run_recorder(runs=2, episodes=3, max_steps=5)
    mask = np.array([b.mask_R for b in agent.rows])
    trunc = np.array([b.truncated_R for b in agent.rows])
    term = np.array([b.terminated_R for b in agent.rows])
    # episodes of at most 5 steps: each done row is followed by a masked reset row
    for r in range(2):
        done_rows = np.flatnonzero((trunc[:, r] | term[:, r]) & mask[:, r])
        assert len(done_rows) == 3
        for t in done_rows[:-1]:
            assert not mask[t + 1, r]
            # the reset row's observation is a fresh start drawn in [-0.05, 0.05]
            assert np.all(np.abs(agent.rows[t + 1].next_obs_RO[r]) <= 0.05 + 1e-6)
    assert mask.sum() == res.env_steps
    assert (trunc & mask).sum() == (res.lengths_RE == 5).sum()
    # end_episodes saw each run's 3 episodes
    assert np.array(agent.ended).sum(axis=0).tolist() == [3, 3]


def test_finished_runs_are_masked_while_others_continue():
    agent, res = run_recorder(runs=3, episodes=4, max_steps=200)
    mask = np.array([b.mask_R for b in agent.rows])
    for r in range(3):
        last_live = np.flatnonzero(mask[:, r]).max()
        assert mask[: last_live + 1, r].sum() == res.lengths_RE[r].sum()
        assert not mask[last_live + 1 :, r].any()


def test_vector_cartpole_sub_env_equals_gymnasium_single_env():
    """Gymnasium's physics, per-sub-env seeding: sub-env i == CartPole-v1 seeded s_i."""
    seeds = [11, 12, 13]
    venv = PerRunCartPoleVectorEnv(num_envs=3)
    obs, _ = venv.reset(seed=seeds)
    singles = [gymnasium.make("CartPole-v1") for _ in seeds]
    sobs = [e.reset(seed=s)[0] for e, s in zip(singles, seeds)]
    rng = np.random.default_rng(0)
    pending = [False] * 3
    for _ in range(300):
        a = rng.integers(2, size=3)
        obs, r, term, trunc, _ = venv.step(a)
        for i, env in enumerate(singles):
            if pending[i]:  # vector env's next-step autoreset
                sobs[i], _ = env.reset()
                pending[i] = False
                np.testing.assert_allclose(obs[i], sobs[i], atol=1e-6)
                continue
            sobs[i], sr, st, str_, _ = env.step(int(a[i]))
            np.testing.assert_allclose(obs[i], sobs[i], atol=1e-5)
            assert (st, str_) == (term[i], trunc[i])
            pending[i] = st or str_


@pytest.mark.slow  # a learning run: make e2e
def test_tabular_q_learns_cartpole():
    _, res = tiny("runner.seed=0", "schedule.horizon=10000", runs=8, episodes=300)
    first, last = res.returns_RE[:, :50].mean(), res.returns_RE[:, -50:].mean()
    print(f"tabular_q on CartPole, 8 runs: first 50 episodes {first:.1f}, last 50 {last:.1f}")
    assert first < 40  # near random (about 22) while exploring
    assert last > 100  # measured about 170 with these settings


def test_random_agent_does_not_learn():
    _, res = tiny("agent=random", runs=4, episodes=100)
    assert 15 < res.returns_RE.mean() < 35  # random CartPole episodes last about 22 steps


def test_envs_per_run_batch_invariance_and_exact_budgets():
    """E envs per run: run k's numbers do not depend on R or its neighbours, and each run
    logs exactly its episodes (from all its envs, in the order they ended)."""
    batch, res3 = tiny("runner.seed=0", "runner.envs_per_run=3", runs=3, episodes=40)
    alone, res1 = tiny("runner.seed=2", "runner.envs_per_run=3", runs=1, episodes=40)
    np.testing.assert_array_equal(res3.returns_RE[2], res1.returns_RE[0])
    np.testing.assert_array_equal(batch.agent.q_RSA[2], alone.agent.q_RSA[0])
    assert batch.env.num_envs == 9 and res3.returns_RE.shape == (3, 40)
    np.testing.assert_array_equal(res3.returns_RE, res3.lengths_RE)
    # a run's transitions when each episode ended: its envs interleave, so at least the finished lengths
    assert (np.diff(res3.env_steps_RE, axis=1) >= 0).all()
    assert (res3.env_steps_RE >= np.cumsum(res3.lengths_RE, axis=1)).all()
    assert (res3.env_steps_RE[:, 3:] > np.cumsum(res3.lengths_RE, axis=1)[:, 3:]).any()
    # three envs per run: about three episodes end per vector step of a run, so far fewer steps
    _, res_one = tiny("runner.seed=0", runs=3, episodes=40)
    assert res3.vector_steps < 0.6 * res_one.vector_steps


def test_envs_per_run_with_a_step_budget_is_exact():
    from rl_lab.experiment import build
    from rl_lab.runner import Runner

    cfg = make_cfg("runner.runs=2", "runner.envs_per_run=4", "runner.steps=1001", "runner.episodes=null")
    built = build(cfg)
    runner = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=1001,
                    seeds=built.seeds, env_seeds=built.env_seeds)
    res = runner.run()
    np.testing.assert_array_equal(runner.steps_R, [1001, 1001])  # not a multiple of E: still exact
    assert res.env_steps == 2002


def test_sub_env_seeds_extend_the_runs_env_seed():
    from rl_lab.seeding import run_streams, sub_env_seeds

    seeds = np.arange(3)
    env_seeds, _ = run_streams(seeds)
    four = sub_env_seeds(seeds, 4)
    assert sub_env_seeds(seeds, 1) == env_seeds and four[::4] == env_seeds
    assert len(set(four)) == 12
    assert sub_env_seeds(np.array([2]), 4) == four[8:]  # run 2's envs do not depend on the other runs


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit euler"])
@pytest.mark.parametrize("n", [6, 20])  # at most ROWS_MAX sub-envs: Python floats row by row; above: arrays
def test_vector_cartpole_steps_as_gymnasiums_vector_env_bit_for_bit(integrator, n):
    """The same starts, the same actions: every observation, reward and flag equal to
    Gymnasium's CartPoleVectorEnv, through terminations, truncations and resets, with either
    of Gymnasium's integrators (ours writes the Euler update as one expression), on both of
    the step's paths."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    from rl_lab.envs.cartpole import ROWS_MAX

    assert (n <= ROWS_MAX) == (n == 6)
    ours = PerRunCartPoleVectorEnv(num_envs=n, max_episode_steps=40)
    theirs = CartPoleVectorEnv(num_envs=n, max_episode_steps=40)
    ours.kinematics_integrator = theirs.kinematics_integrator = integrator
    ours.reset(seed=list(range(n)))
    theirs.reset(seed=0)
    theirs.state = ours.state.copy()
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(2000):
        a = rng.integers(2, size=n)
        resetting = theirs.prev_done.copy()
        np.testing.assert_array_equal(ours.prev_done, resetting)
        (obs, r, term, trunc, _), (obs2, r2, term2, trunc2, _) = ours.step(a), theirs.step(a)
        theirs.state[:, resetting] = ours.state[:, resetting]  # a reset start is each sub-env's own draw
        np.testing.assert_array_equal(obs[~resetting], obs2[~resetting])
        for got, want in ((r, r2), (term, term2), (trunc, trunc2)):
            np.testing.assert_array_equal(got, want)
            assert got.dtype == want.dtype
        np.testing.assert_array_equal(ours.state, theirs.state)
        resets += int(resetting.sum())
    assert resets > 100  # the check went through many episode ends, both kinds


def test_vector_cartpole_rows_path_takes_an_infinite_state_as_the_arrays_do():
    """math.cos(inf) raises where np.cos gives NaN: a sub-env driven to an infinite angle steps on
    the array path instead, NaN where Gymnasium's vector env has NaN, and no episode ends on NaN."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    ours, theirs = PerRunCartPoleVectorEnv(num_envs=2), CartPoleVectorEnv(num_envs=2)
    ours.reset(seed=[0, 1])
    theirs.reset(seed=0)
    ours.state[2, 1] = np.inf
    theirs.state = ours.state.copy()
    with np.errstate(invalid="ignore"):
        obs, _, term, _, _ = ours.step(np.array([0, 1]))
        obs2, _, term2, _, _ = theirs.step(np.array([0, 1]))
    np.testing.assert_array_equal(obs, obs2)  # NaN in the same places (assert_array_equal treats NaN as equal)
    assert np.isnan(obs[1]).any() and not np.isnan(obs[0]).any()
    np.testing.assert_array_equal(term, term2)


def test_every_reset_start_is_gymnasiums_own_draw_bit_for_bit():
    """Sub-env k's successive starts (its first and each autoreset) are, in float64, the starts
    of gymnasium.make("CartPole-v1") reset with k's seed and then reset again and again."""
    seeds = [3, 4]
    venv = PerRunCartPoleVectorEnv(num_envs=2, max_episode_steps=5)
    venv.reset(seed=seeds)
    starts = [[venv.state[:, k].copy()] for k in range(2)]
    for _ in range(60):  # every 5th step ends an episode at the latest, the next one starts anew
        resetting = venv.prev_done.copy()
        venv.step(np.zeros(2, dtype=np.int64))
        for k in np.flatnonzero(resetting):
            starts[k].append(venv.state[:, k].copy())
    for k, seed in enumerate(seeds):
        single = gymnasium.make("CartPole-v1").unwrapped
        single.reset(seed=seed)
        want = [np.array(single.state, dtype=np.float64)]
        while len(want) < len(starts[k]):
            single.reset()
            want.append(np.array(single.state, dtype=np.float64))
        assert len(want) > 10
        np.testing.assert_array_equal(np.array(starts[k]), np.array(want))


def test_learn_is_given_the_epsilon_each_action_was_chosen_at():
    """Transitions.epsilon_R is the schedule's epsilon that act got in the same step, per run."""
    from rl_lab.agents.tabular_q import TabularQ

    pairs = []

    class Seen(TabularQ):
        def act(self, obs_RO, epsilon_R):
            pairs.append([np.array(epsilon_R)])
            return super().act(obs_RO, epsilon_R)

        def learn(self, batch):
            pairs[-1].append(batch.epsilon_R)
            super().learn(batch)

    built = build(make_cfg("runner.runs=3", "runner.episodes=5", "schedule.horizon=300"))
    agent = Seen(config=built.agent.config, observation_space=built.env.single_observation_space,
                 action_space=built.env.single_action_space, num_runs=3, rngs=[np.random.default_rng(k) for k in range(3)],
                 env_config=built.agent.env_config)
    from rl_lab.runner import Runner
    Runner(env=built.env, agent=agent, schedule=built.schedule, episodes=5, seeds=built.seeds,
           env_seeds=built.env_seeds).run()
    assert len(pairs) > 50
    for acted, learned in pairs:
        np.testing.assert_array_equal(learned, acted)
    assert pairs[0][0][0] == 1.0 and 0.0 < pairs[60][0][0] < 1.0  # the schedule's decay, seen by learn
