"""What an experiment logs to MLflow: every metric and every tag, by name, with its meaning.

The documentation's reference (``<!-- reference: logged -->``, :mod:`tools.reference`) is this
module's tables, and ``tests/test_logged.py`` holds the tables to the store: every metric and
tag that real experiments log (with evaluation, periodic checks, a threshold, a sweep, a
comparison) is named here, and every name here is written somewhere in ``rl_lab/``.

A name ending in ``*`` is a family: ``return_*`` is ``return_mean``, ``return_std``,
``return_ci_low``, ``return_ci_high`` and ``return_iqm``.
"""

from __future__ import annotations

import fnmatch

# run: where it is logged (parent: the experiment's run; child: one per seed); step: what MLflow's step counts
PARENT_METRICS: dict[str, tuple[str, str]] = {
    "return_*": ("episode", "mean, std, CI and IQM over runs of the return at each episode all runs finished"),
    "return_*_by_step": ("env steps per run", "the same on a common env-step grid of `runner.curve_points` points "
                                              "(each run's last finished episode by then)"),
    "final_return_*": ("-", "each run's mean over its last `runner.final_episodes` episodes, then mean, CI (BCa), "
                            "IQM and std over runs; `final_return_mean` is the default `objective`"),
    "return_auc": ("-", "the mean return over all episodes of all runs (learning speed and level in one number)"),
    "episodes_to_threshold": ("-", "the first episode where the averaged curve's `runner.final_episodes`-average "
                                   "reached the env's threshold (absent if never)"),
    "steps_to_threshold": ("-", "the same in env steps per run, on the env-step grid (absent if never)"),
    "eval_return_*": ("-", "greedy evaluation of the final agents (`runner.eval_episodes` fresh episodes per run): "
                           "mean and CI over runs"),
    "eval_success_rate": ("-", "the fraction of evaluation episodes that lasted the env's whole time limit"),
    "periodic_eval_mean": ("episode", "periodic greedy checks (every `runner.eval_every` episodes of a run): "
                                      "the mean over runs"),
    "best_periodic_eval_*": ("-", "each run's best periodic check, then mean and CI over runs"),
    "best_agent_eval_*": ("-", "greedy evaluation of each run's kept best agent (`runner.keep_best`): mean, CI and "
                               "success rate over runs"),
    "runs_stopped_learning": ("-", "runs that `runner.stop_learning_at` froze"),
    "runs_failed": ("-", "runs stopped by a divergence (their history stays, FAILED; not averaged)"),
    "wall_time_s": ("-", "the training loop's wall time"),
    "env_steps": ("-", "env steps of all runs together"),
    "env_steps_per_s": ("-", "`env_steps` / `wall_time_s`"),
}
# the parent's one-number metrics (its summary; `objective=` picks one), not its per-episode curves
SUMMARY_METRICS: dict[str, tuple[str, str]] = {name: row for name, row in PARENT_METRICS.items() if row[0] == "-"}
CHILD_METRICS: dict[str, tuple[str, str]] = {
    "episode_return": ("episode", "the run's return in each episode"),
    "episode_length": ("episode", "its length in steps"),
    "epsilon": ("episode", "the exploration epsilon at the episode's last step (agents that use one)"),
    "episode_env_steps": ("episode", "the run's transitions when the episode ended (the x of a steps plot)"),
    "final_return_mean": ("-", "the run's mean over its last `runner.final_episodes` episodes"),
    "eval_return_mean": ("-", "its greedy evaluation's mean return"),
    "eval_success_rate": ("-", "its share of evaluation episodes that lasted the whole time limit"),
    "periodic_eval_return": ("episode", "its periodic greedy checks' mean return"),
    "best_periodic_eval": ("-", "its best periodic check"),
    "best_agent_eval_*": ("-", "the greedy evaluation of its kept best agent: mean return and success rate"),
    "best_check_episode": ("-", "the episode of that check (its agent is the one kept, `runner.keep_best`)"),
    "stopped_learning_episode": ("-", "the episode at which `runner.stop_learning_at` froze it (absent if never)"),
}
TAGS: dict[str, str] = {
    "rl_lab.env": "the env config option (`env=...`)",
    "rl_lab.env_id": "the env's id (a Gymnasium id for env=gym): the task rl-lab-compare groups by",
    "rl_lab.agent": "the agent (`agent=...`)",
    "rl_lab.schedule": "the epsilon schedule (`schedule=...`)",
    "rl_lab.runs": "`runner.runs`",
    "rl_lab.episodes": "`runner.episodes` (None under a step budget)",
    "rl_lab.steps": "`runner.steps` (None under an episode budget)",
    "rl_lab.shards": "the processes the runs trained in (`runner.shards`, auto resolved)",
    "rl_lab.threads": "torch threads per process, as the CLI set them",
    "rl_lab.overrides": "the command line's Hydra overrides",
    "rl_lab.output_dir": "the run's output directory (curves.csv, agents/, checkpoints)",
    "rl_lab.config_hash": "the identity of the config: an unfinished run with the same one is resumed",
    "rl_lab.sweep_dir": "a multirun's sweep directory: `rl-lab-compare sweep=<it>` compares its jobs",
    "rl_lab.job_num": "the job's number in its multirun",
    "rl_lab.resumed": "on a resumed experiment: the episode its children's logged history reached",
    "rl_lab.run_index": "a child run's index k (seed `runner.seed` + k)",
    "rl_lab.seed": "a child run's seed",
    "rl_lab.error": "why a run or the experiment failed",
    "rl_lab.failed_runs": "the indices of the runs stopped by a divergence",
    "rl_lab.pruned": "true on a trial the Optuna sweeper pruned",
    "rl_lab.pruned_at": "the step it was pruned at",
    "rl_lab.mode": "compare on rl-lab-compare's own run (compare runs are not experiments)",
    "rl_lab.compared": "the parent runs a comparison read",
    "rl_lab.compare_args": "rl-lab-compare's arguments",
}


def describes(table: dict, name: str) -> bool:
    """Whether ``name`` is in ``table``, itself or by a family's pattern."""
    return name in table or any(fnmatch.fnmatchcase(name, pattern) for pattern in table if "*" in pattern)
