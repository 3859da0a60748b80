"""Greedy evaluation during training and best-agent selection."""

from __future__ import annotations

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from rl_lab.agents.base import Agent
from rl_lab.experiment import build, make_agent, make_env, run_experiment
from rl_lab.callbacks.evaluation import EvalCallback
from rl_lab.runner import Runner, evaluate
from rl_lab.seeding import check_seeds
from rl_lab.saving import load_agents
from tests.conftest import RecordedCheckpoints, copied_store, make_cfg

OVR = ["runner.episodes=120", "schedule.horizon=3000", "runner.eval_every=30", "runner.eval_every_episodes=4",
       "runner.eval_episodes=5", "runner.progress=none"]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("periodic")
    uri = copied_store(tmp / "m.db")
    cfg = make_cfg("runner.runs=3", *OVR, f"tracking.uri={uri}", f"tracking.artifact_location={tmp / 'art'}")
    return cfg, uri, run_experiment(cfg, output_dir=tmp / "out", resolved={"runner": {"runs": 3}})


def test_checks_are_logged_per_run_at_their_episode(report):
    cfg, uri, rep = report
    client = MlflowClient(uri)
    for run_id in rep.child_run_ids:
        hist = client.get_metric_history(run_id, "periodic_eval_return")
        assert sorted(m.step for m in hist) == [30, 60, 90, 120]
    parent_hist = client.get_metric_history(rep.parent_run_id, "periodic_eval_mean")
    assert sorted(m.step for m in parent_hist) == [30, 60, 90, 120]


def test_saved_agent_is_each_runs_best_snapshot(report):
    cfg, uri, rep = report
    client = MlflowClient(uri)
    best_scores, best_checks = [], []
    for run_id in rep.child_run_ids:
        hist = sorted(client.get_metric_history(run_id, "periodic_eval_return"), key=lambda m: m.step)
        values = [m.value for m in hist]
        best_scores.append(max(values))
        best_checks.append(int(np.argmax(values)))  # first maximum: ties keep the earlier snapshot
        assert client.get_run(run_id).data.metrics["best_check_episode"] == 30 * (best_checks[-1] + 1)
    # re-evaluating the saved (best) agents on each run's best check seeds reproduces the best scores
    built = build(cfg)
    agent = make_agent(cfg, built.env, [np.random.default_rng(0) for _ in range(3)])
    agent.load_state_dict(load_agents(rep.agent_paths, agent_name="tabular_q"))
    for k in range(3):
        seeds = check_seeds(built.seeds, best_checks[k])
        res = evaluate(agent, make_env(cfg.env, 3), episodes=4, env_seeds=seeds, seeds=built.seeds)
        assert res.returns_RE[k].mean() == pytest.approx(best_scores[k])
    assert rep.summary["best_periodic_eval_mean"] == pytest.approx(np.mean(best_scores))
    assert {p.name for p in (rep.output_dir / "agents_final").iterdir()} == {"run-0.npz", "run-1.npz", "run-2.npz"}
    assert "best_agent_eval_return_mean" in rep.summary and "eval_return_mean" in rep.summary
    assert 0.0 <= rep.summary["best_agent_eval_success_rate"] <= 1.0


@pytest.mark.parametrize("eval_epsilon", [0.0, 0.3])
def test_periodic_scores_are_batch_invariant(tmp_path, eval_epsilon):
    """Run 2 alone scores as run 2 in a batch of 3, greedy or with eval_epsilon (whose
    exploration streams are per run and per check)."""
    def scores(runs, seed):
        cfg = make_cfg(f"runner.runs={runs}", f"runner.seed={seed}", *OVR, "tracking.enabled=false",
                       "runner.save_agents=false", "runner.value_slice=false", f"runner.eval_epsilon={eval_epsilon}")
        return run_experiment(cfg, output_dir=tmp_path / f"{runs}-{seed}", resolved={}).summary

    # the best periodic score of run 2 alone equals run 2 in a batch of 3
    alone = scores(1, 2)["best_periodic_eval_mean"]
    cfg = make_cfg("runner.runs=3", *OVR, "tracking.enabled=false", "runner.save_agents=false")
    built = build(cfg)
    periodic = EvalCallback(agent=built.agent, play=evaluate, make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0)] * 3),
                            make_env=lambda: make_env(cfg.env, 3), seeds=built.seeds, every=30, episodes=4,
                            total_episodes=120, epsilon=eval_epsilon)
    Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=120, seeds=built.seeds,
           env_seeds=built.env_seeds, callbacks=[periodic]).run()
    assert periodic.best_score_R[2] == pytest.approx(alone)
    assert np.isfinite(periodic.scores_RC).all()


