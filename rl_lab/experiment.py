"""Build an experiment from a validated config, run it, report it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rl_lab import registry
from rl_lab.config import RLLabConfig
from rl_lab.runner import Runner, run_seeds, run_streams
from rl_lab.schedules import make_schedule


@dataclass
class Built:
    env: Any
    agent: Any
    schedule: Any
    seeds: np.ndarray
    env_seeds: list[int]


def build(cfg: RLLabConfig) -> Built:
    """Env, agent and schedule for all runs; raises before anything is logged."""
    runs = cfg.runner.runs
    # load both factories first: an unknown name must fail before any construction
    make_env = registry.envs.load(cfg.env.name)
    agent_cls = registry.agents.load(cfg.agent.name)
    schedule = make_schedule(cfg.schedule)
    seeds = run_seeds(cfg.runner.seed, runs)
    env_seeds, agent_rngs = run_streams(seeds)
    env = make_env(cfg.env, runs)
    try:
        agent = agent_cls(
            config=cfg.agent,
            observation_space=env.single_observation_space,
            action_space=env.single_action_space,
            num_runs=runs,
            rngs=agent_rngs,
            env_config=cfg.env,
        )
    except Exception:
        env.close()
        raise
    return Built(env, agent, schedule, seeds, env_seeds)


def train(built: Built, episodes: int, *, on_episodes=None, progress: str = "none"):
    return Runner(
        env=built.env,
        agent=built.agent,
        schedule=built.schedule,
        episodes=episodes,
        seeds=built.seeds,
        env_seeds=built.env_seeds,
        on_episodes=on_episodes,
        progress=progress,
    ).run()


@dataclass
class Report:
    """What an experiment produced (returned by :func:`run_experiment`)."""

    result: Any  # RunResult
    curve: Any  # per-episode aggregate (pandas DataFrame)
    summary: dict[str, float]
    output_dir: Path
    plot_path: Path
    curves_path: Path
    parent_run_id: str | None
    child_run_ids: list[str]


def run_experiment(
    cfg: RLLabConfig,
    *,
    output_dir: str | Path,
    resolved: dict[str, Any],
    overrides: list[str] | None = None,
    extra_tags: dict[str, str] | None = None,
) -> Report:
    """Validate-built, train, aggregate, plot and log one experiment.

    Everything that can reject the config (registries, agent/env construction)
    runs before the MLflow runs are created, so bad input leaves no run.
    """
    import yaml

    from rl_lab import aggregate
    from rl_lab.tracking import flatten, git_commit, make_tracker

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    built = build(cfg)
    runner = Runner(
        env=built.env,
        agent=built.agent,
        schedule=built.schedule,
        episodes=cfg.runner.episodes,
        seeds=built.seeds,
        env_seeds=built.env_seeds,
        progress=cfg.runner.progress,
    )
    try:
        tracker = make_tracker(cfg.tracking, cfg.runner.log_every)
    except Exception:
        built.env.close()
        raise
    runner.on_episodes = tracker.log_episodes
    run_name = cfg.tracking.run_name or f"{cfg.env.name}-{cfg.agent.name}-{cfg.schedule.name}"
    tags = {
        "rl_lab.env": cfg.env.name,
        "rl_lab.agent": cfg.agent.name,
        "rl_lab.schedule": cfg.schedule.name,
        "rl_lab.runs": str(cfg.runner.runs),
        "rl_lab.episodes": str(cfg.runner.episodes),
        "rl_lab.overrides": " ".join(overrides or []),
        "rl_lab.output_dir": str(output_dir.resolve()),
        **(extra_tags or {}),
    }
    commit = git_commit(Path.cwd(), Path(__file__).resolve().parent)
    if commit:
        tags["mlflow.source.git.commit"] = commit
    config_path = output_dir / "config.yaml"
    config_path.write_text(yaml.safe_dump(resolved, sort_keys=False))
    try:
        tracker.start(
            params=flatten(resolved), tags=tags, run_name=run_name, seeds=built.seeds, result_arrays=runner
        )
        result = runner.run()
        rc = cfg.runner
        curve = aggregate.aggregate_curve(
            result.returns_RE, confidence=rc.ci, n_resamples=rc.bootstrap_resamples, seed=rc.seed
        )
        summary = aggregate.summarize(
            result, final_episodes=rc.final_episodes, confidence=rc.ci, n_resamples=rc.bootstrap_resamples, seed=rc.seed
        )
        final_R = result.returns_RE[:, -rc.final_episodes :].mean(axis=1)
        child_summaries = [{"final_return_mean": float(v)} for v in final_R]
        curves_path = output_dir / "curves.csv"
        aggregate.curves_frame(result).to_csv(curves_path, index=False)
        curve.to_csv(output_dir / "curve_aggregate.csv", index=False)
        plot_path = aggregate.plot_learning_curve(
            result.returns_RE,
            curve,
            output_dir / "learning_curve.png",
            window=rc.window,
            confidence=rc.ci,
            title=f"{cfg.agent.name} on {cfg.env.name}: {cfg.runner.runs} runs x {cfg.runner.episodes} episodes",
        )
        tracker.finish(
            curve=curve,
            summary=summary,
            child_summaries=child_summaries,
            artifacts=[curves_path, output_dir / "curve_aggregate.csv", plot_path, config_path],
        )
    except BaseException as exc:
        tracker.fail(exc)
        raise
    return Report(
        result=result,
        curve=curve,
        summary=summary,
        output_dir=output_dir,
        plot_path=plot_path,
        curves_path=curves_path,
        parent_run_id=tracker.parent_run_id,
        child_run_ids=list(tracker.run_ids),
    )
