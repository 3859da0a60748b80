"""The ``hydra/sweeper=optuna`` config group entry."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional

from hydra.core.config_store import ConfigStore


@dataclass
class OptunaSweeperConf:
    _target_: str = "hydra_plugins.rl_lab_optuna_sweeper.sweeper.OptunaSweeper"
    n_trials: int = 20  # trials in all (a study reused by name gets this many more)
    n_jobs: int = 1  # trials launched at once; they run in parallel with hydra/launcher=joblib
    direction: str = "maximize"  # maximize | minimize the job's return value (rl-lab: cfg.objective)
    # Optuna study name; null: derived from the sweep dir (hydra.sweep.dir)
    study_name: Optional[str] = None
    # Optuna storage URL; null: sqlite optuna.db beside the sqlite MLflow store, else sqlite:///outputs/optuna.db
    storage: Optional[str] = None
    # stop bad trials early on their intermediate values: none | median | percentile | successive_halving
    # | hyperband (Optuna's pruners); needs direction=maximize (rl-lab reports mean returns)
    pruner: Optional[str] = None
    # the pruner's arguments, e.g. {n_startup_trials: 5, n_warmup_steps: 1000} for median
    pruner_args: Any = None
    # after the trials, run the best trial's params once more with these overrides, e.g. [runner.runs=20]
    # (search on few runs, report the winner on many); null or []: no re-run
    rerun_best: Any = None
    seed: Optional[int] = None  # TPE sampler seed; null: runner.seed (0 if it is not one number)
    # search space, key: override value, e.g. agent.alpha: interval(0.01,0.5) | tag(log,interval(1e-4,1e-1))
    # | choice(0.9,0.99) | range(1,9); a plain value is fixed; command-line sweeps win over these
    params: Any = None


ConfigStore.instance().store(group="hydra/sweeper", name="optuna", node=OptunaSweeperConf, provider="rl_lab")
