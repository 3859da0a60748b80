"""``rl-lab-evaluate``: greedy episodes of saved agents, or of a non-learning agent.

    rl-lab-evaluate evaluate.source=outputs/runs/<date>/<time>          # the agents a run saved
    rl-lab-evaluate evaluate.source=<MLflow parent run id> evaluate.video=true
    rl-lab-evaluate agent=heuristic runner.runs=1 evaluate.episodes=500 evaluate.max_steps=200

A saved experiment is rebuilt from its own ``config.yaml`` (composed with the
same schemas, so it validates as it did in training) and each run's
``agents/run-<k>.npz`` is loaded into it. Results are printed (mean, std,
min, max over episodes, and per run), written to ``evaluate.csv``, and logged
to the source's MLflow parent run (or to a new run for a non-learning agent).
"""

from __future__ import annotations

import logging
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import hydra
import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf

from rl_lab.config import ConfigError, EvaluateAppConfig, EvaluateConfig, RLLabConfig, register_configs, to_object
from rl_lab.registry import PluginLoadError, RegistryError
from rl_lab.experiment import build, make_env, with_time_limit
from rl_lab.runner import evaluate
from rl_lab.saving import AgentFileError, load_agents
from rl_lab.seeding import eval_seeds, run_seeds

log = logging.getLogger("rl_lab.evaluate")

register_configs()


@dataclass
class Source:
    config: RLLabConfig  # the training config
    agent_paths: list[Path]  # agents/run-<k>.npz in run order
    run_id: str | None  # MLflow parent run, if known


def training_config(path: Path) -> RLLabConfig:
    """Rebuild the validated training config from a saved ``config.yaml``."""
    from hydra import compose

    saved = OmegaConf.load(path)
    try:
        names = [f"{g}={saved[g]['name']}" for g in ("env", "agent", "schedule")]
    except Exception:
        raise ConfigError(f"{path} is not an rl-lab config.yaml (no env/agent/schedule names)") from None
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():  # inside the `rl-lab-evaluate` app
        composed = compose("config", overrides=names)
    else:  # called as a library
        from hydra import initialize_config_module

        with initialize_config_module("rl_lab.conf", version_base="1.3"):
            composed = compose("config", overrides=names)
    merged = OmegaConf.merge(composed, {k: v for k, v in saved.items() if k != "hydra"})
    return to_object(merged)


def _agent_files(directory: Path) -> list[Path]:
    paths = sorted([*directory.glob("run-*.npz"), *directory.glob("run-*.pt")], key=lambda p: int(p.stem.split("-")[1]))
    if not paths:
        raise AgentFileError(f"no saved agents (run-<k>.npz) in {directory}")
    return paths


RUN_ID = re.compile(r"[0-9a-f]{32}")  # MLflow's run ids: uuid4().hex


def resolve_source(source: str, tracking_uri: str, workdir: Path) -> Source:
    """A training output dir, or an MLflow parent run id whose artifacts are downloaded."""
    path = Path(source).expanduser()
    if path.exists():
        if not (path / "config.yaml").is_file():
            raise ConfigError(f"evaluate.source={source}: {path} holds no config.yaml of a training run")
        run_id_file = path / "mlflow_run_id"
        run_id = run_id_file.read_text().strip() if run_id_file.is_file() else None
        return Source(training_config(path / "config.yaml"), _agent_files(path / "agents"), run_id)
    if not RUN_ID.fullmatch(source):  # a mistyped path: said without starting MLflow
        raise ConfigError(f"evaluate.source={source} is neither a directory nor an MLflow run id (32 hex digits)")
    from mlflow.exceptions import MlflowException

    from rl_lab.mlflow_store import RetryingClient, prepare_uri

    client = RetryingClient(prepare_uri(tracking_uri))
    try:
        client.get_run(source)
    except MlflowException:
        raise ConfigError(
            f"evaluate.source={source} is neither a directory nor an MLflow run id in {tracking_uri}"
        ) from None
    local = workdir / "source"
    local.mkdir(parents=True, exist_ok=True)
    cfg_path = Path(client.download_artifacts(source, "config.yaml", str(local)))
    agents_dir = Path(client.download_artifacts(source, "agents", str(local)))
    return Source(training_config(cfg_path), _agent_files(agents_dir), source)


def record_video(agent, env_cfg, *, run: int, seed: int, path: Path, fmt: str) -> tuple[Path, int]:
    """One greedy episode of ``run``, rendered frame by frame; returns (path, frames)."""
    import imageio.v2 as imageio

    if "DISPLAY" not in os.environ:  # off-screen rendering, no display needed
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame (classic control, DPOAC)
        # MuJoCo: Gymnasium tries GLFW first, which needs a display and fails fatally in mjr_makeContext
        os.environ.setdefault("MUJOCO_GL", "egl")

    env = make_env(env_cfg, 1, render_mode="rgb_array")
    obs, _ = env.reset(seed=[seed])
    frames = [first_frame(env)]
    obs_RO = np.zeros((agent.num_runs, *env.single_observation_space.shape), dtype=np.float32)
    fps = env.metadata.get("render_fps", 50)
    while True:
        obs_RO[run] = obs[0]
        action = agent.greedy(obs_RO)[run]
        if isinstance(env.single_action_space, gymnasium.spaces.Box):  # stepped clipped, as in training
            action = np.clip(action, env.single_action_space.low, env.single_action_space.high)
        obs, _, term, trunc, _ = env.step(np.array([action]))
        frames.append(np.asarray(env.render()[0]))
        if term[0] or trunc[0]:
            break
    env.close()
    path = path.with_suffix(f".{fmt}")
    if fmt == "gif":
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    return path, len(frames)


