"""The tutorials' commands, run from the pages' own text (docs/tutorials/*.md).

A tutorial marks each command block it wants run with an HTML comment on the line before the
fence, which the built site does not show:

    <!-- test: runner.runs=3 runner.steps=300 runner.progress=none -->
    ```bash title="1. The sweep"
    rl-lab -m experiment=compare_cartpole_steps hydra.sweep.dir=outputs/multirun/ppo-vs-dqn
    ```

The test takes the block's commands as written (``\\`` continues a line, ``#`` starts a comment),
appends the comment's overrides to each (the later value of a key wins, so the same command runs
small: fewer runs, a tiny budget, fewer trials) and runs them in order, one tmp dir per page as the
working directory. That dir is all they write to: the commands use rl-lab's default store,
``outputs/mlflow.db`` in the working dir (a copy of an empty store is put there first), its
artifacts beside it, and the sweep dirs the commands name. ``<!-- test: skip (why) -->`` marks a
block that is not run (a server, say); every ``bash`` block of a tutorial carries one or the other,
so no command on the pages goes untested by accident. Blocks are found by their title. The parser
and runner are in tests/doc_commands.py, shared with the plugin guide's test (tests/test_plugins.py).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

from tests import doc_commands
from tests.conftest import REPO
from tests.doc_commands import PROGRAMS, Block, page_dir, run_block

TUTORIALS = REPO / "docs" / "tutorials"
PAGES = ("ppo-vs-dqn.md", "tune-with-optuna.md")
AGENTS = ("cartpole_ppo", "cartpole_a2c", "cartpole_reinforce", "cartpole_dqn")


def blocks(page: str) -> dict[str, Block]:
    return doc_commands.blocks(TUTORIALS / page)


def parents(client: MlflowClient) -> list:
    exp = client.get_experiment_by_name("rl-lab")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    return [r for r in runs if "mlflow.parentRunId" not in r.data.tags and "rl_lab.mode" not in r.data.tags]


def children_of(client: MlflowClient, parent) -> list:
    return client.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{parent.info.run_id}'")


def override(block: Block, key: str) -> str:
    """The value the test gives ``key`` (the last one: it wins)."""
    return [o.split("=", 1)[1] for o in block.overrides if o.split("=", 1)[0] == key][-1]


# ---------------------------------------------------------------------------------------------
# the pages themselves (fast)

def test_every_command_block_is_run_or_says_why_not():
    for page in PAGES:
        found = blocks(page)
        assert found, page
        for block in found.values():
            assert block.commands, f"{page}: {block.title!r} holds no command"
            if block.overrides is not None:
                assert all(argv[0] in PROGRAMS for argv in block.commands), (page, block.title)
                assert all("=" in o for o in block.overrides), (page, block.title, block.spec)


def test_the_pages_show_the_full_size_commands():
    """What the reader types is the full experiment (20 runs from the presets, the presets' budget,
    the full studies); only the tests' comments make it small."""
    sweep = blocks("ppo-vs-dqn.md")["1. Run the sweep"]
    (argv,) = sweep.commands
    assert argv[:3] == ["rl-lab", "-m", "experiment=compare_cartpole_steps"]
    assert not any(a.startswith(("runner.runs=", "runner.steps=", "runner.episodes=")) for a in argv)
    (compare,) = blocks("ppo-vs-dqn.md")["2. Compare them on env steps"].commands
    assert compare[0] == "rl-lab-compare" and "x=steps" in compare
    tune = blocks("tune-with-optuna.md")
    (study,) = tune["1. A first study"].commands
    assert "hydra.sweeper.n_trials=20" in study and "runner.runs=5" in study
    (preset,) = tune["4. The preset"].commands
    assert preset == ["rl-lab", "-m", "experiment=tune_dpoac_qtable"]


# ---------------------------------------------------------------------------------------------
# PPO against DQN

@pytest.fixture(scope="module")
def ppo_vs_dqn(tmp_path_factory):
    tmp = page_dir(tmp_path_factory, "ppo-vs-dqn")
    found = blocks("ppo-vs-dqn.md")
    ran = {title: run_block(block, tmp) for title, block in found.items() if block.overrides is not None}
    return tmp, found, ran


