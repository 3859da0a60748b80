"""Checkpoints and resume: crash-safe writes, identical results, one set of MLflow runs."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient

from rl_lab import checkpoint as ckpt
from rl_lab.config import ConfigError
from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, copied_store, make_cfg

EXE = str(Path(sys.executable).with_name("rl-lab"))


def runner_for(cfg, **kw):
    built = build(cfg)
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=cfg.runner.episodes,
                  seeds=built.seeds, env_seeds=built.env_seeds, **kw)


@pytest.mark.parametrize("agent,env,extra", [("tabular_q", "cartpole", ()), ("tabular_q", "dpoac", ()),
                                             ("random", "dpoac", ()), ("linear_q", "cartpole", ()),
                                             # episodes cut at 100 steps (truncations resume too): uncut, a DQN
                                             # that learns to balance made this case 40 s instead of 4 s
                                             ("dqn", "cartpole", ("env.max_episode_steps=100",))],
                         ids=lambda v: v if isinstance(v, str) else ("cap100" if v else "uncapped"))
def test_restore_continues_bit_for_bit(agent, env, extra, tmp_path):
    """Same device and thread settings: DQN's optimizer, replay and streams resume exactly too (no tolerance)."""
    cfg = make_cfg(f"agent={agent}", f"env={env}", "runner.runs=3", "runner.episodes=40", "schedule.horizon=1500", *extra)
    reference = runner_for(cfg).run()
    checkpoints = RecordedCheckpoints(tmp_path, every=15)
    runner_for(cfg, callbacks=[checkpoints]).run()
    assert [int(s["episodes_R"].min()) for s in checkpoints.saved] == [15, 30]  # every 15 episodes of the slowest run
    resumed = runner_for(cfg)
    resumed.restore(checkpoints.saved[0])
    assert resumed.episodes_R.min() == 15
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(result.lengths_RE, reference.lengths_RE)
    np.testing.assert_array_equal(result.epsilon_RE, reference.epsilon_RE)
    assert result.env_steps == reference.env_steps


def test_checkpoint_file_is_weights_only_and_round_trips(tmp_path):
    payload = {"a": np.arange(5, dtype=np.int32), "b": {"c": 1.5, "rng": np.random.default_rng(0).bit_generator.state},
               "t": torch.ones(2), "flags": np.array([True, False]), "count": np.array(7),
               "column": np.arange(6.0).reshape(2, 3)[:, 1]}
    path = ckpt.save(tmp_path, payload)
    raw = torch.load(path, weights_only=True)  # no pickled code objects
    assert raw["format"] == "rl-lab-checkpoint"
    back = ckpt.load_file(path)
    assert back["a"].dtype == np.int32 and back["a"].tolist() == [0, 1, 2, 3, 4]
    assert back["flags"].dtype == bool and back["b"]["rng"] == payload["b"]["rng"]
    assert torch.equal(back["t"], torch.ones(2))
    # shapes as they were: a 0-d counter stays 0-d (a 1-d one no longer stacks with new
    # snapshots of the same counter), a strided view comes back as its values
    assert back["count"].shape == () and back["count"] == 7
    assert back["column"].tolist() == [1.0, 4.0]


