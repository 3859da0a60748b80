"""One experiment, in four phases: set up -> fit (train) -> evaluate and select -> report.

:func:`run_experiment` reads top to bottom::

    setup = set_up(cfg, ...)                     # env, agent, schedule, tracker, resume, run lock
    trained = fit(setup, tags)                   # MLflow runs, the runner and its callbacks
    selected = evaluate_and_select(setup, trained)   # greedy evaluation, best agents, summary
    return report(setup, trained, selected)      # agents, CSVs, plots, MLflow artifacts

Everything that can reject the config (registries, agent/env construction,
callbacks, the resume lookup) runs in :func:`set_up`, before any MLflow run
is created, so bad input leaves no run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import gymnasium
import numpy as np
import yaml

from rl_lab import checkpoint as ckpt
from rl_lab import registry
from rl_lab.agents.base import Agent
from rl_lab.callbacks.base import Callback, instantiate_callbacks
from rl_lab.callbacks.checkpoint import CheckpointCallback
from rl_lab.callbacks.evaluation import EvalCallback
from rl_lab.callbacks.progress import progress_callback
from rl_lab.callbacks.pruning import Pruned, PruningCallback
from rl_lab.callbacks.tracking import TrackingCallback
from rl_lab.config import ConfigError, RLLabConfig
from rl_lab.resume import Resume, RunLock, find_resume
from rl_lab.runner import (Runner, RunResult, ctrl_c_interrupts, evaluate, sigterm_deferred, sigterm_interrupts,
                           stop_on_signals)
from rl_lab.saving import save_agents
from rl_lab.schedules import make_schedule
from rl_lab.seeding import eval_seeds, run_seeds, run_streams, sub_env_seeds
from rl_lab.shards import ShardedRunner, shard_count, sharded
from rl_lab.tracking import flatten, git_commit, make_tracker

if TYPE_CHECKING:  # imported where it is used, after training (scipy, pandas)
    from rl_lab.summary import Summary

log = logging.getLogger(__name__)


# ----------------------------------------------------------------- building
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


def time_limit(env_cfg: Any) -> Optional[int]:
    """The env's episode time limit, if it has one (for env=gym: the spec's unless set)."""
    return env_cfg.episode_limit()


def solved_return(cfg: RLLabConfig) -> Optional[float]:
    """``runner.threshold``, or the env's "solved" return (for env=gym: its spec's)."""
    return cfg.runner.threshold if cfg.runner.threshold is not None else cfg.env.solved_return()


def env_label(env_cfg: Any) -> str:
    """``cartpole``, ``dpoac``; the id for env=gym (``Acrobot-v1``)."""
    return env_cfg.label()


def space_kind(space: Any) -> str:
    """``"discrete"``, ``"box"`` or the space's class name in lower case (agents' ``action_spaces``)."""
    return type(space).__name__.lower()


def agents_for(kind: str, env_name: str) -> list[str]:
    """Registered agents that act in ``kind`` action spaces of env ``env_name`` (agents with
    ``only_envs``, such as lqr, control only those), for error messages."""
    out = []
    for name in registry.agents.names():
        try:
            cls = registry.agents.load(name)
        except Exception:  # noqa: BLE001 - a broken plugin does not hide the others
            continue
        only = getattr(cls, "only_envs", None)
        if kind in getattr(cls, "action_spaces", ("discrete",)) and (only is None or env_name in only):
            out.append(name)
    return out


def check_action_space(cfg: RLLabConfig, agent_cls: Any, space: Any) -> None:
    """One line naming both sides when the agent cannot act in the env's action space."""
    kinds = getattr(agent_cls, "action_spaces", ("discrete",))
    kind = space_kind(space)
    if kind in kinds:
        return
    fits = agents_for(kind, cfg.env.name)
    raise ConfigError(
        f"agent={cfg.agent.name} acts in {' and '.join(k.capitalize() for k in kinds)} action spaces, but "
        f"env={cfg.env.name} ({env_label(cfg.env)}) has {space}; "
        + (f"agents for {type(space).__name__} actions: {', '.join(fits)}" if fits else
           f"no registered agent acts in {type(space).__name__} spaces"))


