"""The Optuna sweeper (hydra/sweeper=optuna): the search space, and a real sweep through `rl-lab`."""

from __future__ import annotations

import doctest
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

optuna = pytest.importorskip("optuna")
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution  # noqa: E402

from hydra_plugins.rl_lab_optuna_sweeper import sweeper as optuna_sweeper  # noqa: E402
from hydra_plugins.rl_lab_optuna_sweeper.sweeper import SearchSpaceError, default_storage, parse_search_space  # noqa: E402
from tests.conftest import rl_lab_cli  # noqa: E402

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
    with pytest.raises(SearchSpaceError, match=message):
        parse_search_space({}, [line])


def test_default_storage_sits_beside_a_sqlite_mlflow_store(tmp_path):
    assert default_storage("sqlite:///stores/mlflow.db", tmp_path) == f"sqlite:///{tmp_path / 'stores' / 'optuna.db'}"
    assert default_storage(f"sqlite:///{tmp_path / 'a' / 'm.db'}", Path("/")) == f"sqlite:///{tmp_path / 'a' / 'optuna.db'}"
    assert default_storage("http://server:5000", tmp_path) == f"sqlite:///{tmp_path / 'outputs' / 'optuna.db'}"
    assert (tmp_path / "stores").is_dir() and (tmp_path / "outputs").is_dir()


@pytest.fixture(scope="module")
def optuna_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("optuna")
    uri = f"sqlite:///{tmp / 'store' / 'mlflow.db'}"
    proc = rl_lab_cli("-m", "hydra/sweeper=optuna", "hydra.sweeper.n_trials=4", "hydra.sweeper.n_jobs=2",
                      "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "hydra.sweep.dir=sweep",
                      "agent.alpha=interval(0.05,0.5)", *TINY, f"tracking.uri={uri}", cwd=tmp)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return tmp, uri, proc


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


def test_an_unknown_objective_lists_the_summary_metrics(tmp_path):
    proc = rl_lab_cli("objective=nope", "runner.runs=1", "runner.episodes=5", "runner.eval_episodes=0",
                      "runner.progress=none", f"tracking.uri=sqlite:///{tmp_path / 'm.db'}", cwd=tmp_path)
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()[-1:]
    assert line.startswith("rl-lab: error: objective=nope: this experiment has no such summary metric")
    assert "final_return_mean" in line and "eval_return_mean" not in line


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