def first_frame(env) -> np.ndarray:
    """The env's first rgb_array frame; a renderer that cannot start is a one-line error."""
    try:
        return np.asarray(env.render()[0])
    except Exception as exc:  # mujoco.FatalError, a missing OpenGL library: not a bug of the agent
        gl = os.environ.get("MUJOCO_GL")
        hint = (f" (MUJOCO_GL={gl}: Debian's libegl1 and libgl1-mesa-dri render without a display, or set "
                "MUJOCO_GL=osmesa with libosmesa6)" if gl else "")
        env.close()
        raise ConfigError(f"evaluate.video: the env cannot render: {exc}{hint}") from None


def describe(result, seeds: np.ndarray) -> pd.DataFrame:
    """Per-run and pooled mean, std, min, max of the greedy returns."""
    df = pd.DataFrame(
        {
            "run": np.repeat(np.arange(result.returns_RE.shape[0]), result.returns_RE.shape[1]),
            "seed": np.repeat(seeds, result.returns_RE.shape[1]),
            "episode": np.tile(np.arange(result.returns_RE.shape[1]), result.returns_RE.shape[0]),
            "return": result.returns_RE.ravel(),
            "length": result.lengths_RE.ravel(),
        }
    )
    return df


def run_evaluation(app: EvaluateAppConfig, *, output_dir: Path) -> dict[str, Any]:
    """Evaluate; returns the pooled statistics (and writes/logs everything)."""

    ev: EvaluateConfig = app.evaluate
    output_dir.mkdir(parents=True, exist_ok=True)
    if ev.source:
        source = resolve_source(ev.source, app.tracking.uri, output_dir)
        cfg = source.config
        runs = len(source.agent_paths)
    else:
        source, cfg, runs = None, app, app.runner.runs
    cfg.env = with_time_limit(cfg.env, ev.max_steps)
    built = build(cfg, runs=runs)
    if source is not None:
        built.agent.load_state_dict(load_agents(source.agent_paths, agent_name=cfg.agent.name))
    seeds = run_seeds(cfg.runner.seed, runs)
    env_seeds = eval_seeds(seeds) if ev.seed is None else [ev.seed + k for k in range(runs)]
    built.env.close()
    result = evaluate(built.agent, make_env(cfg.env, runs), episodes=ev.episodes, env_seeds=env_seeds, seeds=seeds)
    table = describe(result, seeds)
    table_path = output_dir / "evaluate.csv"
    table.to_csv(table_path, index=False)
    per_run = table.groupby("run")["return"].agg(["mean", "std", "min", "max"])
    pooled = table["return"].agg(["mean", "std", "min", "max"]).to_dict()
    print(f"rl-lab-evaluate: {cfg.agent.name} on {cfg.env.label()}, {runs} run(s) x {ev.episodes} greedy episodes"
          + (f", at most {ev.max_steps} steps" if ev.max_steps else ""))
    print(per_run.round(2).to_string())
    print(f"all episodes: mean {pooled['mean']:.2f}, std {pooled['std']:.2f}, min {pooled['min']:.0f}, max {pooled['max']:.0f}")
    print(f"table: {table_path}")
    artifacts = [table_path]
    if ev.video:
        if ev.video_run >= runs:
            raise ConfigError(f"evaluate.video_run={ev.video_run} is out of range: allowed 0 <= value < {runs}")
        video, n_frames = record_video(built.agent, cfg.env, run=ev.video_run, seed=env_seeds[ev.video_run],
                                       path=output_dir / f"video-run-{ev.video_run}", fmt=ev.video_format)
        print(f"video: {video} ({n_frames} frames)")
        artifacts.append(video)
        pooled["video_frames"] = n_frames
    if app.tracking.enabled and ev.log_to_mlflow:
        _log(app, cfg, source, pooled, artifacts)
    return pooled


def _log(app, cfg, source, pooled, artifacts) -> None:
    from mlflow.entities import Metric

    from rl_lab.mlflow_store import RetryingClient, ensure_experiment, prepare_uri

    client = RetryingClient(prepare_uri(app.tracking.uri))
    run_id = source.run_id if source is not None else None
    finish = False
    if run_id is None:
        run = client.create_run(ensure_experiment(client, app.tracking), run_name=f"evaluate-{cfg.env.label()}-{cfg.agent.name}",
                                tags={"rl_lab.mode": "evaluate", "rl_lab.env": cfg.env.name, "rl_lab.agent": cfg.agent.name})
        run_id, finish = run.info.run_id, True
    now = 0
    client.log_batch(run_id, metrics=[Metric(f"evaluate_return_{k}", float(v), now, 0)
                                      for k, v in pooled.items() if k in ("mean", "std", "min", "max")])
    for path in artifacts:
        client.log_artifact(run_id, str(path), artifact_path="evaluate")
    if finish:
        client.set_terminated(run_id, "FINISHED")
    print(f"MLflow: logged to run {run_id}")


@hydra.main(version_base="1.3", config_path="pkg://rl_lab.conf", config_name="evaluate")
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    try:
        app = to_object(cfg)
        pooled = run_evaluation(app, output_dir=Path(HydraConfig.get().runtime.output_dir))
    except (ConfigError, RegistryError, AgentFileError, PluginLoadError) as exc:
        print(f"rl-lab-evaluate: error: {exc}", file=sys.stderr)
        sys.exit(2)
    return pooled["mean"]


if __name__ == "__main__":
    main()