@pytest.mark.parametrize("stop_at", [None, 0.0])
def test_periodic_state_survives_a_checkpoint(stop_at, tmp_path):
    """Scores, best snapshots, and (stop_at: every run stops at its first check) which
    runs stopped learning: a resumed run continues exactly."""
    from rl_lab import checkpoint as ckpt
    cfg = make_cfg("runner.runs=2", *OVR, "tracking.enabled=false")

    def fresh(*extra):
        built = build(cfg)
        periodic = EvalCallback(agent=built.agent, play=evaluate, make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0)] * 2),
                                make_env=lambda: make_env(cfg.env, 2), seeds=built.seeds, every=30, episodes=4,
                                total_episodes=120, stop_at=stop_at)
        runner = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=120, seeds=built.seeds,
                        env_seeds=built.env_seeds, callbacks=[periodic, *extra])
        return runner, periodic

    reference_runner, reference = fresh()
    reference_result = reference_runner.run()
    checkpoints = RecordedCheckpoints(tmp_path, every=45)
    first, _ = fresh(checkpoints)
    first.run()
    resumed, periodic = fresh()
    resumed.restore(checkpoints.saved[0])
    if stop_at is not None:
        assert periodic.frozen_R.all()  # restored: both stopped at the first check, before the checkpoint
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference_result.returns_RE)
    np.testing.assert_array_equal(periodic.scores_RC, reference.scores_RC)
    np.testing.assert_array_equal(periodic.best_state()["q_RSA"], reference.best_state()["q_RSA"])


def periodic_run(cfg, runs, stop_at=None, epsilon=0.0):
    built = build(cfg)
    periodic = EvalCallback(agent=built.agent, play=evaluate, make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0)] * runs),
                            make_env=lambda: make_env(cfg.env, runs), seeds=built.seeds, every=30, episodes=4,
                            total_episodes=120, stop_at=stop_at, epsilon=epsilon)
    result = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=120, seeds=built.seeds,
                    env_seeds=built.env_seeds, callbacks=[periodic]).run()
    return built, periodic, result


def test_stop_learning_at_freezes_a_run_at_the_check_that_reached_it():
    """runner.stop_learning_at: a run stops learning at its first check scoring >= the
    threshold, with its weights set back to that check's snapshot, and plays on; the
    other runs' numbers do not change at all."""
    cfg = make_cfg("runner.runs=3", *OVR, "tracking.enabled=false")
    _, reference, ref_result = periodic_run(cfg, 3)
    best_R = reference.scores_RC.max(axis=1)
    threshold = float(np.sort(best_R)[1])  # the middle run's best: at least one run freezes, the lowest does not
    expect_R = best_R >= threshold
    assert expect_R.any() and not expect_R.all()
    built, periodic, result = periodic_run(cfg, 3, stop_at=threshold)
    np.testing.assert_array_equal(periodic.frozen_R, expect_R)
    for k in range(3):
        if not expect_R[k]:  # untouched: the same run, bit for bit
            np.testing.assert_array_equal(result.returns_RE[k], ref_result.returns_RE[k])
            np.testing.assert_array_equal(built.agent.state_dict()["q_RSA"][k], reference.agent.state_dict()["q_RSA"][k])
            continue
        check = int(np.flatnonzero(reference.scores_RC[k] >= threshold)[0])
        assert periodic.frozen_check_R[k] == check
        upto = 30 * (check + 1)  # identical up to the check; it plays all its episodes
        np.testing.assert_array_equal(result.returns_RE[k, :upto], ref_result.returns_RE[k, :upto])
        assert np.isfinite(result.returns_RE[k]).all()
        # the final weights are the snapshot that scored: its check, on its seeds, scores the same again
        res = evaluate(built.agent, make_env(cfg.env, 3), episodes=4, env_seeds=check_seeds(built.seeds, check),
                       seeds=built.seeds)
        assert res.returns_RE[k].mean() == pytest.approx(reference.scores_RC[k, check])
        assert (periodic.scores_RC[k, check:] == reference.scores_RC[k, check]).sum() >= 1


