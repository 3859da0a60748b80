"""The job's side of a trial: reporting intermediate values to the study, for pruning.

The sweeper asks Optuna for a trial and launches it as a job; with a pruner
it also passes the study's storage, the trial's id and the pruner (as JSON)
in ``hydra.job.env_set``. :func:`reporter_from_env` turns those back into a
:class:`TrialReporter` inside the job, whichever process or machine runs it,
as long as it reaches the storage (a sqlite file on a shared disk, or a
database server).
"""

from __future__ import annotations

import json
from typing import Any, Mapping, Optional

STUDY_ENV, TRIAL_ENV = "RL_LAB_OPTUNA_STUDY", "RL_LAB_OPTUNA_TRIAL"
STORAGE_ENV, TRIAL_ID_ENV, PRUNER_ENV = "RL_LAB_OPTUNA_STORAGE", "RL_LAB_OPTUNA_TRIAL_ID", "RL_LAB_OPTUNA_PRUNER"
RERUN_ENV = "RL_LAB_OPTUNA_RERUN_OF"  # the re-run of the best trial (rerun_best): that trial's number

# hydra.sweeper.pruner names -> Optuna's classes (the RL Zoo's --pruner choices, and the percentile one)
PRUNERS = {
    "median": "MedianPruner",
    "percentile": "PercentilePruner",
    "successive_halving": "SuccessiveHalvingPruner",
    "hyperband": "HyperbandPruner",
}


class PrunerError(ValueError):
    """A pruner name or argument Optuna does not take (one-line message)."""


def make_pruner(name: Optional[str], args: Optional[Mapping[str, Any]] = None):
    """``hydra.sweeper.pruner`` (+ ``pruner_args``) -> an Optuna pruner; None or "none": never prunes."""
    import optuna

    if name in (None, "none", "null"):
        if args:
            raise PrunerError(f"pruner_args {dict(args)} given without a pruner")
        return optuna.pruners.NopPruner()
    if name not in PRUNERS:
        raise PrunerError(f"pruner={name!r} is not one of: none, {', '.join(PRUNERS)}")
    cls = getattr(optuna.pruners, PRUNERS[name])
    try:
        return cls(**dict(args or {}))
    except (TypeError, ValueError) as exc:
        raise PrunerError(f"pruner={name} with pruner_args {dict(args or {})}: {exc}") from None


class TrialReporter:
    """``report(value, step) -> should prune`` for one running trial of a stored study."""

    def __init__(self, *, study_name: str, storage: str, trial_id: int, number: int,
                 pruner: str, pruner_args: Mapping[str, Any]):
        import optuna

        self.number = number
        study = optuna.load_study(study_name=study_name, storage=storage,
                                  pruner=make_pruner(pruner, pruner_args),
                                  sampler=optuna.samplers.RandomSampler())  # never samples: the sweeper did
        self.trial = optuna.trial.Trial(study, trial_id)

    def report(self, value: float, step: int) -> bool:
        self.trial.report(value, step)
        return self.trial.should_prune()


def trial_tags(env: Mapping[str, Any]) -> dict[str, str]:
    """The MLflow tags of a job the sweeper launched, from its ``hydra.job.env_set``: the study,
    and the trial's number or, for the re-run of the best (``rerun_best``), that trial's."""
    if STUDY_ENV not in env:
        return {}
    tags = {"rl_lab.study": str(env[STUDY_ENV])}
    if TRIAL_ENV in env:
        tags["rl_lab.trial"] = str(env[TRIAL_ENV])
    if RERUN_ENV in env:
        tags["rl_lab.rerun_of"] = str(env[RERUN_ENV])
    return tags


def reporter_from_env(env: Mapping[str, Any]) -> Optional[TrialReporter]:
    """The trial's reporter from ``hydra.job.env_set``, or None (no trial, or no pruner)."""
    if PRUNER_ENV not in env or STORAGE_ENV not in env:
        return None
    spec = json.loads(str(env[PRUNER_ENV]))
    return TrialReporter(study_name=str(env[STUDY_ENV]), storage=str(env[STORAGE_ENV]),
                         trial_id=int(env[TRIAL_ID_ENV]), number=int(env[TRIAL_ENV]),
                         pruner=spec["name"], pruner_args=spec.get("args") or {})
