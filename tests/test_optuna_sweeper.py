"""The Optuna sweeper (hydra/sweeper=optuna): the search space, and a real sweep through `rl-lab`."""

from __future__ import annotations

import doctest
from pathlib import Path

import numpy as np
import pytest
import yaml
from mlflow.tracking import MlflowClient

optuna = pytest.importorskip("optuna")
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution  # noqa: E402

from hydra_plugins.rl_lab_optuna_sweeper import sweeper as optuna_sweeper  # noqa: E402
from hydra_plugins.rl_lab_optuna_sweeper.sweeper import default_storage, parse_search_space  # noqa: E402
from tests.conftest import copied_store, rl_lab_cli  # noqa: E402

TINY = ("runner.runs=2", "runner.episodes=20", "runner.eval_episodes=5", "runner.progress=none")


def test_params_map_to_optuna_distributions():
    dists, fixed = parse_search_space(
        {"agent.alpha": "interval(0.05,0.5)", "agent.lr": "tag(log, interval(1e-4, 1e-1))",
         "agent.gamma": "choice(0.9,0.99)", "runner.runs": 3, "agent": "choice(tabular_q,linear_q)"},
        ["agent.bins=range(2,10,2)", "agent.gamma=choice(0.9,0.95,0.99)", "schedule.end=0.05,0.1",
         "runner.runs=2", "agent.width=tag(log,range(16,129))"])
    assert dists["agent.alpha"] == FloatDistribution(0.05, 0.5)
    assert dists["agent.lr"] == FloatDistribution(1e-4, 1e-1, log=True)
    assert dists["agent.gamma"] == CategoricalDistribution([0.9, 0.95, 0.99])  # the command line wins
    assert dists["agent"] == CategoricalDistribution(["tabular_q", "linear_q"])
    assert dists["agent.bins"] == IntDistribution(2, 8, step=2)  # like Python's range: 10 is not included
    assert dists["agent.width"] == IntDistribution(16, 128, log=True)
    assert dists["schedule.end"] == CategoricalDistribution([0.05, 0.1])  # a plain comma list is a choice
    assert fixed == ["runner.runs=2"]  # a plain value is passed to every trial, the later one winning
    assert parse_search_space({}, ["x=tag(int,interval(1,5))"])[0]["x"] == IntDistribution(1, 5)
    assert doctest.testmod(optuna_sweeper).failed == 0


@pytest.mark.parametrize("line, message", [
    ("x=interval(0.5,0.1)", "needs low < high"),
    ("x=tag(log,interval(0,1))", "needs low > 0"),
    ("x=tag(log,range(1,10,2))", "needs step 1"),
    ("x=range(5,5)", "is empty"),
    ("x=glob(*)", "not a search space"),
    ("hydra.job.name=choice(a,b)", "task keys"),
])
def test_bad_search_space_is_one_clear_message(line, message):
    # the class looked up when raised: Hydra's plugin scan re-executes an imported plugin module
    # (hydra/core/plugins.py), so a class imported before a scan is not the one raised after it
    with pytest.raises(optuna_sweeper.SearchSpaceError, match=message):
        parse_search_space({}, [line])


def test_default_storage_sits_beside_a_sqlite_mlflow_store(tmp_path):
    assert default_storage("sqlite:///stores/mlflow.db", tmp_path) == f"sqlite:///{tmp_path / 'stores' / 'optuna.db'}"
    assert default_storage(f"sqlite:///{tmp_path / 'a' / 'm.db'}", Path("/")) == f"sqlite:///{tmp_path / 'a' / 'optuna.db'}"
    assert default_storage("http://server:5000", tmp_path) == f"sqlite:///{tmp_path / 'outputs' / 'optuna.db'}"
    assert (tmp_path / "stores").is_dir() and (tmp_path / "outputs").is_dir()


@pytest.fixture(scope="module")
def optuna_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("optuna")
    uri = copied_store(tmp / "store" / "mlflow.db")
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", "hydra.sweeper.n_trials=4", "hydra.sweeper.n_jobs=2",
                      "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "hydra.sweep.dir=sweep",
                      "agent.alpha=interval(0.05,0.5)", *TINY, f"tracking.uri={uri}", cwd=tmp)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return tmp, uri, proc