def with_space_bounds(env_cfg: Any, space: Any) -> Any:
    """The env config with ``bounds`` from a finite Box observation space where it gives none
    (discretising and feature agents read ``env.bounds``); unchanged otherwise."""
    if getattr(env_cfg, "bounds", "absent") is not None or not isinstance(space, gymnasium.spaces.Box):
        return env_cfg
    low, high = (np.asarray(b, dtype=np.float64).reshape(-1) for b in (space.low, space.high))
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        return env_cfg
    return dataclasses.replace(env_cfg, bounds=[[float(a), float(b)] for a, b in zip(low, high)])


def make_env(env_cfg: Any, num_envs: int, render_mode: str | None = None):
    factory = registry.envs.load(env_cfg.name)
    return factory(env_cfg, num_envs) if render_mode is None else factory(env_cfg, num_envs, render_mode=render_mode)


def make_agent(cfg: RLLabConfig, env, rngs: list) -> Any:
    cls = registry.agents.load(cfg.agent.name)
    check_action_space(cfg, cls, env.single_action_space)
    # an agent that keeps per-env state (a policy agent's rollout) is told how many envs a run has
    extra = {"envs_per_run": cfg.runner.envs_per_run} if getattr(cls, "wants_envs_per_run", False) else {}
    return cls(
        config=cfg.agent,
        observation_space=env.single_observation_space,
        action_space=env.single_action_space,
        num_runs=len(rngs),
        rngs=rngs,
        env_config=with_space_bounds(cfg.env, env.single_observation_space),
        **extra,
    )


def make_eval_agent(cfg: RLLabConfig, env, runs: int) -> Any:
    """A second agent to load states into; greedy evaluation draws no randomness, so its
    generators are never used."""
    return make_agent(cfg, env, [np.random.default_rng(0) for _ in range(runs)])


def check_memory(cfg: RLLabConfig, runs: int) -> None:
    """Refuse an experiment whose arrays would not fit in free memory, before they are made
    (:mod:`rl_lab.resources`); the spaces come from one probe sub-env."""
    from rl_lab.resources import check_memory as check

    agent_cls = registry.agents.load(cfg.agent.name)
    probe = make_env(cfg.env, 1)
    try:
        space = probe.single_observation_space
        check_action_space(cfg, agent_cls, probe.single_action_space)
        check(dataclasses.replace(cfg, runner=dataclasses.replace(cfg.runner, runs=runs)), agent_cls, space,
              probe.single_action_space, with_space_bounds(cfg.env, space))
    finally:
        probe.close()


def build(cfg: RLLabConfig, *, runs: int | None = None) -> Built:
    """Env, agent and schedule for all runs; raises before anything is logged."""
    runs = cfg.runner.runs if runs is None else runs
    # load both factories first: an unknown name must fail before any construction
    registry.envs.load(cfg.env.name)
    registry.agents.load(cfg.agent.name)
    check_memory(cfg, runs)
    schedule = make_schedule(cfg.schedule)
    seeds = run_seeds(cfg.runner.seed, runs)
    _, agent_rngs = run_streams(seeds)
    env_seeds = sub_env_seeds(seeds, cfg.runner.envs_per_run)
    env = make_env(cfg.env, len(env_seeds))
    try:
        agent = make_agent(cfg, env, agent_rngs)
    except Exception:
        env.close()
        raise
    return Built(env, agent, schedule, seeds, env_seeds)


def train(built: Built, episodes: int, *, callbacks: tuple[Callback, ...] = ()) -> RunResult:
    """Train ``built`` for ``episodes`` episodes per run, untracked (tests, notebooks, plugins)."""
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=episodes,
                  seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks).run()


# ----------------------------------------------------------------- phase 1: set up
@dataclass
class Setup:
    """Everything the later phases share."""

    cfg: RLLabConfig
    resolved: dict[str, Any]  # the resolved config (MLflow params, config.yaml, the identity)
    built: Built
    tracker: Any  # rl_lab.tracking.MlflowTracker or NullTracker
    identity: str  # config hash: which experiments a resume may continue
    resume: Optional[Resume]
    output_dir: Path
    lock: RunLock
    user_callbacks: list[Callback]
    reporter: Any = None  # a search trial's intermediate values (rl_lab.callbacks.pruning), or None
    checkpoints: Optional[CheckpointCallback] = None  # None: the env cannot snapshot itself