def test_truncated_checkpoint_falls_back_to_previous_or_fails_clearly(tmp_path):
    ckpt.save(tmp_path, {"n": 1})
    ckpt.save(tmp_path, {"n": 2})
    good = (tmp_path / ckpt.NAME).read_bytes()
    rng = np.random.default_rng(0)
    for cut in sorted(rng.integers(1, len(good) - 1, size=6)):
        (tmp_path / ckpt.NAME).write_bytes(good[:cut])
        with pytest.raises(ckpt.CheckpointError, match="truncated or not a checkpoint"):
            ckpt.load_file(tmp_path / ckpt.NAME)
        assert ckpt.load_latest(tmp_path)["n"] == 1  # the previous checkpoint
    prev = (tmp_path / ckpt.PREVIOUS).read_bytes()
    (tmp_path / ckpt.PREVIOUS).write_bytes(prev[: len(prev) // 3])
    with pytest.raises(ckpt.CheckpointError, match="no usable checkpoint"):
        ckpt.load_latest(tmp_path)
    (tmp_path / "x.pt").write_bytes(b"hello")
    with pytest.raises(ckpt.CheckpointError, match="x.pt is truncated or not a checkpoint"):
        ckpt.load_file(tmp_path / "x.pt")


def test_save_is_atomic_old_files_survive_a_failed_write(tmp_path, monkeypatch):
    ckpt.save(tmp_path, {"n": 1})
    def boom(*a, **k):
        raise OSError("disk full (test)")
    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        ckpt.save(tmp_path, {"n": 2})
    assert ckpt.load_file(tmp_path / ckpt.NAME)["n"] == 1


ARGS = ["runner.runs=2", "runner.episodes=400", "runner.checkpoint_every=10", "schedule.horizon=6000",
        "env.max_episode_steps=100",
        "runner.eval_episodes=0", "runner.progress=none", "runner.log_every=5"]


def store(tmp_path):
    """The experiment's store in ``tmp_path``: a copy of an empty one on first use."""
    path = tmp_path / "m.db"
    return copied_store(path) if not path.exists() else f"sqlite:///{path}"


def uninterrupted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reference")
    proc = subprocess.run([EXE, *ARGS, f"tracking.uri={store(tmp)}"], cwd=tmp, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return pd.read_csv(next(tmp.rglob("curves.csv")))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return uninterrupted(tmp_path_factory)


def checkpoints_under(tmp_path):
    return list((tmp_path / "outputs" / "runs").rglob(ckpt.NAME))


def start_until_checkpoint(tmp_path, args=ARGS):
    """Start the experiment as a real process and wait until it has written a checkpoint."""
    cmd = [EXE, *args, f"tracking.uri={store(tmp_path)}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not checkpoints_under(tmp_path):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    return cmd, proc


@pytest.mark.slow  # rl-lab processes killed and run again: make e2e
def test_sigkill_then_same_command_resumes_to_identical_results(tmp_path, reference):
    cmd, proc = start_until_checkpoint(tmp_path)
    time.sleep(0.5)  # let it run on past the checkpoint: those episodes are replayed, not duplicated
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    curves = pd.read_csv(next(tmp_path.rglob("curves.csv")))
    pd.testing.assert_frame_equal(curves, reference)
    client = MlflowClient(store(tmp_path))
    runs = client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and len(children) == 2
    assert "rl_lab.resumed" in parents[0].data.tags
    for run in parents + children:
        assert run.info.status == "FINISHED"
    for child in children:
        for name in ("episode_return", "episode_length", "epsilon"):
            steps = [m.step for m in client.get_metric_history(child.info.run_id, name)]
            assert sorted(steps) == list(range(400)), name  # exactly E points, none twice
    assert len(client.get_metric_history(parents[0].info.run_id, "return_mean")) == 400
    assert not checkpoints_under(tmp_path)  # a finished experiment drops its checkpoints


@pytest.mark.slow  # rl-lab processes killed and run again: make e2e
def test_sigterm_checkpoints_marks_killed_and_rerun_resumes(tmp_path, reference):
    cmd, proc = start_until_checkpoint(tmp_path)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "Re-run the same command to resume" in err
    client = MlflowClient(store(tmp_path))
    runs = client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id])
    assert {r.info.status for r in runs} == {"KILLED"}
    saved = ckpt.load_latest(checkpoints_under(tmp_path)[0].parent)
    episodes_at_stop = saved["runner"]["episodes_R"]
    assert 10 <= episodes_at_stop.min() < 400
    logged = [len(client.get_metric_history(r.info.run_id, "episode_return")) for r in runs
              if "mlflow.parentRunId" in r.data.tags]
    assert sorted(logged) == sorted(episodes_at_stop.tolist())  # history kept up to the stop
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    pd.testing.assert_frame_equal(pd.read_csv(next(tmp_path.rglob("curves.csv"))), reference)
    experiment_id = client.get_experiment_by_name("rl-lab").experiment_id
    assert f"/#/experiments/{experiment_id}/runs?" in again.stdout  # the resumed run's UI link, not .../None/...
    runs = client.search_runs([experiment_id])
    assert len(runs) == 3 and {r.info.status for r in runs} == {"FINISHED"}


@pytest.mark.slow  # rl-lab processes killed and run again: make e2e
def test_resume_with_changed_config_is_refused_listing_keys(tmp_path):
    cmd, proc = start_until_checkpoint(tmp_path)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    run_dir = checkpoints_under(tmp_path)[0].parent
    changed = subprocess.run([*cmd, "agent.alpha=0.2", f"runner.resume={run_dir}"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=120)
    assert changed.returncode == 2
    assert "agent.alpha: 0.1 -> 0.2" in changed.stderr and "runner.resume=never" in changed.stderr
    fresh = subprocess.run([*cmd, "runner.resume=never", "runner.episodes=20"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=120)
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    client = MlflowClient(store(tmp_path))
    parents = [r for r in client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id])
               if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 2  # the override flag started a new experiment


def test_bad_resume_target_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="neither a checkpoint path nor an MLflow run id"):
        from rl_lab.experiment import run_experiment

        cfg = make_cfg("runner.runs=1", "runner.episodes=2", f"tracking.uri={store(tmp_path)}",
                       "runner.resume=/no/such/place")
        run_experiment(cfg, output_dir=tmp_path / "o", resolved={})


def test_time_based_checkpoints(tmp_path):
    cfg = make_cfg("runner.runs=2", "runner.episodes=6")
    often = RecordedCheckpoints(tmp_path / "often", interval_s=1e-9)
    runner_for(cfg, callbacks=[often]).run()
    assert len(often.saved) >= 5  # due at every episode end while a run is still live
    rarely = RecordedCheckpoints(tmp_path / "rarely", interval_s=3600)
    runner_for(cfg, callbacks=[rarely]).run()
    assert rarely.saved == [] and not (tmp_path / "rarely" / ckpt.NAME).exists()  # a short experiment never pays


def test_a_checkpoint_from_before_the_callbacks_is_refused_in_one_line(tmp_path):
    """Version 1 (the runner before callbacks) cannot be continued; the error says what to do."""
    old = tmp_path / "old"
    old.mkdir()
    torch.save({"format": ckpt.FORMAT, "version": 1, "config_hash": "x", "runner": {}}, old / ckpt.NAME)
    proc = subprocess.run([EXE, "runner.runs=1", "runner.episodes=2", "tracking.enabled=false",
                           f"runner.resume={old / ckpt.NAME}", f"hydra.run.dir={tmp_path / 'new'}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rl-lab: error: ")
    assert "checkpoint version 1" in lines[0] and "runner.resume=never" in lines[0], lines[0]


@pytest.mark.slow  # rl-lab processes killed and run again: make e2e
def test_sigterm_after_training_writes_its_end_state_and_resumes_there_without_training_again(tmp_path):
    """Training keeps its last state in memory and writes no checkpoint of its own (a short
    experiment pays for none); SIGTERM after it, in the final evaluation, writes that state,
    ends the runs KILLED (Python's default would leave them RUNNING), and the same command
    resumes from it: no episode is trained twice, the numbers are an uninterrupted run's.
    linear_q: its greedy episodes are played one after another, so the evaluation lasts."""
    args = ["agent=linear_q", "runner.runs=2", "runner.episodes=150", "runner.checkpoint_every=0",
            "runner.checkpoint_interval_s=0", *ARGS[3:5], "runner.eval_episodes=300", "runner.log_every=100",
            "runner.save_agents=false"]
    ref_dir = tmp_path / "ref"
    ref_dir.mkdir()
    ref = subprocess.run([EXE, *args, "runner.progress=none", f"tracking.uri={store(ref_dir)}"], cwd=ref_dir,
                         capture_output=True, text=True, timeout=600)
    assert ref.returncode == 0, ref.stderr[-3000:]
    cmd = [EXE, *args, "runner.progress=log", f"tracking.uri={store(tmp_path)}"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:  # the progress log's last line: training has finished
        seen.append(line)
        if "episodes 300/300 (100%)" in line:
            break
    assert proc.poll() is None, "".join(seen)[-3000:]
    assert not checkpoints_under(tmp_path)
    proc.send_signal(signal.SIGTERM)
    out = "".join(seen) + proc.communicate(timeout=60)[0]
    assert proc.returncode == 128 + signal.SIGTERM, out[-3000:]
    assert "stopped by signal 15; checkpoint at" in out and "Re-run the same command to resume" in out
    client = MlflowClient(store(tmp_path))
    experiment_id = client.get_experiment_by_name("rl-lab").experiment_id
    assert {r.info.status for r in client.search_runs([experiment_id])} == {"KILLED"}
    assert ckpt.load_latest(checkpoints_under(tmp_path)[0].parent)["runner"]["episodes_R"].tolist() == [150, 150]
    again = subprocess.run([*cmd[:-2], "runner.progress=none", cmd[-1]], cwd=tmp_path, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "from its checkpoint at episode 150 of the slowest run" in again.stdout + again.stderr  # none to train
    pd.testing.assert_frame_equal(pd.read_csv(next(tmp_path.rglob("curves.csv"))), pd.read_csv(next(ref_dir.rglob("curves.csv"))))
    runs = client.search_runs([experiment_id])
    assert len(runs) == 3 and {r.info.status for r in runs} == {"FINISHED"}
    (parent,) = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    ref_client = MlflowClient(store(ref_dir))
    (ref_parent,) = [r for r in ref_client.search_runs([ref_client.get_experiment_by_name("rl-lab").experiment_id])
                     if "mlflow.parentRunId" not in r.data.tags]
    assert parent.data.metrics["eval_return_mean"] == ref_parent.data.metrics["eval_return_mean"]
    for child in [r for r in runs if "mlflow.parentRunId" in r.data.tags]:
        steps = [m.step for m in client.get_metric_history(child.info.run_id, "episode_return")]
        assert sorted(steps) == list(range(150))  # every episode once
    assert not checkpoints_under(tmp_path)


def test_sigterm_outside_the_loop_interrupts_or_waits_for_the_report(caplog):
    import os

    from rl_lab.runner import Interrupted, sigterm_deferred, sigterm_interrupts

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted, match="stopped by signal 15; checkpoint at /x/checkpoint.pt"):
        with sigterm_interrupts(lambda: "/x/checkpoint.pt"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)  # the handler raises here, at the next bytecode
    with sigterm_interrupts(), sigterm_deferred("the report"):
        os.kill(os.getpid(), signal.SIGTERM)  # logged; the block goes on to its end
        time.sleep(0.1)
        done = True
    assert done and "signal 15 during the report: finishing it first" in caplog.text
    assert signal.getsignal(signal.SIGTERM) == before  # both handlers put back


def test_a_signal_after_the_loops_last_step_is_handed_on_not_lost():
    """SIGTERM while the loop's handler is still in place but the loop has taken its last step
    (its callbacks' on_end): the stop goes to the handler outside, which interrupts."""
    import os
    from types import SimpleNamespace

    from rl_lab.runner import Interrupted, sigterm_interrupts, stop_on_signals

    loop = SimpleNamespace(stop_requested=None)
    with pytest.raises(Interrupted, match="stopped by signal 15; checkpoint at /x/end.pt"):
        with sigterm_interrupts(lambda: "/x/end.pt"):
            with stop_on_signals(loop):
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.2)  # the loop's handler only records it: nothing here looks any more
                assert loop.stop_requested == signal.SIGTERM
