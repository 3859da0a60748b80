"""Budgets in env steps (``runner.steps``): exact per-run step counts, ragged episodes, the
env-step grid of the curves, MLflow and ``rl-lab-compare x=steps``."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from rl_lab import aggregate
from rl_lab.compare import compare, parse_args
from rl_lab.config import ConfigError
from rl_lab.experiment import build, run_experiment
from rl_lab.runner import Runner, RunResult
from tests.conftest import copied_store, make_cfg

STEPS = ["runner.steps=1500", "runner.episodes=null", "schedule.horizon=1000"]


def steps_run(*overrides, runs=3, steps=1500):
    cfg = make_cfg(f"runner.runs={runs}", f"runner.steps={steps}", "runner.episodes=null", "schedule.horizon=1000",
                   *overrides)
    built = build(cfg)
    return built, Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                         seeds=built.seeds, env_seeds=built.env_seeds).run()


def test_each_run_takes_exactly_its_steps_and_logs_only_finished_episodes():
    _, res = steps_run(runs=4)
    assert (res.episodes_R > 10).all() and len(set(res.episodes_R.tolist())) > 1  # ragged
    for k, n in enumerate(res.episodes_R):
        lengths = res.lengths_RE[k, :n]
        np.testing.assert_array_equal(res.env_steps_RE[k, :n], np.cumsum(lengths))
        np.testing.assert_array_equal(res.returns_RE[k, :n], lengths)  # CartPole pays 1 per transition
        assert res.env_steps_RE[k, n - 1] <= 1500 < res.env_steps_RE[k, n - 1] + 500  # the cut episode is not logged
        assert np.isnan(res.returns_RE[k, n:]).all()
    assert res.env_steps == 4 * 1500  # the transitions of the cut episodes count


def test_a_run_alone_equals_the_same_run_in_a_batch_under_a_step_budget():
    batch, res3 = steps_run("runner.seed=0", runs=3)
    alone, res1 = steps_run("runner.seed=2", runs=1)
    n = res1.episodes_R[0]
    assert res3.episodes_R[2] == n
    np.testing.assert_array_equal(res3.returns_RE[2, :n], res1.returns_RE[0, :n])
    np.testing.assert_array_equal(batch.agent.q_RSA[2], alone.agent.q_RSA[0])


def test_exactly_one_budget_and_the_one_typed_replaces_the_composed_one():
    # typed alone, a budget replaces the default's (runner.episodes: 1000) or a preset's
    assert (make_cfg("runner.steps=100").runner.episodes, make_cfg("runner.steps=100").runner.steps) == (None, 100)
    ppo = make_cfg("experiment=pendulum_ppo", "runner.episodes=50").runner
    assert (ppo.episodes, ppo.steps) == (50, None)
    # the preset decays over its step budget, which an episode budget leaves null: said, with the fix
    with pytest.raises(ConfigError, match=r"^agent\.lr\.horizon is null: a linear schedule needs its length.*"
                                          r"set agent\.lr\.horizon=N, or agent\.lr=<number>"):
        make_cfg("experiment=cartpole_ppo", "runner.episodes=50")
    typed = make_cfg("experiment=cartpole_ppo", "runner.episodes=50", "agent.lr=1e-3", "agent.clip_range.horizon=5000")
    assert (typed.runner.episodes, typed.runner.steps, typed.agent.clip_range["horizon"]) == (50, None, 5000)
    assert make_cfg("experiment=cartpole_ppo").runner.steps == 100_000  # the preset's, untyped
    with pytest.raises(ConfigError, match=r"runner\.steps: 100 and runner\.episodes=5: give exactly one budget"):
        make_cfg("runner.steps=100", "runner.episodes=5")
    with pytest.raises(ConfigError, match=r"runner\.steps: None and runner\.episodes=None: give exactly one budget"):
        make_cfg("runner.episodes=null")


def hand_result() -> RunResult:
    """Run 0: episodes of 3, 2, 4 steps (returns 1, 2, 3); run 1: 5, 5 steps (returns 10, 20)."""
    returns = np.array([[1.0, 2.0, 3.0], [10.0, 20.0, np.nan]])
    lengths = np.array([[3, 2, 4], [5, 5, 0]])
    ends = np.array([[3, 5, 9], [5, 10, 0]])
    return RunResult(seeds=np.arange(2), returns_RE=returns, lengths_RE=lengths, epsilon_RE=np.zeros((2, 3)),
                     env_steps=19, vector_steps=10, wall_time_s=1.0, env_steps_RE=ends,
                     episodes_R=np.array([3, 2]))


def test_values_on_the_env_step_grid_against_hand_computed_ones():
    res = hand_result()
    grid = aggregate.step_grid(res, 4)  # from the latest first end (5) to the earliest last one (9)
    np.testing.assert_array_equal(grid, [5, 6, 8, 9])
    np.testing.assert_array_equal(aggregate.values_at_steps(res, grid), [[2, 2, 2, 3], [10, 10, 10, 10]])
    np.testing.assert_array_equal(aggregate.values_at_steps(res, grid, window=2), [[1.5, 1.5, 1.5, 2.5], [10] * 4])
    np.testing.assert_array_equal(res.last_means(2), [2.5, 15.0])
    s = aggregate.summarize(res, final_episodes=2, confidence=0.95, n_resamples=200, threshold=6.0, grid_G=grid)
    assert s["final_return_mean"] == pytest.approx((2.5 + 15.0) / 2)
    assert s["return_auc"] == pytest.approx(36.0 / 5)  # the mean over the 5 finished episodes
    assert s["steps_to_threshold"] == 9  # (2.5 + 10) / 2 >= 6 first at step 9; (1.5 + 10) / 2 < 6 before
    assert s["episodes_to_threshold"] == 1  # on the episodes both runs finished: means 5.5, 11 -> trailing 2: 8.25
    frame = aggregate.curves_frame(res)
    assert len(frame) == 5 and frame["env_steps"].tolist() == [3, 5, 9, 5, 10]
    back = aggregate.result_from_curves(frame)
    np.testing.assert_array_equal(back.episodes_R, [3, 2])
    np.testing.assert_array_equal(aggregate.values_at_steps(back, grid), aggregate.values_at_steps(res, grid))


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_a_step_budget_experiment_in_mlflow_and_compared_by_steps(tmp_path):
    uri = copied_store(tmp_path / "m.db")
    reports = []
    for seed in (0, 10):
        cfg = make_cfg("runner.runs=2", *STEPS, f"runner.seed={seed}", "runner.eval_episodes=0",
                       "runner.progress=none", "runner.curve_points=50", f"tracking.uri={uri}",
                       f"tracking.artifact_location={tmp_path / 'art'}")
        reports.append(run_experiment(cfg, output_dir=tmp_path / f"out{seed}",
                                      resolved={"runner": {"seed": seed}}, overrides=[f"runner.seed={seed}"]))
    client = MlflowClient(uri)
    rep = reports[0]
    curves = pd.read_csv(rep.output_dir / "curves.csv")
    for k, child in enumerate(rep.child_run_ids):
        steps = sorted(client.get_metric_history(child, "episode_env_steps"), key=lambda m: m.step)
        np.testing.assert_array_equal([m.value for m in steps], curves[curves.run == k]["env_steps"])
    by_step = sorted(client.get_metric_history(rep.parent_run_id, "return_mean_by_step"), key=lambda m: m.step)
    grid = aggregate.step_grid(rep.result, 50)
    assert [m.step for m in by_step] == grid.tolist() and grid[-1] <= 1500
    np.testing.assert_allclose([m.value for m in by_step], aggregate.values_at_steps(rep.result, grid).mean(axis=0))
    out = compare(parse_args([f"runs={rep.parent_run_id},{reports[1].parent_run_id}", f"tracking_uri={uri}",
                              "x=steps", f"out={tmp_path / 'cmp'}", "log=false"]))
    assert [df.index.tolist() for _, df in out["curves"]][0] == grid.tolist()
    pooled = compare(parse_args([f"runs={rep.parent_run_id},{reports[1].parent_run_id}", f"tracking_uri={uri}",
                                 "x=steps", "group_by=runner.seed", f"out={tmp_path / 'cmp2'}", "log=false"]))
    assert pooled["table"]["runs"].tolist() == [4]  # both experiments' runs pooled on one env-step grid