@pytest.mark.slow  # a real Optuna study of several trials: make e2e
def test_optuna_sweep_tags_parents_and_stores_the_study(optuna_sweep):
    tmp, uri, proc = optuna_sweep
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("rl-lab")
    parents = [r for r in client.search_runs([exp.experiment_id], max_results=1000)
               if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 4 and all(p.info.status == "FINISHED" for p in parents)
    assert len({p.data.params["agent.alpha"] for p in parents}) == 4
    assert all(0.05 <= float(p.data.params["agent.alpha"]) <= 0.5 for p in parents)
    (study_name,) = {p.data.tags["rl_lab.study"] for p in parents}
    assert study_name == "sweep"
    assert {p.data.tags["rl_lab.trial"] for p in parents} == {"0", "1", "2", "3"}

    storage = tmp / "store" / "optuna.db"  # beside the MLflow store
    assert storage.is_file()
    study = optuna.load_study(study_name=study_name, storage=f"sqlite:///{storage}")
    assert [t.state.name for t in study.trials] == ["COMPLETE"] * 4
    by_trial = {int(p.data.tags["rl_lab.trial"]): p for p in parents}
    for t in study.trials:
        parent = by_trial[t.number]
        assert t.value == pytest.approx(parent.data.metrics["final_return_mean"])  # the default objective
        assert float(parent.data.params["agent.alpha"]) == pytest.approx(t.params["agent.alpha"])

    best = study.best_trial
    assert f"best trial {best.number}: final_return_mean = {best.value:g}" in proc.stdout
    command = f"rl-lab {' '.join(TINY)} tracking.uri={uri} agent.alpha={best.params['agent.alpha']!r}"
    assert f"reproduce: {command}" in proc.stdout
    results = yaml.safe_load((tmp / "sweep" / "optimization_results.yaml").read_text())
    assert results["best_trial"]["number"] == best.number and results["command"] == command
    assert results["n_complete"] == 4 and results["study_name"] == "sweep"


def test_an_unknown_objective_is_refused_before_training_listing_the_summary_metrics(tmp_path):
    uri = f"sqlite:///{tmp_path / 'm.db'}"
    proc = rl_lab_cli("objective=nope", "runner.runs=1", "runner.episodes=5", "runner.progress=none",
                      f"tracking.uri={uri}", cwd=tmp_path)
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("rl-lab: error: objective: 'nope' is no summary metric; an objective is one of: "
                           "final_return_*, return_auc,"), line
    assert not (tmp_path / "m.db").exists() and not list(tmp_path.rglob("curves.csv"))  # nothing ran


def test_a_summary_metric_this_experiment_does_not_log_is_named_after_it(tmp_path):
    """eval_return_mean is a summary metric, but without evaluation this summary has none: known
    only once the experiment ran (it stays logged); the line lists what it has."""
    proc = rl_lab_cli("objective=eval_return_mean", "runner.runs=1", "runner.episodes=5", "runner.eval_episodes=0",
                      "runner.progress=none", "tracking.enabled=false", cwd=tmp_path)
    assert proc.returncode == 2
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("rl-lab: error: objective=eval_return_mean: this experiment has no such summary metric")
    assert "final_return_mean" in line and "eval_return_mean" not in line.split("it has:")[1]


def test_an_unknown_param_stops_the_sweep_before_any_trial(tmp_path):
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", "hydra.sweeper.n_trials=2", "agent.nope=interval(0.1,0.5)",
                      "runner.progress=none", f"tracking.uri=sqlite:///{tmp_path / 'm.db'}", cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1]== (
        "rl-lab: error: hydra.sweeper: a trial with agent.nope=0.1: Could not override 'agent.nope'.")
    assert not (tmp_path / "optuna.db").exists() and not (tmp_path / "m.db").exists()


def test_a_param_out_of_range_stops_the_sweep_before_any_trial(tmp_path):
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", "agent.gamma=interval(0.5,1.5)", "runner.progress=none",
                      f"tracking.uri=sqlite:///{tmp_path / 'm.db'}", cwd=tmp_path)
    assert proc.returncode == 2
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("rl-lab: error: hydra.sweeper: a trial with agent.gamma=1.5: ") and "gamma" in line[60:]


