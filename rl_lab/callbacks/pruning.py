"""Stopping a hyperparameter trial early: intermediate values for a pruner.

A search (``hydra/sweeper=optuna`` with ``hydra.sweeper.pruner``) gives each
trial a ``reporter``: ``reporter.report(value, step)`` records an intermediate
value of the trial and answers whether the study's pruner would stop it
(Optuna's ``trial.report`` then ``trial.should_prune``). :class:`PruningCallback`
feeds it, at the same steps in every trial so that the pruner compares like
with like:

- with periodic checks (``runner.eval_every``), each check's mean return over
  the runs (the ``periodic_eval_mean`` MLflow metric), at step = the check's
  episode count;
- without, the mean over runs of each run's last ``runner.final_episodes``
  training returns (the running ``final_return_mean``), every
  ``runner.log_every`` episodes of the slowest run, at step = that count.

When the pruner says stop, the callback raises :class:`Pruned`; the experiment
ends its MLflow runs KILLED with an ``rl_lab.pruned`` tag, keeping what they
logged, and deletes its checkpoint (a pruned trial is over, not paused).
"""

from __future__ import annotations

from typing import Any, Optional, Protocol

import numpy as np

from rl_lab.callbacks.base import Callback
from rl_lab.stops import StoppedOnPurpose


class Reporter(Protocol):
    number: int  # the trial's number in its study

    def report(self, value: float, step: int) -> bool:
        """Record ``value`` at ``step``; True: the pruner would stop this trial."""


class Pruned(StoppedOnPurpose):
    """The search's pruner stopped this trial at ``step`` (its intermediate value ``value``)."""

    @property
    def tags(self) -> dict[str, str]:
        return {"rl_lab.pruned": "true", "rl_lab.pruned_at": str(self.step)}

    def __init__(self, trial: int, step: int, value: float):
        self.trial, self.step, self.value = trial, step, value
        super().__init__(f"trial {trial} pruned at episode {step} (intermediate value {value:g})")

    def __reduce__(self):  # joblib and submitit send a job's exception back pickled
        return (Pruned, (self.trial, self.step, self.value))


class PruningCallback(Callback):
    """Reports checks (or training means every ``every`` episodes) to ``reporter``; see the module."""

    def __init__(self, reporter: Reporter, *, every: int, final_episodes: int, uses_checks: bool):
        self.reporter = reporter
        self.every, self.final_episodes = int(every), int(final_episodes)
        self.uses_checks = uses_checks  # True: values come from on_check (periodic evaluation)
        self.reported_step = 0  # the last step reported (a resumed trial does not report twice)

    def on_check(self, check: int, count: int, returns_RM: np.ndarray) -> None:
        """A periodic check every live run has scored (EvalCallback's ``on_check``)."""
        mean_R = returns_RM.mean(axis=1)  # a failed run's row is NaN: left out, as periodic_eval_mean does
        finite = mean_R[np.isfinite(mean_R)]
        if finite.size:
            self._report(float(finite.mean()), int(count))

    def on_episodes(self, runner: Any, runs_K: np.ndarray, episodes_K: np.ndarray) -> None:
        if self.uses_checks:
            return
        ok_R = ~runner.failed_R
        if not ok_R.any():
            return
        done = int(runner.episodes_R[ok_R].min())
        step = (done // self.every) * self.every
        if step <= self.reported_step or step == 0:
            return
        low = max(0, step - self.final_episodes)
        value = float(np.mean(runner.returns_RE[ok_R, low:step].mean(axis=1)))
        self._report(value, step)

    def _report(self, value: float, step: int) -> None:
        if step <= self.reported_step:
            return
        self.reported_step = step
        if self.reporter.report(value, step):
            raise Pruned(self.reporter.number, step, value)

    def state_dict(self) -> Optional[dict[str, Any]]:
        return {"reported_step": self.reported_step}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.reported_step = int(state["reported_step"])
