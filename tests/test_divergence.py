"""A run whose numbers stop being finite is stopped, named and marked FAILED; nothing logged is lost."""

from __future__ import annotations

import re

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from rl_lab import registry
from rl_lab.agents.base import Agent, DivergenceError, UniformStreams
from rl_lab.config import AgentConfig
from rl_lab.experiment import run_experiment
from tests.conftest import copied_store, make_cfg, rl_lab_cli

R, E = 3, 12


class NaNAtEpisode5(Agent):
    """Random actions; run 1's 'weights' become NaN once it has finished 5 episodes."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.u = UniformStreams(self.rngs, per_step=1)
        self.w_R = np.zeros(self.num_runs)
        self.done_R = np.zeros(self.num_runs, dtype=int)

    def act(self, obs_RO, epsilon_R):
        return (self.u.next()[:, 0] * 2).astype(np.int64)

    def end_episodes(self, done_R):
        self.done_R += done_R
        if self.done_R[1] >= 5:
            self.w_R[1] = np.nan

    def learn(self, batch):
        bad = np.flatnonzero(~np.isfinite(self.w_R) & batch.mask_R)
        if bad.size:
            raise DivergenceError(bad, "test weights")


@pytest.fixture
def nan_agent(monkeypatch):
    monkeypatch.setattr(registry.agents, "_entries", dict(registry.agents._entries))
    registry.agents.register("nan_at_5", NaNAtEpisode5)


def experiment(tmp_path, uri, *overrides):
    cfg = make_cfg(f"runner.runs={R}", f"runner.episodes={E}", f"tracking.uri={uri}", "runner.log_every=1",
                   "runner.eval_episodes=2", f"tracking.artifact_location={tmp_path / 'art'}", *overrides)
    cfg.agent = AgentConfig(name="nan_at_5")
    return run_experiment(cfg, output_dir=tmp_path / "out", resolved={"agent": {"name": "nan_at_5"}})


def test_stop_run_masks_the_diverged_run_and_keeps_its_history(tmp_path, sqlite_uri, nan_agent):
    report = experiment(tmp_path, sqlite_uri, "runner.on_divergence=stop_run")
    assert report.result.failed == {1: "test weights is not finite in run 1 (episode 5)"}
    assert np.isnan(report.result.returns_RE[1, 5:]).all() and not np.isnan(report.result.returns_RE[[0, 2]]).any()
    # averages over the two completed runs only
    np.testing.assert_allclose(report.curve["return_mean"], report.result.returns_RE[[0, 2]].mean(axis=0))
    client = MlflowClient(sqlite_uri)
    parent = client.get_run(report.parent_run_id)
    assert parent.info.status == "FINISHED" and parent.data.metrics["runs_failed"] == 1
    assert parent.data.tags["rl_lab.failed_runs"] == "1"
    statuses = {client.get_run(r).data.params["run_index"]: client.get_run(r).info.status for r in report.child_run_ids}
    assert statuses == {"0": "FINISHED", "1": "FAILED", "2": "FINISHED"}
    failed = client.get_run(report.child_run_ids[1])
    assert "run 1 (episode 5)" in failed.data.tags["rl_lab.error"] and "test weights" in failed.data.tags["rl_lab.error"]
    steps = sorted(m.step for m in client.get_metric_history(failed.info.run_id, "episode_return"))
    assert steps == [0, 1, 2, 3, 4]  # its history up to the divergence, nothing invented after


def test_stop_experiment_fails_everything_with_a_named_error(tmp_path, sqlite_uri, nan_agent):
    with pytest.raises(DivergenceError, match=r"test weights is not finite in run 1 \(episode 5\)"):
        experiment(tmp_path, sqlite_uri, "runner.on_divergence=stop_experiment")
    client = MlflowClient(sqlite_uri)
    runs = client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id])
    assert {r.info.status for r in runs} == {"FAILED"}
    assert all(len(client.get_metric_history(r.info.run_id, "episode_return")) >= 5
               for r in runs if "mlflow.parentRunId" in r.data.tags)


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_overflowing_learning_rate_is_caught_through_the_cli(tmp_path):
    uri = copied_store(tmp_path / "m.db")
    proc = rl_lab_cli("agent=linear_q", "agent.alpha=1.0", "runner.runs=2", "runner.episodes=60",
                      "runner.on_divergence=stop_experiment", f"tracking.uri={uri}", "runner.progress=none",
                      cwd=tmp_path, timeout=300)
    assert proc.returncode == 1
    assert re.search(r"rl-lab: diverged: linear_q weights is not finite in run \d \(episode \d+\)", proc.stderr)
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id])
    assert len(runs) == 3 and {r.info.status for r in runs} == {"FAILED"}
