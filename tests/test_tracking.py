"""MLflow: a real sqlite store in tmp_path, read back with MlflowClient."""

from __future__ import annotations

import numpy as np
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from rl_lab import registry
from rl_lab.agents.base import Agent
from rl_lab.config import AgentConfig
from rl_lab.experiment import run_experiment
from tests.conftest import compose_cfg, make_cfg

R, E = 3, 12


def experiment(tmp_path, sqlite_uri, *overrides):
    overrides = (f"runner.runs={R}", f"runner.episodes={E}", f"tracking.uri={sqlite_uri}",
                 f"tracking.artifact_location={tmp_path / 'art'}", "runner.final_episodes=5", *overrides)
    dcfg = compose_cfg(*overrides)
    cfg = make_cfg(*overrides)
    return cfg, run_experiment(cfg, output_dir=tmp_path / "out", resolved=OmegaConf.to_container(dcfg, resolve=True),
                               overrides=list(overrides))


def test_parent_children_params_metrics_artifacts(tmp_path, sqlite_uri):
    cfg, report = experiment(tmp_path, sqlite_uri, "runner.log_every=5")
    client = MlflowClient(sqlite_uri)
    exp = client.get_experiment_by_name("rl-lab")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == R + 1
    parent = client.get_run(report.parent_run_id)
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == report.parent_run_id]
    assert len(children) == R
    assert parent.info.status == "FINISHED" and all(c.info.status == "FINISHED" for c in children)

    p = parent.data.params
    assert p["agent.alpha"] == "0.1" and p["schedule.end"] == "0.0" and p["runner.runs"] == str(R)
    assert p["env.name"] == "cartpole" and p["env.bins"] == "[3, 3, 8, 10]"
    tags = parent.data.tags
    assert tags["rl_lab.env"] == "cartpole" and tags["rl_lab.agent"] == "tabular_q"
    assert f"runner.runs={R}" in tags["rl_lab.overrides"]
    assert len(tags.get("mlflow.source.git.commit", "x" * 40)) == 40

    result = report.result
    for child in children:
        k = int(child.data.params["run_index"])
        assert child.data.params["seed"] == str(k)
        hist = client.get_metric_history(child.info.run_id, "episode_return")
        assert [m.step for m in sorted(hist, key=lambda m: m.step)] == list(range(E))
        np.testing.assert_array_equal([m.value for m in sorted(hist, key=lambda m: m.step)], result.returns_RE[k])
        assert len(client.get_metric_history(child.info.run_id, "episode_length")) == E
        eps = sorted(client.get_metric_history(child.info.run_id, "epsilon"), key=lambda m: m.step)
        np.testing.assert_allclose([m.value for m in eps], result.epsilon_RE[k])
        assert child.data.metrics["final_return_mean"] == pytest.approx(result.returns_RE[k, -5:].mean())

    mean_hist = sorted(client.get_metric_history(parent.info.run_id, "return_mean"), key=lambda m: m.step)
    np.testing.assert_allclose([m.value for m in mean_hist], result.returns_RE.mean(0))
    for name in ("return_std", "return_ci_low", "return_ci_high", "return_iqm"):
        assert len(client.get_metric_history(parent.info.run_id, name)) == E
    m = parent.data.metrics
    assert m["final_return_mean"] == pytest.approx(result.returns_RE[:, -5:].mean())
    assert m["final_return_ci_low"] <= m["final_return_mean"] <= m["final_return_ci_high"]
    assert m["wall_time_s"] > 0 and m["env_steps"] == result.env_steps and m["env_steps_per_s"] > 0

    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert {"curves.csv", "learning_curve.png", "config.yaml", "curve_aggregate.csv"} <= artifacts
    local = client.download_artifacts(parent.info.run_id, "config.yaml", str(tmp_path / "dl"))
    assert OmegaConf.load(local).agent.alpha == 0.1


class ExplodingAgent(Agent):
    """Random actions; raises after its runs have finished 7 episodes."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.episodes = np.zeros(self.num_runs, dtype=int)

    def act(self, obs_RO, epsilon_R):
        return np.array([rng.integers(2) for rng in self.rngs])

    def end_episodes(self, done_R):
        self.episodes += done_R
        if self.episodes.min() >= 7:
            raise FloatingPointError("loss is NaN (test)")


def test_failed_run_is_marked_failed_and_keeps_what_it_logged(tmp_path, sqlite_uri, monkeypatch):
    monkeypatch.setattr(registry.agents, "_entries", dict(registry.agents._entries))
    registry.agents.register("exploding", ExplodingAgent)
    overrides = (f"runner.runs={R}", f"runner.episodes={E}", f"tracking.uri={sqlite_uri}", "runner.log_every=2",
                 f"tracking.artifact_location={tmp_path / 'art'}")
    cfg = make_cfg(*overrides)
    cfg.agent = AgentConfig(name="exploding")
    with pytest.raises(FloatingPointError):
        run_experiment(cfg, output_dir=tmp_path / "out", resolved={"agent": {"name": "exploding"}})
    client = MlflowClient(sqlite_uri)
    runs = client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id])
    assert len(runs) == R + 1
    assert {r.info.status for r in runs} == {"FAILED"}
    parent = next(r for r in runs if "mlflow.parentRunId" not in r.data.tags)
    assert "loss is NaN" in parent.data.tags["rl_lab.error"]
    for child in (r for r in runs if "mlflow.parentRunId" in r.data.tags):
        steps = {m.step for m in client.get_metric_history(child.info.run_id, "episode_return")}
        assert set(range(6)) <= steps and max(steps) < E  # everything up to the failure, nothing invented


def test_tracking_disabled_writes_files_only(tmp_path):
    cfg = make_cfg("runner.runs=2", "runner.episodes=5", "tracking.enabled=false")
    report = run_experiment(cfg, output_dir=tmp_path / "out", resolved={})
    assert report.parent_run_id is None
    assert report.plot_path.is_file() and report.curves_path.is_file()