def test_stop_learning_at_reaches_mlflow_and_needs_periodic_checks(tmp_path):
    from rl_lab.config import ConfigError

    with pytest.raises(ConfigError, match=r"runner\.stop_learning_at: 100.0 needs periodic checks: set runner\.eval_every > 0"):
        make_cfg("runner.stop_learning_at=100", "runner.eval_every=0")
    uri = copied_store(tmp_path / "m.db")
    cfg = make_cfg("runner.runs=3", *OVR, "runner.stop_learning_at=0", f"tracking.uri={uri}",
                   f"tracking.artifact_location={tmp_path / 'art'}")
    rep = run_experiment(cfg, output_dir=tmp_path / "out", resolved={"runner": {"runs": 3}})
    assert rep.summary["runs_stopped_learning"] == 3  # every check scores >= 0: all stop at the first one
    client = MlflowClient(uri)
    for run_id in rep.child_run_ids:
        assert client.get_run(run_id).data.metrics["stopped_learning_episode"] == 30
    assert client.get_run(rep.parent_run_id).data.metrics["runs_stopped_learning"] == 3


class _Left(Agent):
    """Always action 0: every action 1 in an evaluation is the runner's exploration."""

    def greedy(self, obs_RO):
        return np.zeros(self.num_runs, dtype=np.int64)


class _Recorder:
    """The vector env, recording the actions each step is given."""

    def __init__(self, env):
        self.env, self.actions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, action_R):
        self.actions.append(np.array(action_R))
        return self.env.step(action_R)


def _evaluate_left(runs, epsilon, rng_seeds, episodes=30):
    import gymnasium

    cfg = make_cfg(f"runner.runs={runs}")
    env = _Recorder(make_env(cfg.env, runs))
    agent = _Left(config=None, observation_space=env.single_observation_space, action_space=env.single_action_space,
                  num_runs=runs, rngs=[np.random.default_rng(0)] * runs)
    assert isinstance(env.single_action_space, gymnasium.spaces.Discrete)
    rngs = [np.random.default_rng(s) for s in rng_seeds]
    result = evaluate(agent, env, episodes=episodes, env_seeds=[7 + k for k in range(runs)],
                      epsilon=epsilon, explore_rngs=rngs if epsilon > 0 else None)
    return result, np.array(env.actions)


def test_eval_epsilon_plays_a_random_action_with_that_probability():
    """runner.eval_epsilon: with probability epsilon the evaluation's action is uniform over
    the actions (so action 1 of an always-0 agent comes with probability epsilon / 2), drawn
    from the runner's streams: same streams, same episodes; another stream, others."""
    greedy, greedy_actions = _evaluate_left(2, 0.0, [])
    assert (greedy_actions == 0).all()
    assert greedy.returns_RE.mean() < 12  # always left: the pole falls within about 10 steps
    result, actions_TR = _evaluate_left(2, 0.6, [1, 2])
    share = (actions_TR == 1).mean()
    n = actions_TR.size
    assert abs(share - 0.3) < 4 * np.sqrt(0.3 * 0.7 / n), (share, n)
    assert result.returns_RE.mean() > greedy.returns_RE.mean() + 3  # noise keeps the pole up longer
    np.testing.assert_array_equal(result.epsilon_RE, 0.6)
    again, _ = _evaluate_left(2, 0.6, [1, 2])
    np.testing.assert_array_equal(again.returns_RE, result.returns_RE)
    other, _ = _evaluate_left(2, 0.6, [3, 2])
    assert not np.array_equal(other.returns_RE[0], result.returns_RE[0])
    np.testing.assert_array_equal(other.returns_RE[1], result.returns_RE[1])  # run 1 drew from its own stream
    alone, _ = _evaluate_left(1, 0.6, [1])
    np.testing.assert_array_equal(alone.returns_RE[0], result.returns_RE[0])
    with pytest.raises(ValueError, match="one explore_rngs generator per run"):
        _evaluate_left(2, 0.6, [1])


def test_eval_epsilon_changes_the_checks_not_the_training(tmp_path):
    """Checks at the training epsilon score differently and leave training untouched (the
    agent's own streams are never drawn); eval_epsilon is range-checked and needs checks."""
    from rl_lab.config import ConfigError

    def run(eps):
        cfg = make_cfg("runner.runs=2", *OVR, "tracking.enabled=false", "runner.save_agents=false",
                       "runner.value_slice=false", f"runner.eval_epsilon={eps}")
        built, periodic, result = periodic_run(cfg, 2, epsilon=eps)
        return periodic, result

    greedy, greedy_result = run(0.0)
    noisy, noisy_result = run(0.5)
    np.testing.assert_array_equal(noisy_result.returns_RE, greedy_result.returns_RE)
    assert not np.array_equal(noisy.scores_RC, greedy.scores_RC)
    with pytest.raises(ConfigError, match=r"runner\.eval_epsilon: 0.1 is the epsilon of the periodic checks: set runner\.eval_every > 0"):
        make_cfg("runner.eval_epsilon=0.1", "runner.eval_every=0")
    with pytest.raises(ConfigError, match=r"runner\.eval_epsilon.*1\.5.*0\.0 <= value <= 1\.0"):
        make_cfg("runner.eval_epsilon=1.5", "runner.eval_every=10")


