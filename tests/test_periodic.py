"""Greedy evaluation during training and best-agent selection."""

from __future__ import annotations

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from rl_lab.experiment import build, make_agent, make_env, run_experiment
from rl_lab.periodic import check_seeds
from rl_lab.runner import evaluate
from rl_lab.saving import load_agents
from tests.conftest import make_cfg

OVR = ["runner.episodes=120", "schedule.horizon=3000", "runner.eval_every=30", "runner.eval_every_episodes=4",
       "runner.eval_episodes=5", "runner.progress=none"]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("periodic")
    uri = f"sqlite:///{tmp / 'm.db'}"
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


def test_periodic_scores_are_batch_invariant(tmp_path):
    def scores(runs, seed):
        cfg = make_cfg(f"runner.runs={runs}", f"runner.seed={seed}", *OVR, "tracking.enabled=false",
                       "runner.save_agents=false", "runner.value_slice=false")
        return run_experiment(cfg, output_dir=tmp_path / f"{runs}-{seed}", resolved={}).summary

    # the best periodic score of run 2 alone equals run 2 in a batch of 3
    alone = scores(1, 2)["best_periodic_eval_mean"]
    cfg = make_cfg("runner.runs=3", *OVR, "tracking.enabled=false", "runner.save_agents=false")
    built = build(cfg)
    from rl_lab.periodic import PeriodicEval
    from rl_lab.runner import Runner

    periodic = PeriodicEval(agent=built.agent, make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0)] * 3),
                            make_env=lambda: make_env(cfg.env, 3), seeds=built.seeds, every=30, episodes=4,
                            total_episodes=120)
    Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=120, seeds=built.seeds,
           env_seeds=built.env_seeds, periodic=periodic).run()
    assert periodic.best_score_R[2] == pytest.approx(alone)
    assert np.isfinite(periodic.scores_RC).all()


@pytest.mark.parametrize("stop_at", [None, 0.0])
def test_periodic_state_survives_a_checkpoint(stop_at):
    """Scores, best snapshots, and (stop_at: every run stops at its first check) which
    runs stopped learning: a resumed run continues exactly."""
    from rl_lab import checkpoint as ckpt
    from rl_lab.periodic import PeriodicEval
    from rl_lab.runner import Runner

    cfg = make_cfg("runner.runs=2", *OVR, "tracking.enabled=false")

    def fresh(**kw):
        built = build(cfg)
        periodic = PeriodicEval(agent=built.agent, make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0)] * 2),
                                make_env=lambda: make_env(cfg.env, 2), seeds=built.seeds, every=30, episodes=4,
                                total_episodes=120, stop_at=stop_at)
        runner = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=120, seeds=built.seeds,
                        env_seeds=built.env_seeds, periodic=periodic, **kw)
        return runner, periodic

    reference_runner, reference = fresh()
    reference_result = reference_runner.run()
    saved = []
    first, _ = fresh(checkpoint=lambda: saved.append(ckpt.from_safe(ckpt.to_safe(first.checkpoint_state()))),
                     checkpoint_every=45)
    first.run()
    resumed, periodic = fresh()
    resumed.restore(saved[0])
    if stop_at is not None:
        assert periodic.frozen_R.all()  # restored: both stopped at the first check, before the checkpoint
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference_result.returns_RE)
    np.testing.assert_array_equal(periodic.scores_RC, reference.scores_RC)
    np.testing.assert_array_equal(periodic.best_state()["q_RSA"], reference.best_state()["q_RSA"])


def periodic_run(cfg, runs, stop_at=None):
    from rl_lab.periodic import PeriodicEval
    from rl_lab.runner import Runner

    built = build(cfg)
    periodic = PeriodicEval(agent=built.agent, make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0)] * runs),
                            make_env=lambda: make_env(cfg.env, runs), seeds=built.seeds, every=30, episodes=4,
                            total_episodes=120, stop_at=stop_at)
    result = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=120, seeds=built.seeds,
                    env_seeds=built.env_seeds, periodic=periodic).run()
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

    with pytest.raises(ConfigError, match=r"runner\.stop_learning_at: 100.0 needs periodic greedy checks: set runner\.eval_every > 0"):
        make_cfg("runner.stop_learning_at=100", "runner.eval_every=0")
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    cfg = make_cfg("runner.runs=3", *OVR, "runner.stop_learning_at=0", f"tracking.uri={uri}",
                   f"tracking.artifact_location={tmp_path / 'art'}")
    rep = run_experiment(cfg, output_dir=tmp_path / "out", resolved={"runner": {"runs": 3}})
    assert rep.summary["runs_stopped_learning"] == 3  # every check scores >= 0: all stop at the first one
    client = MlflowClient(uri)
    for run_id in rep.child_run_ids:
        assert client.get_run(run_id).data.metrics["stopped_learning_episode"] == 30
    assert client.get_run(rep.parent_run_id).data.metrics["runs_stopped_learning"] == 3