def with_shard_count(cfg: RLLabConfig) -> RLLabConfig:
    """The config with ``runner.shards`` as a number (``null``: auto, see :func:`rl_lab.shards.shard_count`)."""
    cores = None
    if cfg.runner.shards is None:  # only auto needs the job's cores (torch's count outside the CLI)
        from rl_lab.batched.workers import job_cores

        cores = job_cores()
    shards, why = shard_count(cfg, cores)
    if shards > 1 or cfg.runner.shards is None:
        log.info("runner.shards=%d (%s)", shards, why)
    return dataclasses.replace(cfg, runner=dataclasses.replace(cfg.runner, shards=shards))


def set_up(cfg: RLLabConfig, *, output_dir: Path, resolved: dict[str, Any], reporter: Any = None) -> Setup:
    """Build everything and find the checkpoint to resume; takes the run lock."""
    cfg = with_shard_count(cfg)
    built = build(cfg)
    tracker = None
    try:
        user_callbacks = instantiate_callbacks(cfg.runner.callbacks)
        tracker = make_tracker(cfg.tracking, cfg.runner.log_every)
        identity = ckpt.config_hash(resolved)
        resume = find_resume(cfg.runner.resume, resolved, identity, tracker, cfg.tracking.uri)
        # a resumed experiment keeps its first home: outputs, checkpoints, MLflow runs
        output_dir = resume.output_dir if resume else Path(output_dir)
        output_dir.mkdir(parents=True, exist_ok=True)
        lock = RunLock(output_dir)  # tells a later auto-resume that this experiment is running
    except Exception:
        built.env.close()
        if tracker is not None:
            tracker.close()  # its writer process, which created nothing yet
        raise
    setup = Setup(cfg, resolved, built, tracker, identity, resume, output_dir, lock, user_callbacks, reporter)
    setup.checkpoints = checkpoint_callback(setup)
    return setup


def experiment_tags(setup: Setup, overrides: list[str] | None, extra: dict[str, str] | None) -> dict[str, str]:
    cfg = setup.cfg
    tags = {
        "rl_lab.env": cfg.env.name,
        "rl_lab.env_id": env_label(cfg.env),
        "rl_lab.agent": cfg.agent.name,
        "rl_lab.schedule": cfg.schedule.name,
        "rl_lab.runs": str(cfg.runner.runs),
        "rl_lab.episodes": str(cfg.runner.episodes),
        "rl_lab.steps": str(cfg.runner.steps),
        "rl_lab.shards": str(cfg.runner.shards),  # the processes it trained in (runner.shards, auto resolved)
        "rl_lab.overrides": " ".join(overrides or []),
        "rl_lab.output_dir": str(setup.output_dir.resolve()),
        "rl_lab.config_hash": setup.identity,
        **(extra or {}),
    }
    commit = git_commit(Path.cwd(), Path(__file__).resolve().parent)
    if commit:
        tags["mlflow.source.git.commit"] = commit
    return tags


# ----------------------------------------------------------------- phase 2: fit (train)
@dataclass
class Trained:
    result: RunResult
    periodic: Optional[EvalCallback]  # the periodic checks, with each run's best agent