@pytest.mark.slow  # four rl-lab jobs, then two more and two compares: 90 s on 2 shared cores (AMD EPYC)
def test_ppo_vs_dqn_sweep_then_compare_on_env_steps(ppo_vs_dqn):
    tmp, found, ran = ppo_vs_dqn
    sweep = found["1. Run the sweep"]
    runs = int(override(sweep, "runner.runs"))
    client = MlflowClient(f"sqlite:///{tmp / 'outputs' / 'mlflow.db'}")
    sweep_dir = (tmp / "outputs" / "multirun" / "ppo-vs-dqn").resolve()
    jobs = [p for p in parents(client) if p.data.tags.get("rl_lab.sweep_dir") == str(sweep_dir)]
    # one MLflow parent per preset, each with its runs as children, all on the one step budget
    assert sorted(p.data.tags["rl_lab.agent"] for p in jobs) == sorted(["ppo", "a2c", "reinforce", "dqn"])
    for p in jobs:
        assert p.info.status == "FINISHED"
        assert p.data.params["runner.steps"] == override(sweep, "runner.steps")
        assert p.data.params["runner.runs"] == str(runs) and len(children_of(client, p)) == runs
        assert (sweep_dir / p.data.tags["rl_lab.job_num"] / "learning_curve.png").is_file()
    # the page's filter finds these four parents (and no compare run)
    (line,) = [ln for ln in (TUTORIALS / "ppo-vs-dqn.md").read_text().splitlines() if "LIKE '%ppo-vs-dqn'" in ln]
    query = re.search(r"`(tags\.rl_lab\.sweep_dir LIKE '%ppo-vs-dqn')`", line)[1]
    exp = client.get_experiment_by_name("rl-lab")
    matched = [r for r in client.search_runs([exp.experiment_id], query) if "mlflow.parentRunId" not in r.data.tags]
    assert {r.info.run_id for r in matched} == {p.info.run_id for p in jobs}

    # rl-lab-compare x=steps: the curves, the tables with the four agents, IQM and P(X > Y), logged
    (proc,) = ran["2. Compare them on env steps"]
    out = tmp / "outputs" / "compare" / "ppo-vs-dqn"
    for image in ("compare.png", "compare_iqm.png", "compare_profile.png"):
        assert (out / image).stat().st_size > 10_000, image
    md = (out / "compare.md").read_text()
    table = md.split("\n## ")[0]
    assert all(f"experiment={name}" in table for name in AGENTS), table
    assert "## IQM of the final scores" in md and "## Probability of improvement" in md
    assert all(f"P(> experiment={name})" in md for name in AGENTS)
    assert "IQM of the final scores" in proc.stdout and "probability of improvement P(row > column)" in proc.stdout
    assert f"{out.resolve() / 'compare.md'}" in proc.stdout or f"outputs/compare/ppo-vs-dqn/compare.md" in proc.stdout
    compares = [r for r in client.search_runs([exp.experiment_id], "tags.rl_lab.mode = 'compare'")]
    assert any(set(r.data.tags["rl_lab.compared"].split(",")) == {p.info.run_id for p in jobs} for r in compares)

    # just the two: PPO and DQN, compared the same way
    two_dir = (tmp / "outputs" / "multirun" / "ppo-vs-dqn-only").resolve()
    two = [p for p in parents(client) if p.data.tags.get("rl_lab.sweep_dir") == str(two_dir)]
    assert sorted(p.data.tags["rl_lab.agent"] for p in two) == ["dqn", "ppo"]
    only = found["Only PPO and DQN: the sweep"]
    assert {p.data.params["runner.steps"] for p in two} == {override(only, "runner.steps")}  # DQN's too: typed wins
    md = (tmp / "outputs" / "compare" / "ppo-vs-dqn-only" / "compare.md").read_text()
    assert "experiment=cartpole_ppo" in md and "experiment=cartpole_dqn" in md and "cartpole_a2c" not in md


# ---------------------------------------------------------------------------------------------
# Tune an agent with Optuna

