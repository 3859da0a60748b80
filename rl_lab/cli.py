"""The ``rl-lab`` command: a Hydra app composing env, agent and schedule.

    rl-lab env=cartpole agent=tabular_q schedule=linear runner.runs=20
    rl-lab --cfg job agent=tabular_q schedule.end=0.05
    rl-lab -m runner.seed=0,100 schedule.horizon=20000,40000
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback as HydraCallback
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf
from threadpoolctl import threadpool_limits

from rl_lab.agents.base import DivergenceError
from rl_lab.callbacks.pruning import Pruned
from rl_lab.checkpoint import CheckpointError
from rl_lab.runner import Interrupted
from rl_lab.config import ConfigError, apply_typed_budget, register_configs, to_object
from rl_lab import registry
from rl_lab.registry import PluginLoadError, RegistryError

log = logging.getLogger("rl_lab")

register_configs()  # hydra/sweeper=optuna: Hydra finds it by scanning the hydra_plugins namespace


class OutputDirCheck(HydraCallback):
    """A Hydra callback (``hydra.callbacks`` in conf/config.yaml and conf/evaluate.yaml): the
    output folder is made before Hydra makes it, so that one it cannot make or write is one
    line naming the key, not Hydra's traceback from inside its job runner."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        check_output_dir("hydra.run.dir", config.hydra.run.dir)

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        check_output_dir("hydra.sweep.dir", config.hydra.sweep.dir)