def make_callbacks(setup: Setup) -> tuple[list[Callback], Optional[EvalCallback]]:
    """Built-in callbacks in their order (MLflow, periodic checks, a search trial's pruning,
    progress), the user's, and the checkpoint last (it saves what the others did at the same
    episode end)."""
    cfg, built, rc = setup.cfg, setup.built, setup.cfg.runner
    pruning = None
    if setup.reporter is not None:
        pruning = PruningCallback(setup.reporter, every=rc.log_every, final_episodes=rc.final_episodes,
                                  uses_checks=rc.eval_every > 0)

    def on_check(check: int, count: int, returns_RM: np.ndarray) -> None:
        setup.tracker.log_check(count, returns_RM)  # logged first: a pruned trial keeps its last check
        if pruning is not None:
            pruning.on_check(check, count, returns_RM)

    periodic = periodic_callback(cfg, built, on_check)
    if sharded(cfg):  # the checks run in the shards (rl_lab.shards); no user callbacks there yet
        callbacks = [TrackingCallback(setup.tracker), pruning, progress_callback(rc.progress), setup.checkpoints]
    else:
        callbacks = [TrackingCallback(setup.tracker), periodic, pruning, progress_callback(rc.progress),
                     *setup.user_callbacks, setup.checkpoints]
    return [cb for cb in callbacks if cb is not None], periodic


def periodic_callback(cfg: RLLabConfig, built: Built, on_check: Any) -> Optional[EvalCallback]:
    """The periodic checks of ``built``'s runs (``runner.eval_every``; None when off), each
    complete check handed to ``on_check(check, episodes, returns_RM)``."""
    rc = cfg.runner
    if rc.eval_every == 0:
        return None
    return EvalCallback(
        agent=built.agent, make_eval_agent=lambda: make_eval_agent(cfg, built.env, rc.runs),
        make_env=lambda: make_env(cfg.env, rc.runs), play=evaluate, seeds=built.seeds, every=rc.eval_every,
        # a step budget's episode count is unknown; it is at most the steps (each episode >= 1 step)
        episodes=rc.eval_every_episodes, total_episodes=rc.episodes or rc.steps, stop_at=rc.stop_learning_at,
        epsilon=rc.eval_epsilon, on_check=on_check,
    )


def checkpoint_callback(setup: Setup) -> Optional[CheckpointCallback]:
    """Checkpoints, for an env that can snapshot itself (``get_state``/``set_state``)."""
    rc, env = setup.cfg.runner, setup.built.env
    if not (hasattr(env, "get_state") and hasattr(env, "set_state")):
        if rc.checkpoint_every or rc.checkpoint_interval_s or rc.resume not in ("auto", "never"):
            log.warning("env %r has no get_state()/set_state(): no checkpoints, so this experiment cannot resume",
                        env_label(setup.cfg.env))
        return None
    tracker = setup.tracker
    return CheckpointCallback(setup.output_dir, every=rc.checkpoint_every, interval_s=rc.checkpoint_interval_s,
                              at_end=True,  # a stop during the final evaluation resumes there, not in training
                              metadata=lambda: {"config_hash": setup.identity, "config": setup.resolved,
                                                "mlflow": {"parent": tracker.parent_run_id,
                                                           "children": list(tracker.run_ids)},
                                                # writes a server outage held back (rl_lab.outbox)
                                                "tracking_pending": tracker.pending_ops()})


def open_runs(setup: Setup, runner: Runner, tags: dict[str, str]) -> None:
    """MLflow: a new parent and children, or, resuming, the checkpoint's (the runner restored first)."""
    cfg, tracker = setup.cfg, setup.tracker
    if setup.resume:
        payload = setup.resume.payload
        runner.restore(payload["runner"])
        tracker.resume(parent_run_id=payload["mlflow"]["parent"], run_ids=payload["mlflow"]["children"],
                       result_arrays=runner, pending=payload.get("tracking_pending", []), output_dir=setup.output_dir)
        log.info("resuming %s from its checkpoint at episode %d of the slowest run",
                 setup.output_dir, int(runner.episodes_R.min()))
    else:
        run_name = cfg.tracking.run_name or f"{env_label(cfg.env)}-{cfg.agent.name}-{cfg.schedule.name}"
        tracker.start(params=flatten(setup.resolved), tags=tags, run_name=run_name, seeds=setup.built.seeds,
                      result_arrays=runner, output_dir=setup.output_dir)