@pytest.fixture(scope="module")
def tune(tmp_path_factory):
    pytest.importorskip("optuna")
    tmp = page_dir(tmp_path_factory, "tune")
    found = blocks("tune-with-optuna.md")
    ran = {title: run_block(block, tmp) for title, block in found.items() if block.overrides is not None}
    return tmp, found, ran


def study_of(tmp: Path, name: str):
    import optuna

    return optuna.load_study(study_name=name, storage=f"sqlite:///{tmp / 'outputs' / 'optuna.db'}")


@pytest.mark.slow  # four small Optuna sweeps (three studies) through rl-lab: 80 s on 2 shared cores (AMD EPYC)
def test_the_tutorials_studies_run_their_trials_and_print_the_best(tune):
    tmp, found, ran = tune
    client = MlflowClient(f"sqlite:///{tmp / 'outputs' / 'mlflow.db'}")
    by_study = {}
    for p in parents(client):
        by_study.setdefault(p.data.tags["rl_lab.study"], []).append(p)

    # 1: the search space from the command line, n_trials trials, the best printed
    first = found["1. A first study"]
    n = int(override(first, "hydra.sweeper.n_trials"))
    study = study_of(tmp, "tabular-q-cartpole")
    trials = study.trials[:n]  # block 2 added more since
    assert [t.state.name for t in trials] == ["COMPLETE"] * n
    assert all(set(t.params) == {"agent.alpha", "agent.gamma", "schedule.end"} for t in trials)
    best = max(trials, key=lambda t: t.value)
    (proc,) = ran["1. A first study"]
    assert f"{n} of {n} trials complete" in proc.stdout
    assert f"best trial {best.number}: final_return_mean = {best.value:g}" in proc.stdout
    assert "reproduce: rl-lab " in proc.stdout

    # 2: the same study continued: n_trials more, numbered on; the results file holds them all
    more = int(override(found["2. More trials in the same study"], "hydra.sweeper.n_trials"))
    assert [t.number for t in study.trials] == list(range(n + more))
    assert len(by_study["tabular-q-cartpole"]) == n + more
    (proc,) = ran["2. More trials in the same study"]
    assert f"{n + more} of {n + more} trials complete" in proc.stdout
    results = yaml.safe_load((tmp / "outputs" / "multirun" / "tune-tabular-q" / "optimization_results.yaml")
                             .read_text())
    assert results["best_trial"]["number"] == study.best_trial.number and results["n_complete"] == n + more

    # 3: greedy checks, the median pruner, and the best re-run at 20 runs
    pruned = found["3. Prune, and re-run the best on 20 runs"]
    m = int(override(pruned, "hydra.sweeper.n_trials"))
    study = study_of(tmp, "tabular-q-cartpole-pruned")
    assert len(study.trials) == m and {t.state.name for t in study.trials} <= {"COMPLETE", "PRUNED"}
    checks = sorted(study.best_trial.intermediate_values)
    every = int(override(pruned, "runner.eval_every"))
    assert checks and all(step % every == 0 for step in checks)  # reported at the greedy checks
    (proc,) = ran["3. Prune, and re-run the best on 20 runs"]
    assert f"best trial {study.best_trial.number}: eval_return_mean" in proc.stdout
    assert "re-run of the best with runner.runs=20" in proc.stdout
    (rerun,) = [p for p in by_study["tabular-q-cartpole-pruned"] if "rl_lab.rerun_of" in p.data.tags]
    assert rerun.data.tags["rl_lab.rerun_of"] == str(study.best_trial.number)
    assert rerun.data.params["runner.runs"] == "20" and len(children_of(client, rerun)) == 20

    # 4: the shipped preset, shrunk: its five-key space, one trial, and the re-run at 20 runs
    study = study_of(tmp, "tune_dpoac_qtable")
    assert len(study.trials) == int(override(found["4. The preset"], "hydra.sweeper.n_trials"))
    assert set(study.trials[0].params) == {"agent.bins", "agent.alpha", "agent.gamma", "schedule.end",
                                           "schedule.horizon"}
    (proc,) = ran["4. The preset"]
    assert "best trial 0: " in proc.stdout and "re-run of the best with runner.runs=20" in proc.stdout
