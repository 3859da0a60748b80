"""Build an experiment from a validated config, run it, report it."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rl_lab import registry
from rl_lab.agents.base import Agent
from rl_lab.config import ConfigError, RLLabConfig
from rl_lab.runner import Runner, eval_seeds, evaluate, run_seeds, run_streams
from rl_lab.schedules import make_schedule

log = logging.getLogger(__name__)


@dataclass
class Built:
    env: Any
    agent: Any
    schedule: Any
    seeds: np.ndarray
    env_seeds: list[int]


def with_time_limit(env_cfg: Any, max_steps: int | None) -> Any:
    """A copy of the env config whose episodes are capped at ``max_steps``."""
    if max_steps is None:
        return env_cfg
    field_name = getattr(env_cfg, "time_limit_field", None)
    if field_name is None:
        raise ConfigError(f"env {env_cfg.name!r} has no time limit setting; evaluate.max_steps cannot cap it")
    return dataclasses.replace(env_cfg, **{field_name: max_steps})


def make_env(env_cfg: Any, num_envs: int, render_mode: str | None = None):
    factory = registry.envs.load(env_cfg.name)
    return factory(env_cfg, num_envs) if render_mode is None else factory(env_cfg, num_envs, render_mode=render_mode)


def build(cfg: RLLabConfig, *, runs: int | None = None) -> Built:
    """Env, agent and schedule for all runs; raises before anything is logged."""
    runs = cfg.runner.runs if runs is None else runs
    # load both factories first: an unknown name must fail before any construction
    registry.envs.load(cfg.env.name)
    agent_cls = registry.agents.load(cfg.agent.name)
    schedule = make_schedule(cfg.schedule)
    seeds = run_seeds(cfg.runner.seed, runs)
    env_seeds, agent_rngs = run_streams(seeds)
    env = make_env(cfg.env, runs)
    try:
        agent = make_agent(cfg, env, agent_rngs)
    except Exception:
        env.close()
        raise
    return Built(env, agent, schedule, seeds, env_seeds)


def make_agent(cfg: RLLabConfig, env, rngs: list) -> Any:
    return registry.agents.load(cfg.agent.name)(
        config=cfg.agent,
        observation_space=env.single_observation_space,
        action_space=env.single_action_space,
        num_runs=len(rngs),
        rngs=rngs,
        env_config=cfg.env,
    )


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

    result: Any  # RunResult of training
    curve: Any  # per-episode aggregate (pandas DataFrame)
    summary: dict[str, float]
    output_dir: Path
    plot_path: Path
    curves_path: Path
    parent_run_id: str | None
    child_run_ids: list[str]
    eval_result: Any = None  # RunResult of greedy evaluation, if any
    agent_paths: list[Path] = dataclasses.field(default_factory=list)
    value_slice_path: Path | None = None


def _value_slice(cfg: RLLabConfig, built: Built, output_dir: Path) -> Path | None:
    from rl_lab import aggregate

    if not cfg.runner.value_slice or type(built.agent).q_values is Agent.q_values:
        return None
    index = cfg.runner.value_slice_index
    if index is None:
        index = getattr(cfg.env, "angle_index", None) or 0
    bounds = getattr(cfg.env, "bounds", None)
    space = built.env.single_observation_space
    if bounds is not None and index < len(bounds):
        low, high = bounds[index]
    else:
        low, high = float(space.low.flat[index]), float(space.high.flat[index])
        if not (np.isfinite(low) and np.isfinite(high)):
            return None
    names = getattr(cfg.env, "observation_names", ())
    grid, v_RN = aggregate.value_slice(built.agent, n_dims=int(np.prod(space.shape)), index=index, low=low, high=high)
    return aggregate.plot_value_slice(
        grid, v_RN, output_dir / "value_slice.png",
        xlabel=f"{names[index] if index < len(names) else f'observation[{index}]'} (other components 0)",
        title=f"{cfg.agent.name} on {cfg.env.name}: value-function slice, {cfg.runner.runs} runs",
    )


def _hold_lock(directory: Path):
    """An exclusive lock on ``directory/.rl_lab.lock`` held while the experiment runs."""
    import fcntl

    handle = open(directory / ".rl_lab.lock", "a")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise ConfigError(f"another rl-lab process is running the experiment in {directory}") from None
    return handle


def _is_running(directory: Path) -> bool:
    import fcntl

    path = directory / ".rl_lab.lock"
    if not path.exists():
        return False
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
    return False


@contextlib.contextmanager
def _stop_on_signals(runner: Runner):
    """SIGTERM (schedulers, SLURM preemption) and SIGINT (Ctrl-C) stop the loop at the
    next step boundary, after a checkpoint; a second SIGINT interrupts at once."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if signum == signal.SIGINT and runner.stop_requested is not None:
            raise KeyboardInterrupt
        runner.stop_requested = signum

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def find_resume(cfg: RLLabConfig, resolved: dict, identity: str, tracker) -> dict | None:
    """The checkpoint this experiment continues from, per ``runner.resume``.

    ``never``: none. A path (a run's output dir or its checkpoint file) or an
    MLflow parent run id: that one, refused if its config differs (the keys
    are listed). ``auto``: the newest unfinished MLflow parent run with the
    same config identity whose checkpoint exists and whose process is gone.
    """
    from rl_lab import checkpoint as ckpt

    mode = cfg.runner.resume
    if mode == "never":
        return None
    if mode == "auto":
        for directory in tracker.unfinished_output_dirs(identity):
            directory = Path(directory)
            if (directory / ckpt.NAME).exists() or (directory / ckpt.PREVIOUS).exists():
                if not _is_running(directory):
                    payload = ckpt.load_latest(directory)
                    return {"output_dir": directory, "payload": payload}
        return None
    path = Path(mode).expanduser()
    if not path.exists():
        directory = tracker.output_dir_of(mode)
        if directory is None:
            raise ConfigError(f"runner.resume={mode} is neither a checkpoint path nor an MLflow run id in {cfg.tracking.uri}")
        path = Path(directory)
    directory = path.parent if path.is_file() else path
    payload = ckpt.load_file(path) if path.is_file() else ckpt.load_latest(directory)
    if payload["config_hash"] != identity:
        diff = ckpt.config_diff(payload["config"], resolved)
        diff = [d for d in diff if not d.split(":")[0].startswith(("runner.progress", "runner.threads", "runner.resume",
                                                                  "runner.checkpoint_every", "runner.checkpoint_interval_s", "runner.log_every", "agent.workers",
                                                                  "tracking.uri", "tracking.run_name", "tracking.artifact"))]
        raise ConfigError(
            f"runner.resume={mode}: the config differs from the checkpoint's ({'; '.join(diff)}); MLflow params "
            f"cannot change, so resume with the same config or pass runner.resume=never to start a new experiment"
        )
    if _is_running(directory):
        raise ConfigError(f"runner.resume={mode}: another rl-lab process is still running it")
    return {"output_dir": directory, "payload": payload}


