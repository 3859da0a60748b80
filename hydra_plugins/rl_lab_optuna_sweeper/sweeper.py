"""An Optuna sweeper for Hydra: each trial is one job of the configured launcher.

Search space: ``hydra.sweeper.params`` (YAML) and the sweep overrides of the
command line (these win), in Hydra's override syntax:

- ``choice(a,b,...)`` or ``a,b,...``  -> ``CategoricalDistribution``
- ``range(start,stop[,step])``         -> ``IntDistribution`` (``FloatDistribution`` with a step
  for float ranges); like Python's range, ``stop`` is not included
- ``interval(low,high)``               -> ``FloatDistribution``; tag ``log`` for a log scale
  (``tag(log,interval(1e-4,1e-1))``), tag ``int`` for integers
- a plain value                        -> fixed, passed to every trial

Trials are asked ``n_jobs`` at a time, launched together, and told the job's
return value (a failed job is told FAIL). With ``pruner`` (median, percentile,
successive_halving, hyperband; ``pruner_args`` for their arguments), each job
also gets the storage, its trial id and the pruner, reports intermediate values
while it trains (rl-lab: :mod:`rl_lab.callbacks.pruning`) and stops when the
pruner says so; it is told PRUNED. With ``rerun_best`` (override strings such as
``[runner.runs=20]``), the best trial's params run once more as a last job with those
overrides (not a trial: its MLflow parent is tagged ``rl_lab.rerun_of``), e.g. to
search on few runs and report the winner on many. Each job gets the study name and its
trial number as ``hydra.job.env_set.RL_LAB_OPTUNA_STUDY`` / ``RL_LAB_OPTUNA_TRIAL``
(rl-lab tags its MLflow parent run with them). At the end the best trial is
printed with the command that reproduces it, and written to
``<sweep dir>/optimization_results.yaml``.
"""

from __future__ import annotations

import json
import logging
import math
import shlex
import sys
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, Override, RangeSweep
from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict, read_write
from omegaconf.errors import OmegaConfBaseException

log = logging.getLogger(__name__)

from hydra_plugins.rl_lab_optuna_sweeper import trial
from hydra_plugins.rl_lab_optuna_sweeper.trial import (PRUNER_ENV, RERUN_ENV, STORAGE_ENV, STUDY_ENV, TRIAL_ENV,
                                                       TRIAL_ID_ENV, make_pruner)

RESULTS_FILE = "optimization_results.yaml"
DIRECTIONS = ("maximize", "minimize")


class SearchSpaceError(ValueError):
    """A search-space entry that cannot become an Optuna distribution (one-line message)."""