# ------------------------------------------------------------------ pruning
PRUNE = ("runner.runs=2", "runner.episodes=60", "runner.log_every=20", "runner.final_episodes=20",
         "runner.eval_episodes=5", "runner.progress=none")


@pytest.fixture(scope="module")
def pruned_sweep(tmp_path_factory):
    """One bad setting (random actions) beside a good one (the cart-pole heuristic): the median
    pruner, with one complete trial to compare against, stops the bad trials at their first value."""
    tmp = tmp_path_factory.mktemp("pruned")
    uri = copied_store(tmp / "mlflow.db")
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", "hydra.sweeper.n_trials=5", "hydra.sweeper.pruner=median",
                      "hydra.sweeper.pruner_args={n_startup_trials: 1}", "hydra.sweep.dir=sweep",
                      "agent=choice(heuristic,random)", *PRUNE, f"tracking.uri={uri}", cwd=tmp)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return tmp, uri, proc


@pytest.mark.slow  # a real Optuna study of several trials: make e2e
def test_the_bad_trials_are_pruned_before_their_end(pruned_sweep):
    tmp, uri, proc = pruned_sweep
    study = optuna.load_study(study_name="sweep", storage=f"sqlite:///{tmp / 'optuna.db'}")
    states = {t.number: (t.state.name, t.params["agent"]) for t in study.trials}
    pruned = [t for t in study.trials if t.state.name == "PRUNED"]
    assert pruned, states  # this seed samples random after the first heuristic trial
    assert all(t.params["agent"] == "random" for t in pruned)
    assert all(t.last_step == 20 and t.last_step < 60 for t in pruned)  # the first report, of 3
    # the value the trial reported: the mean over runs of each run's last 20 training returns
    for t in pruned:
        curves = (tmp / "sweep" / str(t.number) / "curves.csv")
        assert not curves.exists()  # it never reached the report phase
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert complete and {t.params["agent"] for t in complete} >= {"heuristic"}
    assert f"{len(complete)} of 5 trials complete, {len(pruned)} pruned" in proc.stdout
    results = yaml.safe_load((tmp / "sweep" / "optimization_results.yaml").read_text())
    assert results["n_pruned"] == len(pruned)
    assert {r["number"]: r.get("pruned_at") for r in results["trials"] if r["state"] == "PRUNED"} == \
        {t.number: 20 for t in pruned}


@pytest.mark.slow  # a real Optuna study of several trials: make e2e
def test_a_pruned_trials_runs_end_killed_tagged_with_their_history(pruned_sweep):
    tmp, uri, _ = pruned_sweep
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("rl-lab")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = {int(r.data.tags["rl_lab.trial"]): r for r in runs if "mlflow.parentRunId" not in r.data.tags}
    study = optuna.load_study(study_name="sweep", storage=f"sqlite:///{tmp / 'optuna.db'}")
    assert sorted(parents) == [t.number for t in study.trials]
    for t in study.trials:
        parent = parents[t.number]
        children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
        assert len(children) == 2
        if t.state.name == "PRUNED":
            for run in [parent, *children]:
                assert run.info.status == "KILLED"
                assert run.data.tags["rl_lab.pruned"] == "true" and run.data.tags["rl_lab.pruned_at"] == "20"
            for child in children:  # what it logged stays: at least the 20 episodes it was judged on
                steps = [m.step for m in client.get_metric_history(child.info.run_id, "episode_return")]
                assert len(steps) == len(set(steps)) and set(range(20)) <= set(steps) and max(steps) < 59
            mean = np.mean([np.mean([m.value for m in client.get_metric_history(c.info.run_id, "episode_return")
                                     if m.step < 20]) for c in children])
            assert t.intermediate_values == {20: pytest.approx(mean)}
            assert not list((tmp / "sweep" / str(t.number)).glob("checkpoint*"))  # over, not resumable
        else:
            assert parent.info.status == "FINISHED" and "rl_lab.pruned" not in parent.data.tags
            assert sorted(t.intermediate_values) == [20, 40, 60]


