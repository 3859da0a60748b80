"""Gymnasium's MuJoCo envs through env=gym: training, the missing-package hint, and snapshots
of each sub-env's MjData (rl_lab/envs/mujoco_snapshot.py) that resume bit for bit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import pandas as pd
import pytest

pytest.importorskip("mujoco", reason="the mujoco extra: pip install -c constraints.txt -e '.[mujoco]'")

from rl_lab import checkpoint as ckpt  # noqa: E402
from rl_lab.config import ConfigError  # noqa: E402
from rl_lab.envs.gym import SnapshotSyncVectorEnv, env_state, make_gym_vector, make_sub_env, set_env_state  # noqa: E402
from rl_lab.experiment import build  # noqa: E402
from rl_lab.runner import Runner  # noqa: E402
from tests.conftest import RecordedCheckpoints, copied_store, make_cfg  # noqa: E402

LOCOMOTION = ["Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5", "HumanoidStandup-v5",
              "Swimmer-v5"]


@pytest.fixture(autouse=True)
def _in_tmp_path(tmp_path, monkeypatch):
    """MuJoCo appends its warnings (HalfCheetah's deprecated settotalmass) to MUJOCO_LOG.TXT in the
    working directory: the test's own, not the checkout."""
    monkeypatch.chdir(tmp_path)


def trajectory(env: gymnasium.Env, actions) -> list[tuple]:
    """Every step's (obs, reward, terminated, truncated), and the reset's obs after an episode ends."""
    out = []
    for a in actions:
        obs, reward, term, trunc, _ = env.step(a)
        out.append((obs.copy(), reward, term, trunc))
        if term or trunc:
            out.append((env.reset()[0].copy(),))
    return out


@pytest.mark.parametrize("env_id", [*LOCOMOTION, "Reacher-v5", "Pusher-v5", "InvertedDoublePendulum-v5"])
def test_a_restored_sub_env_steps_bit_for_bit_as_the_original(env_id):
    """Restored into a fresh env that has stepped elsewhere: the integration state, MjData's
    derived arrays (Ant and Humanoid read body positions before simulating), TimeLimit's
    counter and the generator the resets draw from. 300 steps cross episode ends."""
    original = gymnasium.make(env_id, max_episode_steps=120)
    original.reset(seed=3)
    original.action_space.seed(0)
    actions = [original.action_space.sample() for _ in range(330)]
    trajectory(original, actions[:30])
    saved = ckpt.from_safe(ckpt.to_safe(env_state(original)))  # as a checkpoint file holds it
    expected = trajectory(original, actions[30:])

    fresh = gymnasium.make(env_id, max_episode_steps=120)
    fresh.reset(seed=99)
    trajectory(fresh, actions[:7])
    set_env_state(fresh, saved)
    got = trajectory(fresh, actions[30:])
    assert len(got) == len(expected) and any(len(x) == 1 for x in expected)  # an episode ended and reset
    for step, (a, b) in enumerate(zip(expected, got)):
        assert all(np.array_equal(x, y) for x, y in zip(a, b)), f"step {step}: {a} != {b}"


def test_mujoco_ids_get_snapshots_and_train_with_checkpoints():
    for env_id in LOCOMOTION:
        env = make_gym_vector(env_id, 2)
        assert isinstance(env, SnapshotSyncVectorEnv), env_id
        obs, _ = env.reset(seed=[1, 2])
        single, _ = gymnasium.make(env_id).reset(seed=2)
        np.testing.assert_array_equal(obs[1], single)
        env.step(env.action_space.sample())


@pytest.mark.slow  # PPO on Hopper through a checkpoint; its SIGKILL twin is slow too: make e2e
def test_restore_of_hopper_ppo_continues_bit_for_bit(tmp_path, one_torch_thread):
    """Through rl-lab's checkpoint callback and file format, with a rollout in progress."""
    cfg = make_cfg("env=gym", "env.id=Hopper-v5", "agent=ppo", "agent.n_steps=64", "agent.batch_size=32",
                   "agent.n_epochs=2", "agent.network.hidden=[16]", "runner.runs=2", "runner.envs_per_run=2",
                   "runner.steps=600", "runner.episodes=null", "env.max_episode_steps=80")

    def runner(**kw):
        built = build(cfg)
        return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=cfg.runner.episodes,
                      steps=cfg.runner.steps, seeds=built.seeds, env_seeds=built.env_seeds, **kw)

    reference = runner().run()
    checkpoints = RecordedCheckpoints(tmp_path, every=5)
    runner(callbacks=[checkpoints]).run()
    saved = ckpt.load_file(ckpt.save(tmp_path / "file", checkpoints.saved[1]))
    resumed = runner()
    resumed.restore(saved)
    assert 0 < resumed.episodes_R.min() < reference.returns_RE.shape[1]
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(result.lengths_RE, reference.lengths_RE)


def test_missing_mujoco_is_one_line_naming_the_id_and_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # `import mujoco` raises ImportError
    for name in [m for m in sys.modules if m.startswith("gymnasium.envs.mujoco")]:
        monkeypatch.delitem(sys.modules, name)
    with pytest.raises(ConfigError) as err:
        make_sub_env("Hopper-v5", {}, None)
    message = str(err.value)
    assert message.startswith("env.id='Hopper-v5' needs a package that is not installed: MuJoCo is not installed")
    assert "pip install -c constraints.txt -e '.[mujoco]'" in message and "\n" not in message