def fit(setup: Setup, tags: dict[str, str]) -> Trained:
    """The training loop over all runs, logged to MLflow, stoppable by a signal."""
    built, rc = setup.built, setup.cfg.runner
    callbacks, periodic = make_callbacks(setup)
    args = dict(env=built.env, agent=built.agent, schedule=built.schedule, episodes=rc.episodes, steps=rc.steps,
                seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks, on_divergence=rc.on_divergence,
                logger=setup.tracker)
    if sharded(setup.cfg):  # the runs train in shard processes; this runner's arrays gather them
        runner = ShardedRunner(cfg=setup.cfg, periodic=periodic, build=build, make_periodic=periodic_callback, **args)
    else:
        runner = Runner(**args)
    (setup.output_dir / "config.yaml").write_text(yaml.safe_dump(setup.resolved, sort_keys=False))
    open_runs(setup, runner, tags)
    with stop_on_signals(runner):
        return Trained(runner.run(), periodic)


# ----------------------------------------------------------------- phase 3: evaluate and select
@dataclass
class Selected:
    summary: Summary
    eval_result: Optional[RunResult]  # greedy evaluation of the final agents
    saved_agent: Any  # what agents/ holds: each run's best agent (keep_best) or its final one


def evaluate_and_select(setup: Setup, trained: Trained) -> Selected:
    """Greedy evaluation of the final agents and, with periodic checks, of each run's best
    one, on the same fresh seeds; picks the agents to save."""
    from rl_lab.summary import Summary  # scipy and pandas: after training, not before its first step

    cfg, built, rc = setup.cfg, setup.built, setup.cfg.runner
    summary = Summary(trained.result, runner=rc, threshold=solved_return(cfg))
    limit = time_limit(cfg.env)

    def greedy(agent: Any) -> RunResult:
        return evaluate(agent, make_env(cfg.env, rc.runs), episodes=rc.eval_episodes,
                        env_seeds=eval_seeds(built.seeds), seeds=built.seeds)

    eval_result = greedy(built.agent) if rc.eval_episodes > 0 else None
    if eval_result is not None:
        summary.add_evaluation("eval", eval_result, limit)
    saved_agent = built.agent
    if trained.periodic is not None:
        best = make_eval_agent(cfg, built.env, rc.runs)
        best.load_state_dict(trained.periodic.best_state())
        summary.add_periodic(trained.periodic, rc)
        if rc.eval_episodes > 0:
            summary.add_evaluation("best_agent_eval", greedy(best), limit)
        if rc.keep_best:
            saved_agent = best
    return Selected(summary, eval_result, saved_agent)


# ----------------------------------------------------------------- phase 4: report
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
    experiment_id: str | None = None  # the MLflow experiment's id (for the UI link)
    tracking_pending: Path | None = None  # writes the tracking server never got (send: rl-lab-sync)
    notes: list[str] = dataclasses.field(default_factory=list)  # defaults the agent chose (Agent.notes)


def value_slice(cfg: RLLabConfig, built: Built, output_dir: Path) -> Path | None:
    """V(s) = max_a Q(s, a) along one observation component, the others at 0 (agents with Q values)."""
    if not cfg.runner.value_slice or type(built.agent).q_values is Agent.q_values:
        return None
    from rl_lab import aggregate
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
        title=f"{cfg.agent.name} on {env_label(cfg.env)}: value-function slice, {cfg.runner.runs} runs",
    )


def plot_x(runner: Any) -> str:
    """The learning curve's x axis: ``runner.plot_x``, or (auto) the budget's unit."""
    if runner.plot_x != "auto":
        return runner.plot_x
    return "episodes" if runner.episodes is not None else "steps"


def saved_agent_files(setup: Setup, selected: Selected) -> tuple[list[Path], list[Path]]:
    """Writes agents/ (the selected agents) and, when those are the best ones, agents_final/;
    returns (agents/ files, every file written)."""
    cfg, built = setup.cfg, setup.built
    if not cfg.runner.save_agents:
        return [], []
    paths = save_agents(selected.saved_agent, setup.output_dir / "agents", agent_name=cfg.agent.name, seeds=built.seeds)
    files = list(paths)
    if selected.saved_agent is not built.agent:  # the final agents too, beside the best
        files += save_agents(built.agent, setup.output_dir / "agents_final", agent_name=cfg.agent.name,
                             seeds=built.seeds)
    return paths, files


