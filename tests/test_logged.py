"""rl_lab.logged, the reference of what an experiment logs, against a real MLflow store: every metric
and tag an experiment wrote is listed there, and every name listed there is written by rl_lab/."""

from __future__ import annotations

import re
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from rl_lab import logged
from rl_lab.experiment import run_experiment
from tests.conftest import REPO, compose_cfg, make_cfg


def test_every_metric_and_tag_an_experiment_logs_is_in_the_reference(tmp_path, sqlite_uri):
    # evaluation, periodic checks, a threshold it reaches and a frozen run: the optional metrics too
    overrides = ("runner.runs=2", "runner.episodes=40", "runner.final_episodes=5", "runner.eval_episodes=3",
                 "runner.eval_every=10", "runner.eval_every_episodes=3", "runner.threshold=15", "runner.stop_learning_at=15",
                 f"tracking.uri={sqlite_uri}", f"tracking.artifact_location={tmp_path / 'art'}")
    cfg = make_cfg(*overrides)
    report = run_experiment(cfg, output_dir=tmp_path / "out", overrides=list(overrides),
                            resolved=OmegaConf.to_container(compose_cfg(*overrides), resolve=True))
    client = MlflowClient(sqlite_uri)
    parent = client.get_run(report.parent_run_id)
    children = client.search_runs([parent.info.experiment_id],
                                  f"tags.`mlflow.parentRunId` = '{report.parent_run_id}'")
    assert len(children) == 2
    for metric in ("eval_return_mean", "periodic_eval_mean", "best_periodic_eval_mean", "steps_to_threshold"):
        assert metric in parent.data.metrics, metric  # the experiment exercised what it is meant to
    assert any("stopped_learning_episode" in c.data.metrics for c in children)
    unlisted = [name for name in parent.data.metrics if not logged.describes(logged.PARENT_METRICS, name)]
    unlisted += [name for c in children for name in c.data.metrics if not logged.describes(logged.CHILD_METRICS, name)]
    unlisted += [name for r in (parent, *children) for name in r.data.tags
                 if name.startswith("rl_lab.") and not logged.describes(logged.TAGS, name)]
    assert not unlisted, f"logged but not in rl_lab/logged.py: {sorted(set(unlisted))}"
    # `objective=` is refused at start unless SUMMARY_METRICS names it: every summary number must be there
    assert [name for name in report.summary if not logged.describes(logged.SUMMARY_METRICS, name)] == []
    assert not logged.describes(logged.SUMMARY_METRICS, "return_mean")  # a curve, not a summary number


def test_every_name_in_the_reference_is_written_by_rl_lab():
    """A listed metric or tag that no code writes any more fails here (a family by its fixed part)."""
    source = "\n".join(path.read_text() for path in (REPO / "rl_lab").rglob("*.py") if path.name != "logged.py")
    for table in (logged.PARENT_METRICS, logged.CHILD_METRICS, logged.TAGS):
        for name in table:
            stem = max(re.split(r"\*", name), key=len).strip("_")
            assert stem in source, f"{name}: no code in rl_lab/ writes {stem!r}"
    assert logged.describes(logged.PARENT_METRICS, "return_ci_low_by_step")
    assert not logged.describes(logged.CHILD_METRICS, "return_mean")
