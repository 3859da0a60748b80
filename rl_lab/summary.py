"""An experiment's summary: the parent run's metrics and each child run's.

Statistics are over the runs that completed: a run stopped by a divergence
keeps its own logged history (and FAILED status) but does not enter the
averages. Confidence intervals are bootstrap intervals over runs
(:func:`rl_lab.aggregate.bootstrap_ci`, BCa, seeded by ``runner.seed``).
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from rl_lab import aggregate
from rl_lab.config import RunnerConfig
from rl_lab.runner import RunResult


class Summary:
    """Summary metrics of one experiment (``metrics``: the parent run's; ``children``:
    one dict per run, empty for a run that failed), built up phase by phase."""

    def __init__(self, result: RunResult, *, runner: RunnerConfig, threshold: Optional[float]):
        self.ok_R = result.ok_R
        self.stats = dict(confidence=runner.ci, n_resamples=runner.bootstrap_resamples, seed=runner.seed)
        self.completed = result.completed()
        # per episode (those every run finished) and on the common env-step grid
        self.curve = aggregate.aggregate_curve(aggregate.common_episodes(self.completed), **self.stats)
        self.curve_by_step = aggregate.aggregate_steps_curve(self.completed, points=runner.curve_points, **self.stats)
        grid_G = self.curve_by_step["env_step"].to_numpy()
        self.metrics = aggregate.summarize(self.completed, final_episodes=runner.final_episodes,
                                           threshold=threshold, grid_G=grid_G, **self.stats)
        self.metrics["runs_failed"] = float(len(result.failed))
        final_R = result.last_means(runner.final_episodes)
        self.children: list[dict[str, float]] = [{"final_return_mean": float(v)} if self.ok_R[k] else {}
                                                 for k, v in enumerate(final_R)]

    def _ci(self, value_R: np.ndarray) -> tuple[float, float]:
        low, high = aggregate.bootstrap_ci(value_R, method="BCa", **self.stats)
        return float(low[0]), float(high[0])

    def _per_run(self, per_run: dict[str, np.ndarray], valid_R: np.ndarray) -> None:
        for k, child in enumerate(self.children):
            if valid_R[k]:
                child.update({name: float(v[k]) for name, v in per_run.items()})

    def add_evaluation(self, prefix: str, result: RunResult, time_limit: Optional[int]) -> None:
        """Greedy evaluation ``result``: mean return with its CI and, for an env with a time
        limit, the fraction of starts that lasted the whole episode (``<prefix>_success_rate``)."""
        ok = self.ok_R
        value_R = result.returns_RE.mean(axis=1)
        low, high = self._ci(value_R[ok])
        self.metrics.update({f"{prefix}_return_mean": float(value_R[ok].mean()),
                             f"{prefix}_return_ci_low": low, f"{prefix}_return_ci_high": high})
        per_run = {f"{prefix}_return_mean": value_R}
        if time_limit is not None:
            rate_R = (result.lengths_RE >= time_limit).mean(axis=1)
            self.metrics[f"{prefix}_success_rate"] = float(rate_R[ok].mean())
            per_run[f"{prefix}_success_rate"] = rate_R
        self._per_run(per_run, ok)

    def add_periodic(self, periodic: Any, runner: RunnerConfig) -> None:
        """Periodic checks (:class:`rl_lab.callbacks.evaluation.EvalCallback`): each run's best
        score and where it was, and which runs stopped learning (``runner.stop_learning_at``)."""
        best_R = periodic.best_score_R
        valid_R = np.isfinite(best_R) & self.ok_R
        if valid_R.any():
            low, high = self._ci(best_R[valid_R])
            self.metrics |= {"best_periodic_eval_mean": float(best_R[valid_R].mean()),
                             "best_periodic_eval_ci_low": low, "best_periodic_eval_ci_high": high}
        self._per_run({"best_periodic_eval": best_R,
                       "best_check_episode": (periodic.best_check_R + 1.0) * runner.eval_every}, valid_R)
        if runner.stop_learning_at is not None:
            stopped_R = periodic.frozen_R
            self._per_run({"stopped_learning_episode": (periodic.frozen_check_R + 1.0) * runner.eval_every},
                          stopped_R)
            self.metrics["runs_stopped_learning"] = float(stopped_R[self.ok_R].sum())