def report(setup: Setup, trained: Trained, selected: Selected) -> Report:
    """Agents, curves and plots on disk; summary, artifacts and final statuses in MLflow."""
    from rl_lab import aggregate  # pandas, scipy, matplotlib: only once training is done

    cfg, out, summary = setup.cfg, setup.output_dir, selected.summary
    agent_paths, artifacts = saved_agent_files(setup, selected)
    curves_path = out / "curves.csv"
    aggregate.curves_frame(trained.result).to_csv(curves_path, index=False)
    summary.curve.to_csv(out / "curve_aggregate.csv", index=False)
    rc = cfg.runner
    budget = f"{rc.episodes} episodes" if rc.episodes is not None else f"{rc.steps} env steps"
    plot_path = aggregate.plot_learning_curve(
        aggregate.common_episodes(summary.completed), summary.curve, out / "learning_curve.png", window=rc.window,
        confidence=rc.ci, title=f"{cfg.agent.name} on {env_label(cfg.env)}: {rc.runs} runs x {budget}",
        result=summary.completed, x=plot_x(rc), points=rc.curve_points, n_resamples=rc.bootstrap_resamples,
        seed=rc.seed,
    )
    slice_path = value_slice(cfg, setup.built, out)
    artifacts += [curves_path, out / "curve_aggregate.csv", plot_path, out / "config.yaml"]
    if slice_path is not None:
        artifacts.append(slice_path)
    setup.tracker.finish(curve=summary.curve, curve_by_step=summary.curve_by_step, summary=summary.metrics, child_summaries=summary.children,
                         artifacts=artifacts, output_dir=out, failed=trained.result.failed)
    return Report(result=trained.result, curve=summary.curve, summary=summary.metrics, output_dir=out,
                  plot_path=plot_path, curves_path=curves_path, parent_run_id=setup.tracker.parent_run_id,
                  child_run_ids=list(setup.tracker.run_ids), eval_result=selected.eval_result,
                  agent_paths=agent_paths, value_slice_path=slice_path, experiment_id=setup.tracker.experiment_id,
                  tracking_pending=setup.tracker.pending_path, notes=list(setup.built.agent.notes))


# ----------------------------------------------------------------- the experiment
@contextlib.contextmanager
def runs_marked_on_failure(tracker: Any):
    """An exception ends the MLflow runs FAILED (KILLED on a signal), keeping what they logged."""
    try:
        yield
    except BaseException as exc:
        tracker.fail(exc)
        raise


@contextlib.contextmanager
def checkpoint_removed_when_pruned(output_dir: Path):
    """A pruned trial is over, not paused: no checkpoint for a later command to resume."""
    try:
        yield
    except Pruned:
        ckpt.remove(output_dir)
        raise


def run_experiment(cfg: RLLabConfig, *, output_dir: str | Path, resolved: dict[str, Any],
                   overrides: list[str] | None = None, extra_tags: dict[str, str] | None = None,
                   reporter: Any = None) -> Report:
    """Set up, train, evaluate and select, report: one experiment of ``cfg.runner.runs`` runs.

    ``reporter``: a search trial's (``hydra.sweeper.pruner``), told intermediate values;
    when it prunes, :class:`~rl_lab.callbacks.pruning.Pruned` ends the experiment."""
    setup = set_up(cfg, output_dir=Path(output_dir), resolved=resolved, reporter=reporter)
    latest = setup.checkpoints.latest if setup.checkpoints is not None else lambda: None
    with setup.lock, runs_marked_on_failure(setup.tracker), checkpoint_removed_when_pruned(setup.output_dir), \
            sigterm_interrupts(latest):
        with ctrl_c_interrupts(latest):  # after training, a re-run continues from its end
            trained = fit(setup, experiment_tags(setup, overrides, extra_tags))
            selected = evaluate_and_select(setup, trained)
            with sigterm_deferred("the report"):  # it writes the final statuses: finished beats half-written
                result = report(setup, trained, selected)
    ckpt.remove(setup.output_dir)  # finished: the saved agents are what stays
    return result