def run_experiment(
    cfg: RLLabConfig,
    *,
    output_dir: str | Path,
    resolved: dict[str, Any],
    overrides: list[str] | None = None,
    extra_tags: dict[str, str] | None = None,
) -> Report:
    """Build, train, evaluate greedily, save, aggregate, plot and log one experiment.

    Everything that can reject the config (registries, agent/env construction)
    runs before the MLflow runs are created, so bad input leaves no run.
    """
    import yaml

    from rl_lab import aggregate
    from rl_lab.saving import save_agents
    from rl_lab.tracking import flatten, git_commit, make_tracker

    from rl_lab import checkpoint as ckpt

    built = build(cfg)
    rc = cfg.runner
    try:
        tracker = make_tracker(cfg.tracking, rc.log_every)
        identity = ckpt.config_hash(resolved)
        resume = find_resume(cfg, resolved, identity, tracker)
    except Exception:
        built.env.close()
        raise
    # a resumed experiment keeps its first home: outputs, checkpoints, MLflow runs
    output_dir = Path(resume["output_dir"] if resume else output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    alive = _hold_lock(output_dir)  # tells a later auto-resume that this experiment is running

    resumable = hasattr(built.env, "get_state") and hasattr(built.env, "set_state")
    if not resumable and (rc.checkpoint_every or rc.checkpoint_interval_s or rc.resume not in ("auto", "never")):
        log.warning("env %r has no get_state()/set_state(): no checkpoints, so this experiment cannot resume",
                    cfg.env.name)

    def save_checkpoint() -> str | None:
        if not resumable:
            return None
        # no flush here: a resume skips whatever MLflow already has, so checkpoints stay cheap
        return str(ckpt.save(output_dir, {
            "config_hash": identity, "config": resolved, "runner": runner.checkpoint_state(),
            "mlflow": {"parent": tracker.parent_run_id, "children": list(tracker.run_ids)},
        }))

    periodic = None
    if rc.eval_every > 0:
        from rl_lab.periodic import PeriodicEval

        periodic = PeriodicEval(
            agent=built.agent,
            # greedy evaluation draws no randomness; these generators are never used
            make_eval_agent=lambda: make_agent(cfg, built.env, [np.random.default_rng(0) for _ in range(rc.runs)]),
            make_env=lambda: make_env(cfg.env, rc.runs),
            seeds=built.seeds, every=rc.eval_every, episodes=rc.eval_every_episodes, total_episodes=rc.episodes,
            on_check=lambda check, count, returns_RM: tracker.log_check(count, returns_RM),
            stop_at=rc.stop_learning_at, epsilon=rc.eval_epsilon,
        )
    runner = Runner(
        env=built.env,
        agent=built.agent,
        schedule=built.schedule,
        episodes=rc.episodes,
        seeds=built.seeds,
        env_seeds=built.env_seeds,
        progress=rc.progress,
        checkpoint=save_checkpoint,
        checkpoint_every=rc.checkpoint_every,
        checkpoint_interval_s=rc.checkpoint_interval_s,
        on_divergence=rc.on_divergence,
        periodic=periodic,
    )
    runner.on_episodes = tracker.log_episodes
    run_name = cfg.tracking.run_name or f"{cfg.env.name}-{cfg.agent.name}-{cfg.schedule.name}"
    tags = {
        "rl_lab.env": cfg.env.name,
        "rl_lab.agent": cfg.agent.name,
        "rl_lab.schedule": cfg.schedule.name,
        "rl_lab.runs": str(rc.runs),
        "rl_lab.episodes": str(rc.episodes),
        "rl_lab.overrides": " ".join(overrides or []),
        "rl_lab.output_dir": str(output_dir.resolve()),
        "rl_lab.config_hash": identity,
        **(extra_tags or {}),
    }
    commit = git_commit(Path.cwd(), Path(__file__).resolve().parent)
    if commit:
        tags["mlflow.source.git.commit"] = commit
    config_path = output_dir / "config.yaml"
    config_path.write_text(yaml.safe_dump(resolved, sort_keys=False))
    try:
        if resume:
            runner.restore(resume["payload"]["runner"])
            tracker.resume(parent_run_id=resume["payload"]["mlflow"]["parent"],
                           run_ids=resume["payload"]["mlflow"]["children"], result_arrays=runner)
            log.info("resuming %s from its checkpoint at episode %d of the slowest run",
                     output_dir, int(runner.episodes_R.min()))
        else:
            tracker.start(
                params=flatten(resolved), tags=tags, run_name=run_name, seeds=built.seeds, result_arrays=runner
            )
        if tracker.parent_run_id:
            (output_dir / "mlflow_run_id").write_text(tracker.parent_run_id + "\n")
        with _stop_on_signals(runner):
            result = runner.run()
        # statistics over the runs that completed; a diverged run keeps its own
        # logged history (and FAILED status) but does not enter the averages
        ok = result.ok_R
        completed = dataclasses.replace(result, seeds=result.seeds[ok], returns_RE=result.returns_RE[ok],
                                        lengths_RE=result.lengths_RE[ok], epsilon_RE=result.epsilon_RE[ok])
        stats = dict(confidence=rc.ci, n_resamples=rc.bootstrap_resamples, seed=rc.seed)
        curve = aggregate.aggregate_curve(completed.returns_RE, **stats)
        threshold = rc.threshold if rc.threshold is not None else getattr(cfg.env, "reward_threshold", None)
        summary = aggregate.summarize(completed, final_episodes=rc.final_episodes, threshold=threshold, **stats)
        summary["runs_failed"] = float(len(result.failed))
        final_R = result.returns_RE[:, -rc.final_episodes :].mean(axis=1)
        child_summaries = [{"final_return_mean": float(v)} if ok[k] else {} for k, v in enumerate(final_R)]
        eval_result = None
        limit_field = getattr(cfg.env, "time_limit_field", None)
        time_limit = getattr(cfg.env, limit_field) if limit_field else None

        def report_eval(prefix: str, res) -> None:
            """Greedy evaluation ``res`` into the summary and the children: mean return with
            its CI and, for an env with a time limit, the fraction of starts that lasted the
            whole episode (issue 5's figure: balanced for max_steps)."""
            value_R = res.returns_RE.mean(axis=1)
            low, high = aggregate.bootstrap_ci(value_R[ok], method="BCa", **stats)
            summary.update({f"{prefix}_return_mean": float(value_R[ok].mean()),
                            f"{prefix}_return_ci_low": float(low[0]), f"{prefix}_return_ci_high": float(high[0])})
            per_run = {f"{prefix}_return_mean": value_R}
            if time_limit is not None:
                rate_R = (res.lengths_RE >= time_limit).mean(axis=1)
                summary[f"{prefix}_success_rate"] = float(rate_R[ok].mean())
                per_run[f"{prefix}_success_rate"] = rate_R
            for k, child in enumerate(child_summaries):
                if ok[k]:
                    child.update({name: float(v[k]) for name, v in per_run.items()})

        if rc.eval_episodes > 0:
            eval_result = evaluate(built.agent, make_env(cfg.env, rc.runs), episodes=rc.eval_episodes,
                                   env_seeds=eval_seeds(built.seeds), seeds=built.seeds)
            report_eval("eval", eval_result)
        saved_agent = built.agent
        if periodic is not None:
            best = make_agent(cfg, built.env, [np.random.default_rng(0) for _ in range(rc.runs)])
            best.load_state_dict(periodic.best_state())
            valid = np.isfinite(periodic.best_score_R) & ok
            if valid.any():
                low, high = aggregate.bootstrap_ci(periodic.best_score_R[valid], method="BCa", **stats)
                summary |= {"best_periodic_eval_mean": float(periodic.best_score_R[valid].mean()),
                            "best_periodic_eval_ci_low": float(low[0]), "best_periodic_eval_ci_high": float(high[0])}
            for k, child in enumerate(child_summaries):
                if ok[k] and np.isfinite(periodic.best_score_R[k]):
                    child["best_periodic_eval"] = float(periodic.best_score_R[k])
                    child["best_check_episode"] = float((periodic.best_check_R[k] + 1) * rc.eval_every)
                if rc.stop_learning_at is not None and periodic.frozen_R[k]:
                    child["stopped_learning_episode"] = float((periodic.frozen_check_R[k] + 1) * rc.eval_every)
            if rc.stop_learning_at is not None:
                summary["runs_stopped_learning"] = float(periodic.frozen_R[ok].sum())
            if rc.eval_episodes > 0:  # the best agents on the same fresh seeds as the final ones
                best_eval = evaluate(best, make_env(cfg.env, rc.runs), episodes=rc.eval_episodes,
                                     env_seeds=eval_seeds(built.seeds), seeds=built.seeds)
                report_eval("best_agent_eval", best_eval)
            if rc.keep_best:
                saved_agent = best
        artifacts = []
        agent_paths = []
        if rc.save_agents:
            agent_paths = save_agents(saved_agent, output_dir / "agents", agent_name=cfg.agent.name, seeds=built.seeds)
            artifacts += agent_paths
            if saved_agent is not built.agent:  # the final agents too, beside the best
                artifacts += save_agents(built.agent, output_dir / "agents_final", agent_name=cfg.agent.name,
                                         seeds=built.seeds)
        curves_path = output_dir / "curves.csv"
        aggregate.curves_frame(result).to_csv(curves_path, index=False)
        curve.to_csv(output_dir / "curve_aggregate.csv", index=False)
        plot_path = aggregate.plot_learning_curve(
            completed.returns_RE,
            curve,
            output_dir / "learning_curve.png",
            window=rc.window,
            confidence=rc.ci,
            title=f"{cfg.agent.name} on {cfg.env.name}: {rc.runs} runs x {rc.episodes} episodes",
        )
        value_slice_path = _value_slice(cfg, built, output_dir)
        artifacts += [curves_path, output_dir / "curve_aggregate.csv", plot_path, config_path]
        if value_slice_path is not None:
            artifacts.append(value_slice_path)
        tracker.finish(curve=curve, summary=summary, child_summaries=child_summaries, artifacts=artifacts,
                       output_dir=output_dir, failed=result.failed)
    except BaseException as exc:
        tracker.fail(exc)
        raise
    finally:
        alive.close()
    for name in (ckpt.NAME, ckpt.PREVIOUS):  # finished: the saved agents are what stays
        (output_dir / name).unlink(missing_ok=True)
    return Report(
        result=result,
        curve=curve,
        summary=summary,
        output_dir=output_dir,
        plot_path=plot_path,
        curves_path=curves_path,
        parent_run_id=tracker.parent_run_id,
        child_run_ids=list(tracker.run_ids),
        eval_result=eval_result,
        agent_paths=agent_paths,
        value_slice_path=value_slice_path,
    )