class _Recorder:
    """A reporter that keeps what it is told and prunes at a given step."""

    number = 7

    def __init__(self, prune_at=None):
        self.told, self.prune_at = [], prune_at

    def report(self, value, step):
        self.told.append((step, value))
        return step == self.prune_at


def test_pruning_reports_training_means_at_the_slowest_runs_log_every():
    from types import SimpleNamespace

    from rl_lab.callbacks.pruning import Pruned, PruningCallback

    returns_RE = np.array([[1.0, 2, 3, 4, 5, 6], [10, 20, 30, 40, 50, 60]])
    runner = SimpleNamespace(returns_RE=returns_RE, failed_R=np.array([False, False]),
                             episodes_R=np.array([0, 0]))
    rec = _Recorder(prune_at=4)
    cb = PruningCallback(rec, every=2, final_episodes=2, uses_checks=False)
    for done in ([1, 3], [2, 3], [2, 4], [4, 5]):
        runner.episodes_R = np.array(done)
        try:
            cb.on_episodes(runner, np.array([0]), np.array([0]))
        except Pruned as exc:
            assert (exc.trial, exc.step, exc.value) == (7, 4, 19.25)
            break
    else:
        pytest.fail("not pruned")
    # step 2 once the slower run has 2 episodes: mean of (1+2)/2 and (10+20)/2; step 4: (3+4)/2 and (30+40)/2
    assert rec.told == [(2, 8.25), (4, 19.25)]
    assert cb.state_dict() == {"reported_step": 4}


def test_pruning_reports_each_periodic_check_once():
    from rl_lab.callbacks.pruning import PruningCallback

    rec = _Recorder()
    cb = PruningCallback(rec, every=50, final_episodes=100, uses_checks=True)
    cb.on_episodes(None, np.array([0]), np.array([0]))  # with checks, training returns are not reported
    cb.on_check(0, 100, np.array([[10.0, 20.0], [np.nan, np.nan], [30.0, 50.0]]))  # a failed run's row is NaN
    cb.on_check(0, 100, np.array([[99.0, 99.0]]))  # the same step again (a resumed trial): not told twice
    assert rec.told == [(100, 27.5)]


@pytest.mark.parametrize("args, message", [
    (("hydra.sweeper.pruner=medain",), "pruner='medain' is not one of: none, median, percentile"),
    (("hydra.sweeper.pruner=median", "hydra.sweeper.pruner_args={n_startup: 1}"), "unexpected keyword argument"),
    (("hydra.sweeper.pruner=median", "hydra.sweeper.direction=minimize"), "needs direction=maximize"),
])
def test_a_bad_pruner_is_one_line_before_any_trial(tmp_path, args, message):
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", *args, "agent.alpha=interval(0.1,0.5)", "runner.progress=none",
                      f"tracking.uri=sqlite:///{tmp_path / 'm.db'}", cwd=tmp_path)
    assert proc.returncode == 2
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("rl-lab: error: hydra.sweeper: ") and message in line, proc.stderr[-2000:]
    assert not (tmp_path / "m.db").exists()


