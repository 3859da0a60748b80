"""Greedy evaluation, saved agents, `rl-lab-evaluate`, video and the value-function slice."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from rl_lab.config import ConfigError, EvaluateAppConfig, EvaluateConfig
from rl_lab.evaluate import resolve_source, run_evaluation
from rl_lab.experiment import build, run_experiment
from rl_lab.saving import AgentFileError, load_agents, load_run_state, save_agents
from tests.conftest import compose_cfg, copied_store, make_cfg


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny trained tabular experiment with saved agents and an MLflow parent."""
    tmp = tmp_path_factory.mktemp("trained")
    uri = copied_store(tmp / "m.db")
    overrides = ["runner.runs=3", "runner.episodes=150", "schedule.horizon=4000", "runner.eval_episodes=7",
                 f"tracking.uri={uri}", f"tracking.artifact_location={tmp / 'art'}", "runner.progress=none"]
    cfg = make_cfg(*overrides)
    resolved = OmegaConf.to_container(compose_cfg(*overrides), resolve=True)
    report = run_experiment(cfg, output_dir=tmp / "out", resolved=resolved)
    return tmp, uri, cfg, report


def evaluate_app(**evaluate):
    app = make_cfg()  # RLLabConfig with defaults
    return EvaluateAppConfig(env=app.env, agent=app.agent, schedule=app.schedule, runner=app.runner,
                             tracking=app.tracking, evaluate=EvaluateConfig(**evaluate))


def test_in_training_evaluation_is_greedy_on_fresh_seeds(trained):
    _, _, cfg, report = trained
    ev = report.eval_result
    assert ev.returns_RE.shape == (3, 7)
    # greedy tabular + deterministic CartPole: the same seeds replay the same episodes
    agent = build(cfg).agent
    agent.load_state_dict(load_agents(report.agent_paths, agent_name="tabular_q"))
    from rl_lab.experiment import make_env
    from rl_lab.runner import evaluate
    from rl_lab.seeding import eval_seeds, run_streams

    again = evaluate(agent, make_env(cfg.env, 3), episodes=7, env_seeds=eval_seeds(report.result.seeds))
    np.testing.assert_array_equal(again.returns_RE, ev.returns_RE)
    # fresh seeds: the first evaluation start differs from the first training start
    train_env_seeds, _ = run_streams(report.result.seeds)
    assert not set(train_env_seeds) & set(eval_seeds(report.result.seeds))
    assert report.summary["eval_return_mean"] == pytest.approx(ev.returns_RE.mean())
    # success = the episode lasted the env's whole time limit (not terminated before it)
    limit = cfg.env.max_episode_steps
    assert report.summary["eval_success_rate"] == pytest.approx((ev.lengths_RE >= limit).mean())


def test_saved_agent_round_trip_is_exact(trained, tmp_path):
    _, _, cfg, report = trained
    state = load_agents(report.agent_paths, agent_name="tabular_q")
    built = build(cfg)
    built.agent.load_state_dict(state)
    paths = save_agents(built.agent, tmp_path / "again", agent_name="tabular_q", seeds=[0, 1, 2])
    for a, b in zip(report.agent_paths, paths):
        ra, rb = load_run_state(a), load_run_state(b)
        assert ra.keys() == rb.keys() == {"q_RSA"}
        np.testing.assert_array_equal(ra["q_RSA"], rb["q_RSA"])
    assert np.abs(state["q_RSA"]).sum() > 0  # it learned something


def test_saved_files_are_plain_npz(trained):
    _, _, _, report = trained
    with np.load(report.agent_paths[1], allow_pickle=False) as data:
        assert str(data["__rl_lab_agent__"]) == "tabular_q" and int(data["__run_index__"]) == 1