def test_a_check_is_scored_before_its_run_reaches_the_next_one():
    """Runs go at different speeds in episodes; a check does not wait for the slowest run,
    so a run that reaches stop_learning_at stops within one check interval of its own
    episodes (it used to learn on until the slowest run got there)."""
    cfg = make_cfg("runner.runs=3", *OVR, "tracking.enabled=false")
    built = build(cfg)
    logged = []
    periodic = EvalCallback(agent=built.agent, play=evaluate, make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0)] * 3),
                            make_env=lambda: make_env(cfg.env, 3), seeds=built.seeds, every=3, episodes=2,
                            total_episodes=30, stop_at=-1.0, on_check=lambda c, n, r: logged.append((c, n, r)))
    none = np.zeros(3, dtype=bool)
    periodic.episodes_finished(np.array([0]), np.array([3]), none)  # run 0 at its first check: waits
    assert np.isnan(periodic.scores_RC).all() and not periodic.frozen_R.any()
    periodic.episodes_finished(np.array([0, 2]), np.array([6, 3]), none)  # run 0 at its second, check 0 pending
    assert np.isfinite(periodic.scores_RC[0, :2]).all() and np.isfinite(periodic.scores_RC[2, 0])
    assert periodic.frozen_R.tolist() == [True, False, True]
    assert periodic.frozen_check_R[0] == 0 and periodic.frozen_episode_R[0] == 6
    assert not logged  # MLflow gets a check once every run has its score
    periodic.episodes_finished(np.array([1]), np.array([3]), none)  # the last run reaches check 0
    assert [(c, n) for c, n, _ in logged] == [(0, 3)] and np.isfinite(logged[0][2]).all()
    # a snapshot's score does not depend on the batch it was evaluated in
    alone = evaluate(make_agent(cfg, built.env, [np.random.default_rng(0)] * 3), make_env(cfg.env, 3), episodes=2,
                     env_seeds=check_seeds(built.seeds, 0), seeds=built.seeds)
    np.testing.assert_allclose(periodic.scores_RC[:, 0], alone.returns_RE.mean(axis=1))


def test_a_checkpoint_with_snapshots_waiting_resumes_exactly(tmp_path, one_torch_thread):
    """Snapshots taken before a checkpoint and scored after it, beside new ones: DQN's per-run
    counters are 0-d rows, and they must come back 0-d from the file to stack with new rows."""
    from rl_lab import checkpoint as ckpt
    from rl_lab.callbacks.base import Callback
    from rl_lab.experiment import periodic_callback

    cfg = make_cfg("experiment=cartpole_dqn_article", "runner.runs=3", "runner.episodes=16", "runner.eval_every=4",
                   "runner.eval_every_episodes=3", "runner.eval_episodes=2", "env.max_episode_steps=40",
                   "agent.buffer_size=300", "agent.workers=1", "runner.progress=none", "tracking.enabled=false")

    class EveryEpisodeEnd(Callback):
        def __init__(self):
            self.saved = []

        def on_episodes(self, runner, runs_K, episodes_K):
            if periodic.pending:  # through the file format, as a resume reads it
                self.saved.append(ckpt.from_safe(ckpt.to_safe(runner.checkpoint_state())))

    def fresh(*extra):
        nonlocal periodic
        built = build(cfg)
        periodic = periodic_callback(cfg, built, None)
        return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=16, seeds=built.seeds,
                      env_seeds=built.env_seeds, callbacks=[periodic, *extra])

    periodic = None
    reference = fresh().run()
    recorder = EveryEpisodeEnd()
    fresh(recorder).run()
    assert recorder.saved, "no episode end with snapshots waiting"
    for state in recorder.saved[:3]:
        resumed = fresh()
        resumed.restore(state)
        np.testing.assert_array_equal(resumed.run().returns_RE, reference.returns_RE)