# ------------------------------------------------------------------ search space
def value_to_override(value: Any) -> str:
    """A trial's parameter value as an override value string (choices keep their override text)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _choice_value(element: Any) -> Any:
    """A categorical choice Optuna can store: numbers and bools as they are, the rest as override text."""
    if element is None or isinstance(element, (bool, int, float)):
        return element
    return Override._get_value_element_as_str(element)


def to_distribution(override: Override):
    """One parsed override -> an Optuna distribution, or None for a fixed (non-sweep) value."""
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    key = override.get_key_element()
    if not override.is_sweep_override():
        return None
    value = override.value()
    tags = set(getattr(value, "tags", ()) or ())
    log_scale = "log" in tags
    if isinstance(value, ChoiceSweep):
        if log_scale:
            raise SearchSpaceError(f"{key}: choice() cannot be tagged log (use interval or range)")
        choices = [_choice_value(x) for x in value.list]
        if len(set(map(repr, choices))) != len(choices):
            raise SearchSpaceError(f"{key}: choice() lists a value twice")
        return CategoricalDistribution(choices)
    if isinstance(value, RangeSweep):
        values = list(override.sweep_iterator())
        if not values:
            raise SearchSpaceError(f"{key}: range({value.start},{value.stop},{value.step}) is empty")
        low, high, step = min(values), max(values), abs(value.step)
        if all(isinstance(v, int) and not isinstance(v, bool) for v in (value.start, value.stop, value.step)):
            if log_scale and step != 1:
                raise SearchSpaceError(f"{key}: a range tagged log needs step 1 (Optuna's log scale has no step)")
            return IntDistribution(int(low), int(high), log=log_scale, step=1 if log_scale else int(step))
        if log_scale:
            raise SearchSpaceError(f"{key}: a float range cannot be tagged log (use tag(log,interval(...)))")
        return FloatDistribution(float(low), float(high), step=float(step))
    if isinstance(value, IntervalSweep):
        low, high = value.start, value.end
        if not low < high:
            raise SearchSpaceError(f"{key}: interval({low},{high}) needs low < high")
        if log_scale and low <= 0:
            raise SearchSpaceError(f"{key}: an interval tagged log needs low > 0 (got {low})")
        if "int" in tags:
            return IntDistribution(math.ceil(low), math.floor(high), log=log_scale)
        return FloatDistribution(float(low), float(high), log=log_scale)
    raise SearchSpaceError(f"{key}: {override.get_value_element_as_str()} is not a search space "
                           "(use choice, range or interval)")


def parse_search_space(params: Optional[Mapping[str, Any]], arguments: Sequence[str]
                       ) -> Tuple[Dict[str, Any], List[str]]:
    """(distributions by override key, fixed override strings), from YAML params then the command line.

    >>> dists, fixed = parse_search_space({"agent.alpha": "tag(log,interval(0.01,0.5))"},
    ...                                   ["agent.gamma=choice(0.9,0.99)", "runner.runs=2"])
    >>> sorted(dists), fixed
    (['agent.alpha', 'agent.gamma'], ['runner.runs=2'])
    """
    parser = OverridesParser.create()
    lines = [f"{k}={v if isinstance(v, str) else value_to_override(v)}" for k, v in (params or {}).items()]
    lines += list(arguments)
    merged: Dict[str, Tuple[str, Override]] = {}
    for line in lines:
        try:
            (override,) = parser.parse_overrides([line])
        except Exception as exc:  # Hydra's parse errors span lines
            raise SearchSpaceError(f"cannot parse {line!r}: {str(exc).splitlines()[0]}") from None
        if override.is_hydra_override():
            raise SearchSpaceError(f"{line}: the search space holds task keys, not hydra.* ones")
        merged.pop(override.get_key_element(), None)  # a later entry wins, and keeps its place
        merged[override.get_key_element()] = (line, override)
    dists: Dict[str, Any] = {}
    fixed: List[str] = []
    for key, (line, override) in merged.items():
        dist = to_distribution(override)
        if dist is None:
            fixed.append(line)  # as the user wrote it, for the reproducing command
        else:
            dists[key] = dist
    return dists, fixed


def default_storage(tracking_uri: Optional[str], cwd: Path) -> str:
    """sqlite optuna.db beside a sqlite MLflow store, else outputs/optuna.db (relative to ``cwd``)."""
    prefix = "sqlite:///"
    if tracking_uri and tracking_uri.startswith(prefix) and tracking_uri[len(prefix):] not in ("", ":memory:"):
        folder = (cwd / tracking_uri[len(prefix):].split("?")[0]).resolve().parent
    else:
        folder = (cwd / "outputs").resolve()
    folder.mkdir(parents=True, exist_ok=True)
    return f"{prefix}{folder / 'optuna.db'}"


# ------------------------------------------------------------------ the sweeper
class OptunaSweeper(Sweeper):
    def __init__(self, n_trials: int = 20, n_jobs: int = 1, direction: str = "maximize",
                 study_name: Optional[str] = None, storage: Optional[str] = None,
                 seed: Optional[int] = None, params: Optional[Mapping[str, Any]] = None,
                 pruner: Optional[str] = None, pruner_args: Optional[Mapping[str, Any]] = None,
                 rerun_best: Optional[Sequence[str]] = None) -> None:
        self.n_trials, self.n_jobs, self.direction = n_trials, n_jobs, direction
        self.study_name, self.storage, self.seed = study_name, storage, seed
        self.pruner = None if pruner in (None, "none", "null") else str(pruner)
        args = OmegaConf.to_container(pruner_args) if isinstance(pruner_args, DictConfig) else pruner_args
        self.pruner_args = dict(args or {})
        self.rerun_best = [str(x) for x in (rerun_best or [])]
        self.params = dict(params or {})
        self.config: Optional[DictConfig] = None
        self.launcher = None
        self.hydra_context: Optional[HydraContext] = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        self.hydra_context, self.config = hydra_context, config
        self.launcher = Plugins.instance().instantiate_launcher(
            hydra_context=hydra_context, task_function=task_function, config=config)

    def sweep(self, arguments: List[str]) -> Any:
        try:
            return self._sweep(arguments)
        # trial.PrunerError looked up now: Hydra's plugin scan executes each module of hydra_plugins.* again
        # (hydra.core.plugins._scan_all_plugins), so the class a name imported earlier holds may be a stale one
        except (SearchSpaceError, trial.PrunerError) as exc:  # bad input: one line, as `rl-lab` reports its own
            print(f"rl-lab: error: hydra.sweeper: {exc}", file=sys.stderr)
            sys.exit(2)

    # the parts -------------------------------------------------------------
    def _check_settings(self) -> None:
        if not (isinstance(self.n_trials, int) and self.n_trials >= 1):
            raise SearchSpaceError(f"n_trials must be a whole number >= 1 (got {self.n_trials})")
        if not (isinstance(self.n_jobs, int) and self.n_jobs >= 1):
            raise SearchSpaceError(f"n_jobs must be a whole number >= 1 (got {self.n_jobs})")
        if self.direction not in DIRECTIONS:
            raise SearchSpaceError(f"direction must be one of {', '.join(DIRECTIONS)} (got {self.direction!r})")
        make_pruner(self.pruner, self.pruner_args)  # a bad name or argument fails here, before any trial
        if self.pruner and self.direction != "maximize":
            # rl-lab's intermediate values are returns: a minimising pruner would stop the best trials
            raise SearchSpaceError(f"pruner={self.pruner} needs direction=maximize: trials report mean returns "
                                   "(higher is better) as their intermediate values")

    def _validate(self, dists: Mapping[str, Any], fixed: Sequence[str]) -> None:
        """Compose (and, for rl-lab, validate) trials at the corners of the space before any runs."""
        from optuna.distributions import CategoricalDistribution

        if not dists:
            raise SearchSpaceError("no parameter to search: give hydra.sweeper.params or sweep overrides "
                                   "such as 'agent.alpha=interval(0.01,0.5)'")
        width = max([2] + [len(d.choices) for d in dists.values() if isinstance(d, CategoricalDistribution)])
        corners = []
        for i in range(width):
            corner = []
            for key, d in dists.items():
                if isinstance(d, CategoricalDistribution):
                    v = d.choices[i % len(d.choices)]
                else:
                    v = d.low if i % 2 == 0 else d.high
                corner.append(f"{key}={value_to_override(v)}")
            corners.append(corner)
        for corner in corners:
            # the error names the searched values, not the fixed overrides
            self._compose(list(fixed) + corner, f"a trial with {' '.join(corner)}")

    def _validate_rerun(self, dists: Mapping[str, Any], fixed: Sequence[str]) -> None:
        """``rerun_best`` must be plain overrides that compose with a trial's."""
        if not self.rerun_best:
            return
        parser = OverridesParser.create()
        for line in self.rerun_best:
            try:
                (override,) = parser.parse_overrides([line])
            except Exception as exc:
                raise SearchSpaceError(f"rerun_best: cannot parse {line!r}: {str(exc).splitlines()[0]}") from None
            if override.is_sweep_override():
                raise SearchSpaceError(f"rerun_best: {line} is a sweep; the re-run takes plain overrides")
        corner = [f"{k}={value_to_override(d.choices[0] if hasattr(d, 'choices') else d.low)}" for k, d in dists.items()]
        self._compose(list(fixed) + corner + self.rerun_best, "the re-run with " + " ".join(self.rerun_best))

    def _compose(self, overrides: List[str], what: str) -> None:
        """Compose (and, for rl-lab, validate) one job's config; a failure is a SearchSpaceError naming ``what``."""
        try:
            cfg = self.hydra_context.config_loader.load_sweep_config(self.config, overrides)
        except Exception as exc:
            raise SearchSpaceError(f"{what}: {str(exc).splitlines()[0]}") from None
        try:
            from rl_lab.config import ConfigError, to_object
        except ImportError:  # the sweeper used by another app: composing is the check
            return
        with read_write(cfg), open_dict(cfg):
            del cfg["hydra"]  # the job's config, as Hydra hands it to the task
        try:
            to_object(cfg)
        except (ConfigError, OmegaConfBaseException) as exc:
            raise SearchSpaceError(f"{what}: {str(exc).splitlines()[0]}") from None

    def _study_name(self) -> str:
        if self.study_name:
            return str(self.study_name)
        return str(Path(str(self.config.hydra.sweep.dir)))

    def _seed(self) -> int:
        if self.seed is not None:
            return int(self.seed)
        seed = OmegaConf.select(self.config, "runner.seed", default=None)
        return seed if isinstance(seed, int) and not isinstance(seed, bool) else 0

    def _sweep(self, arguments: List[str]) -> Any:
        self._check_settings()
        dists, fixed = parse_search_space(self.params, arguments)
        self._validate(dists, fixed)
        self._validate_rerun(dists, fixed)

        import optuna
        from optuna.trial import TrialState

        storage = self.storage or default_storage(OmegaConf.select(self.config, "tracking.uri", default=None),
                                                  Path.cwd())
        name = self._study_name()
        try:
            study = optuna.create_study(study_name=name, storage=storage, direction=self.direction,
                                        sampler=optuna.samplers.TPESampler(seed=self._seed()),
                                        pruner=make_pruner(self.pruner, self.pruner_args), load_if_exists=True)
        except ValueError as exc:  # e.g. a study of that name with another direction
            raise SearchSpaceError(f"study {name!r} in {storage}: {exc}") from None
        earlier = len(study.get_trials(deepcopy=False))
        if earlier:
            # a continued study: the same seed would draw the same random start-up trials again
            # (TPE samples its first trials at random, from the seed alone)
            study.sampler = optuna.samplers.TPESampler(seed=self._seed() + earlier)
        log.info(f"Optuna study {name!r} ({storage}), {self.n_trials} trials, {self.n_jobs} at a time"
                 + (f", pruner {self.pruner}" if self.pruner else ""))

        returns = []
        left = self.n_trials
        while left > 0:
            batch = [study.ask(fixed_distributions=dict(dists)) for _ in range(min(self.n_jobs, left))]
            jobs = [tuple(fixed + [f"{k}={value_to_override(t.params[k])}" for k in dists]
                          + self._trial_env(name, storage, t)) for t in batch]
            results = self.launcher.launch(jobs, initial_job_idx=batch[0].number)
            for trial, ret in zip(batch, results):
                if is_pruned(ret):
                    log.info(f"trial {trial.number} pruned: {ret._return_value}")
                    study.tell(trial, state=TrialState.PRUNED)
                    continue
                try:
                    value = float(ret.return_value)  # re-raises a failed job's exception
                except Exception as exc:
                    log.warning(f"trial {trial.number} failed: {type(exc).__name__}: {exc}")
                    study.tell(trial, state=TrialState.FAIL)
                    continue
                if math.isfinite(value):
                    study.tell(trial, value)
                else:
                    log.warning(f"trial {trial.number} returned {value}; marked FAIL")
                    study.tell(trial, state=TrialState.FAIL)
            returns.append(results)
            left -= len(batch)
        rerun = self._rerun_best(study, dists, fixed, name)
        if rerun is not None:
            returns.append([rerun[1]])
        self._report(study, dists, fixed, storage, rerun)
        return returns

    def _rerun_best(self, study, dists: Mapping[str, Any], fixed: Sequence[str], name: str):
        """The best trial's params once more with ``rerun_best``: (job number, JobReturn, the
        job's overrides), or None. The re-run's overrides replace the trial's of the same keys."""
        from optuna.trial import TrialState

        if not self.rerun_best or not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
            return None
        best = study.best_trial
        number = len(study.get_trials(deepcopy=False))  # the next job folder after every trial of the study
        replaced = {_key(x) for x in self.rerun_best}
        trial = list(fixed) + [f"{k}={value_to_override(best.params[k])}" for k in dists if k in best.params]
        overrides = [x for x in trial if _key(x) not in replaced] + self.rerun_best
        env = [f"++hydra.job.env_set.{STUDY_ENV}={_quoted(name)}", f"++hydra.job.env_set.{RERUN_ENV}={best.number}"]
        log.info(f"re-running best trial {best.number} with {' '.join(self.rerun_best)}")
        (ret,) = self.launcher.launch([tuple(overrides + env)], initial_job_idx=number)
        return number, ret, overrides

    def _rerun_lines(self, rerun, objective: str, results: Dict[str, Any]) -> List[str]:
        """The re-run's summary lines; adds it to ``results``."""
        number, ret, overrides = rerun
        value = _rerun_value(ret)
        again = " ".join(["rl-lab"] + [shlex.quote(x) for x in overrides])
        results["rerun"] = {"job": number, "overrides": list(self.rerun_best), "value": value, "command": again}
        outcome = f"{objective} = {value:g}" if value is not None else f"FAILED ({ret._return_value!r})"
        return [f"  re-run of the best with {' '.join(self.rerun_best)} (job {number}): {outcome}",
                f"  reproduce the re-run: {again}"]

    def _trial_env(self, name: str, storage: str, trial) -> List[str]:
        """The job's environment: study and trial (MLflow tags), and for pruning the storage,
        the trial's id and the pruner (:func:`.trial.reporter_from_env`)."""
        env = {STUDY_ENV: _quoted(name), TRIAL_ENV: str(trial.number)}
        if self.pruner:
            env[STORAGE_ENV] = _quoted(storage)
            env[TRIAL_ID_ENV] = str(trial._trial_id)  # Optuna's ask() gives no public id; report needs it
            env[PRUNER_ENV] = _quoted(json.dumps({"name": self.pruner, "args": self.pruner_args}))
        return [f"++hydra.job.env_set.{key}={value}" for key, value in env.items()]

    def _report(self, study, dists: Mapping[str, Any], fixed: Sequence[str], storage: str, rerun=None) -> None:
        from optuna.trial import TrialState

        trials = study.get_trials(deepcopy=False)
        done = [t for t in trials if t.state == TrialState.COMPLETE]
        pruned = [t for t in trials if t.state == TrialState.PRUNED]
        objective = OmegaConf.select(self.config, "objective", default=None) or "value"
        results: Dict[str, Any] = {
            "study_name": study.study_name, "storage": storage, "direction": self.direction,
            "objective": objective, "n_trials": len(trials), "n_complete": len(done), "n_pruned": len(pruned),
        }
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        if done:
            best = study.best_trial
            params = [f"{k}={value_to_override(best.params[k])}" for k in dists if k in best.params]
            command = " ".join(["rl-lab"] + [shlex.quote(x) for x in list(fixed) + params])
            results["best_trial"] = {"number": best.number, "value": best.value, "params": dict(best.params)}
            results["command"] = command
            lines = [f"rl-lab optuna: study {study.study_name!r}: {len(done)} of {len(trials)} trials complete"
                     + (f", {len(pruned)} pruned" if pruned else ""),
                     f"  best trial {best.number}: {objective} = {best.value:g} ({self.direction})",
                     f"  params: {' '.join(params)}",
                     f"  reproduce: {command}"]
            if rerun is not None:
                lines += self._rerun_lines(rerun, objective, results)
        else:
            lines = [f"rl-lab optuna: study {study.study_name!r}: none of {len(trials)} trials completed"]
        results["trials"] = [{"number": t.number, "state": t.state.name, "value": t.value, "params": dict(t.params),
                              # a pruned trial's last intermediate value and its step
                              **({"pruned_at": t.last_step} if t.state == TrialState.PRUNED else {})}
                             for t in trials]
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(OmegaConf.create(results), sweep_dir / RESULTS_FILE)
        lines.append(f"  results: {sweep_dir / RESULTS_FILE} (storage {storage})")
        print("\n".join(lines))


def _key(override: str) -> str:
    """An override string's key (``runner.runs=20`` -> ``runner.runs``; prefixes ``+``/``++``/``~`` dropped)."""
    return override.split("=", 1)[0].lstrip("+~")


def _rerun_value(ret) -> Optional[float]:
    from hydra.core.utils import JobStatus

    if ret.status != JobStatus.COMPLETED:
        return None
    try:
        return float(ret.return_value)
    except (TypeError, ValueError):
        return None


def is_pruned(ret) -> bool:
    """Whether a job ended because its trial was pruned (rl-lab's Pruned, or Optuna's TrialPruned
    raised by another app's task)."""
    from hydra.core.utils import JobStatus

    if ret.status != JobStatus.FAILED:
        return False
    exc = ret._return_value  # the property would print "Error executing job"; pruning is not an error
    from optuna.exceptions import TrialPruned

    kinds: Tuple[type, ...] = (TrialPruned,)
    try:
        from rl_lab.callbacks.pruning import Pruned
    except ImportError:  # the sweeper used by another app
        pass
    else:
        kinds += (Pruned,)
    return isinstance(exc, kinds)


def _quoted(text: str) -> str:
    """A string as a quoted Hydra override value."""
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"