@pytest.mark.slow  # a real Optuna study of several trials: make e2e
def test_the_dpoac_tuning_preset_searches_its_space(tmp_path):
    """experiment=tune_dpoac_qtable, shrunk to one short trial: its space validates and a trial
    draws from it; the study is named after the preset."""
    proc = rl_lab_cli("-m", "experiment=tune_dpoac_qtable", "hydra.sweeper.n_trials=1", "hydra.sweep.dir=sweep",
                      "runner.runs=1", "runner.episodes=20", "runner.eval_episodes=2", "runner.progress=none",
                      f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    study = optuna.load_study(study_name="tune_dpoac_qtable", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    (trial,) = study.trials
    assert set(trial.params) == {"agent.bins", "agent.alpha", "agent.gamma", "schedule.end", "schedule.horizon"}
    assert 0.02 <= trial.params["agent.alpha"] <= 0.5 and trial.params["agent.gamma"] in (0.9, 0.95, 0.99, 0.995)
    assert "[3,6,6,3,6,6]" in study.trials[0].distributions["agent.bins"].choices  # the paper preset's bins
    config = yaml.safe_load((tmp_path / "sweep" / "0" / "config.yaml").read_text())
    assert config["env"]["name"] == "dpoac" and config["agent"]["name"] == "tabular_q"
    assert config["agent"]["bins"] == yaml.safe_load(trial.params["agent.bins"])
    assert config["schedule"]["horizon"] == trial.params["schedule.horizon"]
    rerun = yaml.safe_load((tmp_path / "sweep" / "1" / "config.yaml").read_text())  # the best, at the paper's 20 runs
    assert rerun["runner"]["runs"] == 20 and rerun["agent"] == config["agent"] and rerun["schedule"] == config["schedule"]


@pytest.mark.slow  # a real Optuna study of several trials: make e2e
def test_the_best_trial_is_re_run_with_rerun_best(tmp_path):
    uri = copied_store(tmp_path / "mlflow.db")
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", "hydra.sweeper.n_trials=3", 'hydra.sweeper.rerun_best=["runner.runs=3"]',
                      "hydra.sweep.dir=sweep", "agent.alpha=interval(0.1,0.5)", *TINY, f"tracking.uri={uri}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    study = optuna.load_study(study_name="sweep", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    assert len(study.trials) == 3  # the re-run is not a trial
    best = study.best_trial
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("rl-lab").experiment_id], max_results=1000)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    (rerun,) = [p for p in parents if "rl_lab.rerun_of" in p.data.tags]
    assert len(parents) == 4 and rerun.data.tags["rl_lab.rerun_of"] == str(best.number)
    assert rerun.data.tags["rl_lab.study"] == "sweep" and "rl_lab.trial" not in rerun.data.tags
    assert rerun.data.params["runner.runs"] == "3" and rerun.data.tags["rl_lab.job_num"] == "3"
    assert float(rerun.data.params["agent.alpha"]) == pytest.approx(best.params["agent.alpha"])
    assert len([r for r in runs if r.data.tags.get("mlflow.parentRunId") == rerun.info.run_id]) == 3
    value = rerun.data.metrics["final_return_mean"]
    assert f"re-run of the best with runner.runs=3 (job 3): final_return_mean = {value:g}" in proc.stdout
    results = yaml.safe_load((tmp_path / "sweep" / "optimization_results.yaml").read_text())
    assert results["rerun"]["value"] == pytest.approx(value) and results["rerun"]["job"] == 3
    # the command given for the re-run has one runner.runs, the re-run's
    assert results["rerun"]["command"] == results["command"].replace("runner.runs=2 ", "") + " runner.runs=3"


def test_a_sweep_in_rerun_best_is_refused_before_any_trial(tmp_path):
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", 'hydra.sweeper.rerun_best=["runner.runs=3,5"]',
                      "agent.alpha=interval(0.1,0.5)", "runner.progress=none",
                      f"tracking.uri=sqlite:///{tmp_path / 'm.db'}", cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        "rl-lab: error: hydra.sweeper: rerun_best: runner.runs=3,5 is a sweep; the re-run takes plain overrides")


@pytest.mark.slow  # a real Optuna study of several trials: make e2e
def test_a_continued_study_draws_new_trials(tmp_path):
    """The same study name again adds n_trials more; its random start-up trials are not the first ones again."""
    args = ("-m", "hydra/sweeper=optuna", "hydra.sweeper.n_trials=2", "hydra.sweeper.study_name=again",
            "agent.alpha=interval(0.05,0.5)", "runner.runs=1", "runner.episodes=5", "runner.eval_episodes=0",
            "runner.progress=none", f"tracking.uri=sqlite:///{tmp_path / 'm.db'}")
    for sweep in ("first", "second"):
        proc = rl_lab_cli(*args, f"hydra.sweep.dir={sweep}", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-3000:]
    study = optuna.load_study(study_name="again", storage=f"sqlite:///{tmp_path / 'optuna.db'}")
    alphas = [t.params["agent.alpha"] for t in study.trials]
    assert len(alphas) == 4 and len(set(alphas)) == 4
