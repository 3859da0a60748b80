"""MLflow: a real sqlite store in tmp_path, read back with MlflowClient."""

from __future__ import annotations

import time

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
    before_ms = time.time() * 1000
    cfg, report = experiment(tmp_path, sqlite_uri, "runner.log_every=5")
    client = MlflowClient(sqlite_uri)
    exp = client.get_experiment_by_name("rl-lab")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == R + 1
    parent = client.get_run(report.parent_run_id)
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == report.parent_run_id]
    assert len(children) == R
    assert parent.info.status == "FINISHED" and all(c.info.status == "FINISHED" for c in children)
    # started when the experiment did, in the training process, not when the writer got to create them (later: it
    # imports mlflow first), so the UI's duration is never negative
    assert {r.info.start_time for r in runs} == {parent.info.start_time} and parent.info.start_time >= before_ms
    assert all(r.info.end_time >= r.info.start_time for r in runs)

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


class Arrays:
    """What the tracker reads from the runner: per-run episode arrays and counts."""

    def __init__(self, runs: int, episodes: int):
        self.returns_RE = np.arange(runs * episodes, dtype=float).reshape(runs, episodes)
        self.lengths_RE = self.returns_RE.astype(np.int64) + 1
        self.epsilon_RE = 1.0 / (1.0 + self.returns_RE)
        self.env_steps_RE = np.cumsum(self.lengths_RE, axis=1)
        self.episodes_R = np.zeros(runs, dtype=np.int64)


def test_resume_logs_the_unflushed_checkpoint_episodes_and_skips_the_flushed_replay(tmp_path, sqlite_uri):
    """The crash case of CI stop 9: the checkpoint held episodes that were still
    pending (lost with the process), while episodes after it had been flushed."""
    from rl_lab.config import TrackingConfig
    from rl_lab.tracking import MAX_METRICS_PER_BATCH, MlflowTracker

    config = TrackingConfig(uri=sqlite_uri, artifact_location=str(tmp_path / "art"), flush_interval_s=0)  # by episodes only
    first = MlflowTracker(config, log_every=10**6)  # flush only when told to
    arrays = Arrays(2, 5 + MAX_METRICS_PER_BATCH // 2)
    first.start(params={}, tags={}, run_name="t", seeds=[0, 1], result_arrays=arrays)
    first.log_episodes(np.array([0, 0, 1]), np.array([0, 1, 0]))
    first.flush()  # in MLflow: run 0 episodes 0-1, run 1 episode 0
    first.log_episodes(np.array([0, 1]), np.array([2, 1]))  # pending, then the checkpoint, then the crash
    # a metric chunk split mid-episode: run 1 has episode_return up to 4 but length/epsilon up to 3
    from mlflow.entities import Metric
    run_ids = first.run_ids
    client = MlflowClient(sqlite_uri)  # the store exists: the writer created first.run_ids
    client.log_batch(run_ids[1], metrics=[
        Metric(n, 0.0, 0, e) for e in (1, 2, 3) for n in ("episode_return", "episode_length", "epsilon")
    ] + [Metric("episode_return", float(arrays.returns_RE[1, 4]), 0, 4)])
    first.log_check(2, np.array([[1.0], [2.0]]))
    assert first.outbox.drain(30)  # sent by the sender thread before the "crash"
    first.close()

    restored = Arrays(2, arrays.returns_RE.shape[1])
    restored.episodes_R = np.array([3, 2])  # the checkpoint: run 0 had finished 3 episodes, run 1 two
    second = MlflowTracker(config, log_every=10**6)
    second.resume(parent_run_id=first.parent_run_id, run_ids=first.run_ids, result_arrays=restored)
    # the replay reports what comes after the checkpoint, episodes 2-4 of run 1 included
    second.log_episodes(np.array([0, 0, 1, 1, 1]), np.array([3, 4, 2, 3, 4]))
    later = np.arange(5, 5 + MAX_METRICS_PER_BATCH // 2)  # 3 metrics each: more than one log_batch chunk
    second.log_episodes(np.repeat([0, 1], later.size), np.tile(later, 2))
    second.log_check(2, np.array([[1.0], [2.0]]))  # replayed check: not logged again
    second.log_check(4, np.array([[3.0], [4.0]]))
    second.flush()
    assert second.outbox.drain(30)
    for k, run_id in enumerate(first.run_ids):
        for name in ("episode_return", "episode_length", "epsilon"):
            steps = sorted(m.step for m in client.get_metric_history(run_id, name))
            assert steps == list(range(5 + later.size)), (k, name)  # every episode once
        checks = client.get_metric_history(run_id, "periodic_eval_return")
        assert sorted((m.step, m.value) for m in checks) == [(2, 1.0 + k), (4, 3.0 + k)]
    parent_checks = client.get_metric_history(first.parent_run_id, "periodic_eval_mean")
    assert sorted(m.step for m in parent_checks) == [2, 4]


def test_points_go_out_every_flush_interval_as_well_as_every_log_every_episodes(tmp_path, sqlite_uri):
    """tracking.flush_interval_s: episodes that finished are queued once that long has passed
    since the last flush, even far below runner.log_every."""
    import time

    from rl_lab.config import TrackingConfig
    from rl_lab.tracking import MlflowTracker

    tracker = MlflowTracker(TrackingConfig(uri=sqlite_uri, artifact_location=str(tmp_path / "art"), flush_interval_s=0.3),
                            log_every=10**6)
    arrays = Arrays(2, 4)
    tracker.start(params={}, tags={}, run_name="t", seeds=[0, 1], result_arrays=arrays)
    tracker.log_episodes(np.array([0]), np.array([0]))
    assert tracker.outbox.pending_points() == 0 and len(tracker._pending) == 1  # held: too soon and too few
    time.sleep(0.35)
    tracker.log_episodes(np.array([1]), np.array([0]))
    assert tracker._pending == []  # both queued (4 metrics each)
    assert tracker.outbox.drain(60)
    client = MlflowClient(sqlite_uri)
    assert [len(client.get_metric_history(r, "episode_return")) for r in tracker.run_ids] == [1, 1]
    tracker.close()