def check_output_dir(key: str, path: str) -> None:
    """Make ``path`` (and its parents) and check it is writable; else exit 2 with one line."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        problem = None if os.access(path, os.W_OK | os.X_OK) else "it is not writable"
    except OSError as exc:
        problem = f"it cannot be made: {exc.strerror or exc}"
    if problem is not None:
        print(f"{Path(sys.argv[0]).name}: error: {key}={path}: {problem}; choose a folder you can write "
              f"(e.g. {key}=outputs/mine)", file=sys.stderr)
        sys.exit(2)


def job_threads(requested: int | None) -> int:
    """Threads for this job: as asked, else the cores shared among parallel jobs.

    Parallel launchers (joblib ``n_jobs``) run several jobs at once; each one
    using every core would oversubscribe the machine.
    """
    if requested is not None:
        return requested
    n_jobs = 1
    try:
        n_jobs = int(HydraConfig.get().launcher.get("n_jobs", 1) or 1)
    except Exception:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(n_jobs, 1)) if n_jobs > 0 else 1


def _hydra_context() -> tuple[Path, list[str], dict[str, str], object]:
    """Output dir, override strings, sweep tags and a search trial's reporter (or None) of the
    current Hydra job."""
    hc = HydraConfig.get()
    tags, reporter = {}, None
    if hc.mode == RunMode.MULTIRUN:
        tags = {"rl_lab.sweep_dir": str(Path(hc.sweep.dir).resolve()), "rl_lab.job_num": str(hc.job.num)}
        # an Optuna trial (hydra/sweeper=optuna): the sweeper sets hydra.job.env_set per job
        from hydra_plugins.rl_lab_optuna_sweeper.trial import reporter_from_env, trial_tags

        env_set = hc.job.get("env_set") or {}
        tags |= trial_tags(env_set)
        reporter = reporter_from_env(env_set)  # None unless the sweeper prunes
    return Path(hc.runtime.output_dir), list(hc.overrides.task), tags, reporter


def objective_value(summary: dict, name: str) -> float:
    """The summary metric a sweeper optimises (``objective=``); a missing one is a config error."""
    if name not in summary:
        raise ConfigError(f"objective={name}: this experiment has no such summary metric; it has: "
                          + ", ".join(sorted(summary)))
    return float(summary[name])


def format_summary(report, cfg) -> str:
    s, rc = report.summary, cfg.runner
    budget = f"{rc.episodes} episodes" if rc.episodes is not None else f"{rc.steps} env steps"
    final = min(rc.final_episodes, rc.episodes or rc.final_episodes)
    lines = [
        "",
        f"rl-lab: {cfg.agent.name} on {cfg.env.label()}, {rc.runs} runs x {budget}",
        f"  final return (mean of each run's last {final} episodes): "
        f"{s['final_return_mean']:.1f}  [{rc.ci:.0%} CI {s['final_return_ci_low']:.1f}, "
        f"{s['final_return_ci_high']:.1f}], IQM {s['final_return_iqm']:.1f}",
        f"  wall time {s['wall_time_s']:.1f} s, {s['env_steps']:.0f} env steps ({s['env_steps_per_s']:.0f}/s)",
    ]
    lines += [f"  {note}" for note in report.notes]
    if report.result.failed:
        lines.append(f"  {len(report.result.failed)} run(s) stopped, not averaged: " + "; ".join(report.result.failed.values()))
    if not getattr(registry.agents.load(cfg.agent.name), "uses_epsilon", True):
        lines.append(f"  schedule={cfg.schedule.name}: not used ({cfg.agent.name} explores through its policy; "
                     "curves.csv records no epsilon)")
    if "episodes_to_threshold" in s:
        lines.append(f"  the {final}-episode average of the mean first reached the threshold at episode {s['episodes_to_threshold']:.0f}"
                     + (f" ({s['steps_to_threshold']:.0f} env steps per run)" if "steps_to_threshold" in s else ""))
    if "eval_return_mean" in s:
        lines.append(
            f"  greedy evaluation ({cfg.runner.eval_episodes} episodes per run, epsilon 0, fresh seeds): "
            f"{s['eval_return_mean']:.1f}  [{cfg.runner.ci:.0%} CI {s['eval_return_ci_low']:.1f}, "
            f"{s['eval_return_ci_high']:.1f}]"
            + (f", {s['eval_success_rate']:.1%} of starts lasted the whole episode" if "eval_success_rate" in s else "")
        )
    kind = "greedy" if cfg.runner.eval_epsilon == 0 else f"epsilon {cfg.runner.eval_epsilon:g}"
    if "best_periodic_eval_mean" in s:
        lines.append(
            f"  periodic {kind} evaluation every {cfg.runner.eval_every} episodes: best per run, averaged "
            f"{s['best_periodic_eval_mean']:.1f}  [CI {s['best_periodic_eval_ci_low']:.1f}, {s['best_periodic_eval_ci_high']:.1f}]"
        )
    if "runs_stopped_learning" in s:
        lines.append(f"  {s['runs_stopped_learning']:.0f} of {cfg.runner.runs} runs stopped learning at a check "
                     f"({kind}) >= {cfg.runner.stop_learning_at:g} (runner.stop_learning_at)")
    if "best_agent_eval_return_mean" in s:
        lines.append(
            f"  best agents on the final evaluation's seeds: {s['best_agent_eval_return_mean']:.1f}  "
            f"[CI {s['best_agent_eval_return_ci_low']:.1f}, {s['best_agent_eval_return_ci_high']:.1f}]"
            + (f", {s['best_agent_eval_success_rate']:.1%} of starts lasted the whole episode"
               if "best_agent_eval_success_rate" in s else "")
            + ("  (saved as agents/; final agents in agents_final/)" if cfg.runner.keep_best else "")
        )
    lines += [f"  plot:   {report.plot_path}", f"  curves: {report.curves_path}"]
    if report.value_slice_path is not None:
        lines.append(f"  value slice: {report.value_slice_path}")
    if report.agent_paths:
        lines.append(f"  agents: {report.agent_paths[0].parent}/ (evaluate: rl-lab-evaluate evaluate.source={report.output_dir})")
    if report.parent_run_id:
        lines += mlflow_lines(cfg.tracking, report)
    return "\n".join(lines)


def mlflow_lines(tracking, report) -> list[str]:
    """Where the runs are, the UI link that opens their table, and any writes still to send."""
    from rl_lab.outbox import redact
    from rl_lab.mlflow_store import SERVER_SCHEMES
    from rl_lab.tracking import runs_table_url

    uri = redact(tracking.uri)  # a summary is pasted into chats and issues: no passwords
    lines = [f"  MLflow: experiment {tracking.experiment!r}, parent run {report.parent_run_id} ({uri})"]
    if uri.startswith(SERVER_SCHEMES):
        lines.append(f"  runs table: {runs_table_url(uri, report.experiment_id)}")
    else:  # a store without a server: the UI is one command away, on MLflow's default port
        lines.append(f"  open it: mlflow ui --backend-store-uri {uri}")
        lines.append(f"    then: {runs_table_url('http://127.0.0.1:5000', report.experiment_id)}")
    if report.tracking_pending is not None:
        lines.append(f"  NOT ALL IN MLFLOW: the server did not answer by the end; the rest is in {report.tracking_pending}"
                     f" (send it: rl-lab-sync {report.tracking_pending.parent})")
    return lines


def thread_cap(agent_class: type) -> int | None:
    """The agent's ``max_threads``; one thread for an agent that does not say (a plugin's own
    class included), the safe default of :class:`rl_lab.agents.base.Agent`."""
    return getattr(agent_class, "max_threads", 1)


def limit_threads(requested: int | None, cap: int | None = None) -> int:
    """Sizes the thread pools of this job's numerical libraries; returns the count.

    ``cap``: the most threads the agent puts to use (its class's ``max_threads``; None: no
    cap), applied when ``runner.threads`` is not set. Libraries loaded later (torch,
    when a DQN agent is built) size their pools from the environment; a user's
    own OMP_NUM_THREADS wins unless ``runner.threads`` is set.
    """
    threads = job_threads(requested)
    # the cores before the cap: agents that use them as processes (agent.workers) read it
    os.environ["RL_LAB_JOB_CORES"] = str(threads)  # rl_lab.batched.workers.JOB_CORES_ENV (not imported: torch)
    if requested is None and cap is not None:
        threads = min(threads, cap)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        if requested is not None or var not in os.environ:
            os.environ[var] = str(threads)
    threadpool_limits(threads)  # those already loaded (numpy's BLAS)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    return threads


def keep_freed_memory() -> bool:
    """Lets glibc's malloc keep large freed blocks for reuse instead of unmapping them.

    Above its mmap threshold (128 KiB, raised dynamically up to 32 MiB) glibc maps
    each large block afresh and unmaps it on free, so a tensor of a few MB that a
    training step allocates and frees again page-faults on every first touch:
    mallopt(3) M_MMAP_THRESHOLD and M_TRIM_THRESHOLD keep them on the heap.
    It changes no number. A C library without mallopt (musl, macOS) is left as it is.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # <malloc.h>
    return bool(mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(mallopt(M_TRIM_THRESHOLD, 1 << 31))


def main() -> Any:
    """``rl-lab``: refuses an override of a setting that a schedule now holds in one line
    naming the new key (Hydra would only say the key is unknown), then runs :func:`run`."""
    from rl_lab.config import renamed_keys

    gone = renamed_keys([a for a in sys.argv[1:] if "=" in a and not a.startswith("-")])
    if gone:
        print(f"rl-lab: error: {gone[0]}", file=sys.stderr)
        sys.exit(2)
    return run()


@hydra.main(version_base="1.3", config_path="pkg://rl_lab.conf", config_name="config")
def run(cfg: DictConfig) -> float:
    """Run one experiment; returns its summary metric ``objective`` (for sweepers)."""
    try:
        output_dir, overrides, tags, reporter = _hydra_context()
        apply_typed_budget(cfg, overrides)
        cfg_obj = to_object(cfg)
        cap = thread_cap(registry.agents.load(cfg_obj.agent.name))
        tags["rl_lab.threads"] = str(limit_threads(cfg_obj.runner.threads, cap))
        keep_freed_memory()
        # imported once the config is valid, not at the top: `rl-lab --help` and config errors
        # stay fast (scipy, pandas, matplotlib)
        from rl_lab.experiment import run_experiment

        report = run_experiment(cfg_obj, output_dir=output_dir, resolved=OmegaConf.to_container(cfg, resolve=True),
                                overrides=overrides, extra_tags=tags, reporter=reporter)
    except (ConfigError, RegistryError, PluginLoadError, CheckpointError) as exc:
        # bad input or a broken plugin: one clear line, non-zero exit, no traceback
        print(f"rl-lab: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except DivergenceError as exc:  # the runs are marked FAILED in MLflow with their history
        print(f"rl-lab: diverged: {exc}", file=sys.stderr)
        sys.exit(1)
    except Interrupted as exc:  # checkpointed; the MLflow runs are KILLED and a re-run resumes
        print(f"rl-lab: {exc}. Re-run the same command to resume.", file=sys.stderr)
        sys.exit(128 + exc.signum)
    except Pruned as exc:  # the MLflow runs are KILLED, tagged rl_lab.pruned; the sweeper tells Optuna PRUNED
        print(f"rl-lab: optuna {exc}; its runs end KILLED (tag rl_lab.pruned)", file=sys.stderr)
        raise
    print(format_summary(report, cfg_obj))
    try:
        return objective_value(report.summary, cfg_obj.objective)
    except ConfigError as exc:  # the experiment is done and logged; only the sweeper's number is missing
        print(f"rl-lab: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
