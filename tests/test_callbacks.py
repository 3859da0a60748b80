"""The runner's callback protocol, and a user's callback added through config (the example of docs/guide/callbacks.md)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from rl_lab.callbacks import Callback
from rl_lab.callbacks.base import instantiate_callbacks
from rl_lab.config import ConfigError
from rl_lab.experiment import build, train
from tests.conftest import REPO, copied_store, make_cfg


class Recorder(Callback):
    """Records every hook call and what the runner showed at that moment."""

    def __init__(self, per_step: bool):
        self.calls, self.episodes, self.steps = [], [], 0
        if per_step:
            self.on_step = self._count_step  # an instance attribute does not make the class override on_step

    def _count_step(self, runner):
        self.steps += 1

    def on_start(self, runner):
        self.calls.append(("start", int(runner.vector_steps)))

    def on_episodes(self, runner, runs_K, episodes_K):
        # the hook sees the finished episodes recorded and counted
        assert np.isfinite(runner.returns_RE[runs_K, episodes_K]).all()
        np.testing.assert_array_equal(runner.episodes_R[runs_K], episodes_K + 1)
        self.episodes += list(zip(runs_K.tolist(), episodes_K.tolist()))

    def on_end(self, runner):
        self.calls.append(("end", int(runner.vector_steps)))


class StepCounter(Callback):
    def __init__(self):
        self.steps = 0

    def on_step(self, runner):
        self.steps += 1


def test_hooks_see_every_episode_once_in_order():
    cfg = make_cfg("runner.runs=3", "runner.episodes=7", "schedule.horizon=500")
    recorder, counter = Recorder(per_step=False), StepCounter()
    result = train(build(cfg), 7, callbacks=(recorder, counter))
    assert sorted(recorder.episodes) == [(k, e) for k in range(3) for e in range(7)]
    for k in range(3):  # each run's episodes arrive in order
        assert [e for r, e in recorder.episodes if r == k] == list(range(7))
    assert recorder.calls == [("start", 0), ("end", result.vector_steps)]
    assert counter.steps == result.vector_steps  # on_step: once per vector-env step


def test_on_step_is_called_only_where_a_class_overrides_it():
    cfg = make_cfg("runner.runs=2", "runner.episodes=3")
    recorder = Recorder(per_step=True)
    train(build(cfg), 3, callbacks=(recorder,))
    assert recorder.steps == 0


def test_a_callback_can_stop_one_runs_learning_and_the_others_are_unaffected():
    class Freeze(Callback):
        def on_start(self, runner):
            runner.learning_R[0] = False

    cfg = make_cfg("runner.runs=2", "runner.episodes=30", "schedule.horizon=1000")
    frozen, free = build(cfg), build(cfg)
    res_frozen = train(frozen, 30, callbacks=(Freeze(),))
    res_free = train(free, 30)
    assert (frozen.agent.q_RSA[0] == 0.0).all() and (free.agent.q_RSA[0] != 0.0).any()
    np.testing.assert_array_equal(frozen.agent.q_RSA[1], free.agent.q_RSA[1])
    np.testing.assert_array_equal(res_frozen.returns_RE[1], res_free.returns_RE[1])


def test_bad_callback_entries_name_the_key():
    with pytest.raises(ConfigError, match=r"runner\.callbacks\[0\]: 3 must be a mapping with a `_target_`"):
        make_cfg("runner.callbacks=[3]")
    with pytest.raises(ConfigError, match=r"runner\.callbacks\[1\]: cannot instantiate 'no_such_module\.Cb'.*No module"):
        instantiate_callbacks([{"_target_": "rl_lab.callbacks.Callback"}, {"_target_": "no_such_module.Cb"}])
    with pytest.raises(ConfigError, match=r"runner\.callbacks\[0\]: 'collections\.OrderedDict' made a OrderedDict, not"):
        instantiate_callbacks([{"_target_": "collections.OrderedDict"}])


GUIDE = REPO / "docs" / "guide" / "callbacks.md"


def guide_callback() -> str:
    """The example callback as the callbacks guide shows it."""
    blocks = re.findall(r"```python\n(.*?)```", GUIDE.read_text(), flags=re.S)
    code = [b for b in blocks if "class LogMeanLength(Callback)" in b]
    assert len(code) == 1, f"{GUIDE.relative_to(REPO)} shows one LogMeanLength example"
    return textwrap.dedent(code[0])


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_the_guides_callback_logs_to_the_mlflow_parent(tmp_path):
    (tmp_path / "my_callbacks.py").write_text(guide_callback())
    uri = copied_store(tmp_path / "mlflow.db")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    out = tmp_path / "run"
    proc = subprocess.run(
        [str(Path(sys.executable).with_name("rl-lab")), "runner.runs=3", "runner.episodes=20", "runner.eval_episodes=0",
         "runner.progress=none", f"tracking.uri={uri}", f"hydra.run.dir={out}",
         "runner.callbacks=[{_target_: my_callbacks.LogMeanLength, every: 5}]"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    parent = (out / "mlflow_run_id").read_text().strip()
    history = MlflowClient(uri).get_metric_history(parent, "mean_length")
    curves = pd.read_csv(out / "curves.csv")
    expected = {done: curves[curves.episode < done]["length"].mean() for done in (5, 10, 15, 20)}
    assert {m.step: m.value for m in history} == pytest.approx(expected)