def test_hopper_ppo_preset_is_the_rl_zoos_settings():
    cfg = make_cfg("experiment=hopper_ppo", "runner.runs=2")
    agent = build(cfg).agent
    assert agent.normalizer is not None and agent.normalizer.obs and agent.normalizer.reward
    assert agent.normalizer.gamma == 0.999 and cfg.agent.n_steps == 512 and cfg.runner.envs_per_run == 1
    state = agent.net.run_state_dict(agent.params, 1)
    assert (state["dist.log_std"] == -2.0).all()  # log_std_init -2: every std starts at exp(-2)
    assert cfg.agent.network["activation"] == "relu" and cfg.agent.ortho_init is False
    assert [tuple(v.shape) for k, v in state.items() if k.startswith("critic") and k.endswith("weight")] == [
        (256, 11), (256, 256), (1, 256)]


@pytest.mark.slow  # rl-lab processes killed and run again: make e2e
def test_hopper_ppo_killed_and_run_again_gives_the_uninterrupted_curves(tmp_path):
    """The preset (observation and reward normalisation) as a real process: SIGKILL after a
    checkpoint, the same command again, curves.csv equal to an uninterrupted run's."""
    exe = str(Path(sys.executable).with_name("rl-lab"))
    args = ["experiment=hopper_ppo", "runner.runs=2", "runner.steps=12000", "runner.checkpoint_every=20",
            "runner.eval_episodes=0", "runner.progress=none"]

    def command(where: Path) -> list[str]:
        where.mkdir()
        return [exe, *args, f"tracking.uri={copied_store(where / 'm.db')}"]

    reference_dir, killed_dir = tmp_path / "reference", tmp_path / "killed"
    done = subprocess.run(command(reference_dir), cwd=reference_dir, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    cmd = command(killed_dir)
    proc = subprocess.Popen(cmd, cwd=killed_dir, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while not list((killed_dir / "outputs" / "runs").rglob(ckpt.NAME)):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    again = subprocess.run(cmd, cwd=killed_dir, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resum" in again.stdout + again.stderr
    pd.testing.assert_frame_equal(pd.read_csv(next(killed_dir.rglob("curves.csv"))),
                                  pd.read_csv(next(reference_dir.rglob("curves.csv"))))


def test_video_of_a_trained_hopper_renders_without_a_display(tmp_path, monkeypatch, one_torch_thread):
    """rl-lab-evaluate's video on a MuJoCo env: off-screen frames (EGL when there is no display; Gymnasium
    would try GLFW first and fail), one per step and the start's, the hopper moving between them."""
    from omegaconf import OmegaConf

    from rl_lab.config import EvaluateAppConfig, EvaluateConfig
    from rl_lab.evaluate import run_evaluation
    from rl_lab.experiment import run_experiment
    from tests.conftest import compose_cfg

    for name in ("DISPLAY", "MUJOCO_GL"):  # set, then deleted: the test's end puts back what was there
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    overrides = ["env=gym", "env.id=Hopper-v5", "agent=ppo", "agent.n_steps=32", "agent.batch_size=32",
                 "agent.network.hidden=[8]", "runner.runs=2", "runner.steps=64", "runner.episodes=null",
                 "runner.eval_episodes=0", "tracking.enabled=false", "runner.progress=none"]
    run_experiment(make_cfg(*overrides), output_dir=tmp_path / "train",
                   resolved=OmegaConf.to_container(compose_cfg(*overrides), resolve=True))
    base = make_cfg(*overrides)
    app = EvaluateAppConfig(env=base.env, agent=base.agent, schedule=base.schedule, runner=base.runner,
                            tracking=base.tracking, evaluate=EvaluateConfig(
                                source=str(tmp_path / "train"), episodes=1, max_steps=25, video=True, video_run=1,
                                log_to_mlflow=False))
    pooled = run_evaluation(app, output_dir=tmp_path / "eval")
    assert os.environ["MUJOCO_GL"] == "egl"  # chosen by rl-lab-evaluate, as there is no display
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "eval" / "video-run-1.gif", index=None)
    assert frames.shape[0] == pooled["video_frames"] and 2 <= frames.shape[0] <= 26
    assert frames.shape[1:] == (480, 480, 3)  # Gymnasium's MuJoCo default size, in colour
    assert frames[0].std() > 10  # a scene, not a blank buffer
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.1  # the hopper moved


def test_hopper_sac_preset_is_the_rl_zoos_settings_and_trains(tmp_path, one_torch_thread):
    cfg = make_cfg("experiment=hopper_sac")
    a, rc = cfg.agent, cfg.runner
    assert (a.name, a.learning_starts, a.batch_size, a.buffer_size, a.tau, a.gamma, a.lr, a.ent_coef) == (
        "sac", 10_000, 256, 1_000_000, 0.005, 0.99, 3e-4, "auto")
    assert a.network["hidden"] == [256, 256] and a.network["activation"] == "relu"
    assert (rc.runs, rc.steps, rc.episodes, rc.shards) == (5, 60_000, None, None)
    from rl_lab.experiment import run_experiment

    small = make_cfg("experiment=hopper_sac", "runner.runs=2", "runner.steps=60", "agent.learning_starts=30",
                     "agent.batch_size=8", "agent.buffer_size=100", "agent.network.hidden=[8]", "runner.eval_episodes=2",
                     "tracking.enabled=false", "runner.progress=none")
    report = run_experiment(small, output_dir=tmp_path, resolved={})
    assert report.result.env_steps == 120 and report.eval_result.returns_RE.shape == (2, 2)
    assert np.isfinite(report.eval_result.returns_RE).all()