def test_foreign_or_truncated_file_fails_clearly(tmp_path, trained):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(AgentFileError, match="junk.npz is not a readable rl-lab agent file"):
        load_run_state(junk)
    other = tmp_path / "other.npz"
    np.savez(other, weights=np.zeros(3))
    with pytest.raises(AgentFileError, match="is not an rl-lab agent file"):
        load_run_state(other)
    good = trained[3].agent_paths[0].read_bytes()
    (tmp_path / "cut.npz").write_bytes(good[: len(good) // 2])
    with pytest.raises(AgentFileError, match="cut.npz is not a readable rl-lab agent file"):
        load_run_state(tmp_path / "cut.npz")
    with pytest.raises(AgentFileError, match="holds a 'tabular_q' agent, not 'linear_q'"):
        load_run_state(trained[3].agent_paths[0], agent_name="linear_q")


def test_evaluate_saved_dir_reproduces_in_training_evaluation(trained, tmp_path):
    tmp, uri, _, report = trained
    app = evaluate_app(source=str(report.output_dir), episodes=7, log_to_mlflow=False)
    pooled = run_evaluation(app, output_dir=tmp_path)
    assert pooled["mean"] == pytest.approx(report.eval_result.returns_RE.mean())
    import pandas as pd

    table = pd.read_csv(tmp_path / "evaluate.csv")
    np.testing.assert_array_equal(table["return"].to_numpy().reshape(3, 7), report.eval_result.returns_RE)


def test_evaluate_by_mlflow_run_id_logs_back_and_records_video(trained, tmp_path):
    from mlflow.tracking import MlflowClient

    tmp, uri, _, report = trained
    app = evaluate_app(source=report.parent_run_id, episodes=2, max_steps=60, video=True, video_run=2)
    app.tracking.uri = uri
    pooled = run_evaluation(app, output_dir=tmp_path)
    assert pooled["max"] <= 60  # the step cap holds
    from PIL import Image, ImageSequence

    with Image.open(tmp_path / "video-run-2.gif") as gif:
        assert gif.size == (600, 400)
        # Pillow merges identical consecutive frames into one longer frame, so
        # count time: the reset frame plus one 20 ms frame (50 fps) per step
        total_ms = sum(frame.info["duration"] for frame in ImageSequence.Iterator(gif))
    assert 2 <= pooled["video_frames"] <= 61
    assert total_ms == pytest.approx(20 * pooled["video_frames"], abs=pooled["video_frames"])
    client = MlflowClient(uri)
    run = client.get_run(report.parent_run_id)
    assert run.data.metrics["evaluate_return_mean"] == pytest.approx(pooled["mean"])
    assert {a.path for a in client.list_artifacts(report.parent_run_id, "evaluate")} >= {
        "evaluate/evaluate.csv", "evaluate/video-run-2.gif"}


def test_mp4_video_of_dpoac_lqr(tmp_path):
    import imageio.v3 as iio

    app = evaluate_app(episodes=1, max_steps=30, video=True, video_format="mp4", log_to_mlflow=False)
    base = make_cfg("env=dpoac", "agent=lqr", "runner.runs=1")
    app.env, app.agent, app.runner = base.env, base.agent, base.runner
    pooled = run_evaluation(app, output_dir=tmp_path)
    assert pooled["mean"] == 30.0  # LQR balances, the cap ends the episode
    frames = iio.imread(tmp_path / "video-run-0.mp4", index=None)
    assert frames.shape[0] == 31


def test_heuristic_matches_overview_rule():
    built = build(make_cfg("agent=heuristic", "runner.runs=3"))
    obs = np.array([[0, 0, -0.01, 0], [0, 0, 0.02, 0], [0, 0, 0.0, 0]], dtype=np.float32)
    assert built.agent.act(obs, np.ones(3)).tolist() == [0, 1, 1]  # ignores epsilon
    dpoac = build(make_cfg("agent=heuristic", "env=dpoac", "runner.runs=2"))
    obs6 = np.zeros((2, 6), dtype=np.float32)
    obs6[:, 1] = [-0.05, 0.05]  # lower rod angle
    assert dpoac.agent.greedy(obs6).tolist() == [0, 1]


def test_heuristic_cli_reports_episode_statistics(tmp_path):
    exe = Path(sys.executable).with_name("rl-lab-evaluate")
    proc = subprocess.run([str(exe), "agent=heuristic", "runner.runs=1", "evaluate.episodes=50",
                           "evaluate.max_steps=200", "tracking.enabled=false"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "heuristic on cartpole, 1 run(s) x 50 greedy episodes, at most 200 steps" in proc.stdout
    line = next(l for l in proc.stdout.splitlines() if l.startswith("all episodes:"))
    mean = float(line.split("mean ")[1].split(",")[0])
    assert 30 < mean < 60  # the overview's basic policy lasts about 42 steps


def test_value_slice_plot_for_a_tabular_agent(trained):
    _, _, _, report = trained
    import matplotlib.image as mpimg

    assert report.value_slice_path is not None and report.value_slice_path.name == "value_slice.png"
    assert mpimg.imread(report.value_slice_path).shape[0] > 200


def test_value_slice_values_are_max_q():
    from rl_lab import aggregate

    built = build(make_cfg("runner.runs=2"))
    built.agent.q_RSA[:] = np.arange(built.agent.q_RSA.size).reshape(built.agent.q_RSA.shape)
    grid, v = aggregate.value_slice(built.agent, n_dims=4, index=2, low=-0.2, high=0.2, points=5)
    obs = np.zeros((5, 4))
    obs[:, 2] = grid
    cells = built.agent.discretize(obs)
    np.testing.assert_array_equal(v[1], built.agent.q_RSA[1, cells].max(axis=1))


def test_evaluate_bad_source_is_a_clear_error(tmp_path):
    exe = Path(sys.executable).with_name("rl-lab-evaluate")
    proc = subprocess.run([str(exe), f"evaluate.source={tmp_path / 'nope'}", f"tracking.uri={copied_store(tmp_path / 'x.db')}"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        f"rl-lab-evaluate: error: evaluate.source={tmp_path / 'nope'} is neither a directory nor an MLflow run id "
        "(32 hex digits)")
    # a well-formed run id the store does not hold: MLflow is asked, and the line names the store
    uri = copied_store(tmp_path / "x.db")
    with pytest.raises(ConfigError, match=f"evaluate.source={'0' * 32} is neither a directory nor an MLflow run id in "):
        resolve_source("0" * 32, uri, tmp_path)


def test_torch_state_is_saved_as_weights_only_pt(tmp_path):
    import torch

    class TorchAgent:
        def state_dict(self):
            return {"w": torch.arange(6.0).reshape(3, 2), "step": 5}

    paths = save_agents(TorchAgent(), tmp_path, agent_name="dqn", seeds=[0, 1, 2])
    assert [p.name for p in paths] == ["run-0.pt", "run-1.pt", "run-2.pt"]
    raw = torch.load(paths[2], weights_only=True)
    assert torch.equal(raw["w"], torch.tensor([4.0, 5.0])) and raw["__rl_lab_agent__"] == "dqn"
    stacked = load_agents(paths, agent_name="dqn")
    assert torch.equal(stacked["w"], torch.arange(6.0).reshape(3, 2))
    (tmp_path / "bad.pt").write_bytes(paths[0].read_bytes()[:40])
    with pytest.raises(AgentFileError, match="bad.pt is not a readable rl-lab agent file"):
        load_run_state(tmp_path / "bad.pt")
