"""rl-lab-compare's aggregate views (Agarwal et al. 2021, rliable): IQM with stratified bootstrap
CIs, performance profiles and the probability of improvement; the compare_cartpole_steps preset."""

from __future__ import annotations

import dataclasses
import sys
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import yaml
from mlflow.tracking import MlflowClient

from rl_lab import compare as cmp
from rl_lab.compare import CompareError, compare, parse_args
from tests.conftest import REPO, copied_store, make_cfg, rl_lab_cli

PRESETS = ["cartpole_ppo", "cartpole_a2c", "cartpole_reinforce", "cartpole_dqn"]


def pairs_above(x, y):
    """P(X > Y) by counting the pairs, a tie a half; and the tied pairs' fraction."""
    greater = sum(a > b for a in x for b in y)
    ties = sum(a == b for a in x for b in y)
    return (greater + 0.5 * ties) / (len(x) * len(y)), ties / (len(x) * len(y))


def test_iqm_of_one_to_eight_is_the_mean_of_the_middle_half():
    iqm = cmp.iqm_estimates({"a": np.arange(1.0, 9.0)[:, None]}, reps=500)
    row = iqm.iloc[0]
    assert row["iqm"] == pytest.approx((3 + 4 + 5 + 6) / 4)
    assert (row["runs"], row["tasks"], row["min"], row["max"]) == (8, 1, 1.0, 8.0)
    assert 1.0 <= row["iqm_ci_low"] < 4.5 < row["iqm_ci_high"] <= 8.0
    # runs x tasks: the trimmed mean of all 16 scores (rliable's aggregate_iqm), here 5..12's middle half
    two_tasks = np.stack([np.arange(1.0, 9.0), np.arange(9.0, 17.0)], axis=1)
    assert cmp.iqm_estimates({"b": two_tasks}, reps=100).iloc[0]["iqm"] == pytest.approx(np.mean(np.arange(5, 13)))


def test_probability_of_improvement_counts_pairs_with_ties_as_half():
    x, y = [1.0, 2.0, 3.0], [2.0, 2.0, 0.0]
    # X > Y: (1,0) (2,0) (3,2) (3,2) (3,0) = 5 of 9; ties (2,2) (2,2) = 2 of 9 -> 5/9 + 1/9
    assert pairs_above(x, y) == (pytest.approx(6 / 9), pytest.approx(2 / 9))
    scores = {"x": np.array(x)[:, None], "y": np.array(y)[:, None]}
    table = cmp.improvement_probabilities(scores, reps=500).set_index(["x", "y"])
    assert table.loc[("x", "y"), "p"] == pytest.approx(6 / 9)
    assert table.loc[("y", "x"), "p"] == pytest.approx(3 / 9)  # (2,1) (2,1) strictly, and the ties' half
    assert table["p_tie"].tolist() == pytest.approx([2 / 9, 2 / 9])
    strict = table["p"] - table["p_tie"] / 2
    assert strict.sum() == pytest.approx(1 - 2 / 9)  # P(X > Y) + P(Y > X) = 1 - P(tie), strictly
    assert ((table["ci_low"] >= 0) & (table["ci_low"] <= table["ci_high"]) & (table["ci_high"] <= 1)).all()
    matrix = cmp.improvement_matrix(table.reset_index(), ["x", "y"])
    assert matrix.loc["x", "y"] == pytest.approx(6 / 9) and np.isnan(matrix.loc["x", "x"])


def test_probability_of_improvement_is_rliables_and_averages_tasks():
    _, metrics = cmp.load_rliable()
    rng = np.random.default_rng(3)
    for _ in range(50):  # small integer scores: many ties, runs of unequal number
        s_x = rng.integers(0, 4, size=(rng.integers(1, 6), 3)).astype(float)
        s_y = rng.integers(0, 4, size=(rng.integers(1, 6), 3)).astype(float)
        by_hand = np.mean([pairs_above(s_x[:, t], s_y[:, t])[0] for t in range(3)])
        assert cmp.probability_of_improvement(s_x, s_y) == pytest.approx(by_hand)
        assert metrics.probability_of_improvement(s_x, s_y) == pytest.approx(by_hand)


def test_performance_profile_is_the_fraction_of_runs_above_each_threshold():
    s = np.arange(1.0, 9.0)[:, None]
    profile = cmp.performance_profiles({"a": s}, np.array([0.0, 4.5, 8.0]), reps=300)["a"]
    assert profile["fraction"].tolist() == [1.0, 0.5, 0.0]
    assert (profile["low"] <= profile["fraction"]).all() and (profile["fraction"] <= profile["high"]).all()
    assert profile.loc[0, "low"] == profile.loc[0, "high"] == 1.0  # every resample: all 8 above 0



def test_performance_profiles_are_rliables_own_to_1e_12():
    """rl-lab's profile function (every tau at once) against rliable's default one
    (``library.create_performance_profile``: ``score_distributions``, tau by tau) on random
    (runs, tasks) matrices of unequal run counts, some taus equal to scores: under the same seed
    the bootstrap resamples are the same, so the fractions and both CI bounds agree within 1e-12."""
    library, _ = cmp.load_rliable()
    rng = np.random.default_rng(11)
    scores = {"a": rng.normal(0.0, 1.0, size=(7, 3)), "b": np.round(rng.normal(0.5, 1.0, size=(12, 3)), 1)}
    taus = np.concatenate([np.linspace(-2.5, 2.5, 21), scores["a"][:2, 0], [0.5]])
    ours = cmp.performance_profiles(scores, taus, confidence=0.9, reps=400, seed=5)
    for name, s_RT in scores.items():
        with cmp.seeded(5):
            profile, interval = library.create_performance_profile({name: s_RT}, taus, reps=400,
                                                                   confidence_interval_size=0.9)
        np.testing.assert_allclose(ours[name]["fraction"], profile[name], rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours[name]["low"], interval[name][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours[name]["high"], interval[name][1], rtol=0, atol=1e-12)
        assert ours[name]["tau"].tolist() == taus.tolist()

def test_seeded_bootstrap_is_reproducible_and_leaves_numpy_alone():
    scores = {"a": np.array([[1.0], [5.0], [2.0], [9.0], [4.0]]), "b": np.array([[3.0], [3.5], [8.0], [0.0]])}
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = cmp.improvement_probabilities(scores, reps=300, seed=0)
    assert np.array_equal(np.random.get_state()[1], before)  # the global generator is restored
    pd.testing.assert_frame_equal(first, cmp.improvement_probabilities(scores, reps=300, seed=0))
    pd.testing.assert_frame_equal(cmp.iqm_estimates(scores, reps=300, seed=7), cmp.iqm_estimates(scores, reps=300, seed=7))
    other = cmp.iqm_estimates(scores, reps=300, seed=8)
    assert not np.allclose(other[["iqm_ci_low", "iqm_ci_high"]], cmp.iqm_estimates(scores, reps=300, seed=7)[
        ["iqm_ci_low", "iqm_ci_high"]])
    # each experiment's estimate is seeded on its own: adding one changes no other's CI
    alone = cmp.iqm_estimates({"b": scores["b"]}, reps=300, seed=7)
    assert alone.iloc[0].to_dict() == cmp.iqm_estimates(scores, reps=300, seed=7).iloc[1].to_dict()


def fake_parent(run_id, env_id, overrides, finals):
    children = [SimpleNamespace(data=SimpleNamespace(tags={"rl_lab.run_index": str(k)},
                                                     metrics={} if v is None else {"final_return_mean": v}))
                for k, v in enumerate(finals)]
    parent = SimpleNamespace(info=SimpleNamespace(run_id=run_id, experiment_id="1"),
                             data=SimpleNamespace(tags={"rl_lab.env_id": env_id, "rl_lab.overrides": overrides}))
    return parent, children


def test_several_envs_are_tasks_of_a_score_matrix_normalised_per_task():
    made = [fake_parent("p1", "CartPole-v1", "agent=ppo env=cartpole", [100.0, 500.0, None]),  # a failed run
            fake_parent("p2", "Acrobot-v1", "agent=ppo env=gym env.id=Acrobot-v1", [-500.0, -100.0]),
            fake_parent("p3", "CartPole-v1", "agent=a2c env=cartpole", [300.0, 300.0]),
            fake_parent("p4", "Acrobot-v1", "agent=a2c env=gym env.id=Acrobot-v1", [-300.0, -200.0])]
    by_id = {p.info.run_id: c for p, c in made}
    client = SimpleNamespace(search_runs=lambda ids, filter_string, max_results: by_id[filter_string.split("'")[1]])
    parents = [p for p, _ in made]
    scores, tasks, note, name_of = cmp.score_matrices(client, parents, ["unused"] * 4, None)
    assert tasks == ["Acrobot-v1", "CartPole-v1"] and "min-max normalised" in note
    assert name_of == {"p1": "agent=ppo", "p2": "agent=ppo", "p3": "agent=a2c", "p4": "agent=a2c"}
    np.testing.assert_allclose(scores["agent=ppo"], [[0.0, 0.0], [1.0, 1.0]])  # Acrobot -500..-100, CartPole 100..500
    np.testing.assert_allclose(scores["agent=a2c"], [[0.5, 0.5], [0.75, 0.5]])
    with pytest.raises(CompareError, match="every experiment on every env"):
        cmp.score_matrices(client, parents[:3], ["unused"] * 3, None)


def test_a_missing_rliable_is_one_line_naming_the_extra(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "rliable", None)  # import rliable -> ImportError
    with pytest.raises(SystemExit) as exit_:
        cmp.main(["runs=abc", f"tracking_uri=sqlite:///{tmp_path / 'm.db'}"])
    err = capsys.readouterr().err.strip()
    assert exit_.value.code == 2 and "\n" not in err
    assert err.startswith("rl-lab-compare: error:") and "pip install 'rl-lab[compare]'" in err
    assert "aggregates=false" in err


@pytest.mark.parametrize("argv,match", [(["runs=a", "aggregates=maybe"], "aggregates=maybe"),
                                        (["runs=a", "seed=-1"], "seed=-1"), (["runs=a", "reps=0"], "reps=0")])
def test_bad_aggregate_arguments(argv, match):
    with pytest.raises(CompareError, match=match):
        parse_args(argv)


def test_the_preset_gives_four_tuned_agents_one_step_budget():
    """Each job of `rl-lab -m experiment=compare_cartpole_steps`, composed with the overrides its
    sweep gives it, is a valid config: the four presets' agents, runner.steps=100000 each."""
    params = yaml.safe_load((REPO / "conf/experiment/compare_cartpole_steps.yaml").read_text())["hydra"]["sweeper"]["params"]
    assert params["+experiment@_global_"].split(",") == PRESETS
    seen = {}
    for preset in PRESETS:
        cfg = make_cfg(f"+experiment@_global_={preset}", f"runner.steps={params['runner.steps']}",
                       "experiment=compare_cartpole_steps")
        own = make_cfg(f"experiment={preset}")
        assert (cfg.runner.steps, cfg.runner.episodes, cfg.env.name) == (100000, None, "cartpole")
        assert (cfg.runner.runs, cfg.runner.envs_per_run) == (20, own.runner.envs_per_run)
        # the preset's agent, its decays over the step budget (horizon: ${runner.steps}) over the common one
        mine, theirs = dataclasses.asdict(cfg.agent), dataclasses.asdict(own.agent)
        for key in ("lr", "clip_range", "ent_coef"):
            if isinstance(theirs.get(key), dict) and theirs[key]["horizon"] == own.runner.steps:
                assert mine[key]["horizon"] == 100000, (preset, key)
                mine[key] = theirs[key]
        assert mine == theirs
        seen[preset] = cfg.agent.name
    assert seen == dict(zip(PRESETS, ["ppo", "a2c", "reinforce", "dqn"]))



@pytest.mark.parametrize("preset, env, episodes, agents", [
    ("compare_cartpole", "cartpole", 1000, ["tabular_q", "linear_q", "dqn", "random", "heuristic"]),
    ("compare_dpoac", "dpoac", 2000, ["tabular_q", "linear_q", "dqn", "random", "heuristic", "lqr"]),
])
def test_the_episode_presets_sweep_their_agents_on_one_env_and_budget(preset, env, episodes, agents):
    """Each job of `rl-lab -m experiment=<preset>`, composed with the agent its sweep gives it, is a
    valid config: the agents the preset's comment names, one env, the linear schedule, 20 runs of the
    same episode budget."""
    params = yaml.safe_load((REPO / f"conf/experiment/{preset}.yaml").read_text())["hydra"]["sweeper"]["params"]
    assert params == {"agent": ",".join(agents)}
    for agent in agents:
        cfg = make_cfg(f"experiment={preset}", f"agent={agent}")
        assert (cfg.agent.name, cfg.env.name, cfg.schedule.name) == (agent, env, "linear")
        assert (cfg.runner.runs, cfg.runner.episodes, cfg.runner.steps) == (20, episodes, None)

@pytest.mark.slow  # four rl-lab jobs in one Hydra multirun, then rl-lab-compare: about 30 s on 2 cores
def test_compare_cartpole_steps_multirun_then_aggregates(tmp_path):
    uri = copied_store(tmp_path / "m.db")
    proc = rl_lab_cli("-m", "experiment=compare_cartpole_steps", "runner.runs=4", "runner.steps=300",
                      "runner.eval_episodes=0", "runner.progress=none", f"tracking.uri={uri}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    sweep_dir = next((tmp_path / "outputs" / "multirun").glob("*/*"))
    res = compare(parse_args([f"sweep={sweep_dir}", f"tracking_uri={uri}", "x=steps", f"out={tmp_path / 'cmp'}",
                              "reps=500"]))
    names = {f"experiment={p}" for p in PRESETS}

    # the four experiments, on one budget, each with its runs' final scores from MLflow
    client = MlflowClient(uri)
    table = res["table"]
    assert set(table["label"]) == names and len(table) == 4
    finals = {}
    for row in table.itertuples():
        parent = client.get_run(row.run_ids)
        assert parent.data.params["runner.steps"] == "300"
        children = client.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{row.run_ids}'")
        finals[row.label] = np.array([c.data.metrics["final_return_mean"] for c in children])
        assert len(finals[row.label]) == 4
        assert row.final_return_iqm == pytest.approx(parent.data.metrics["final_return_iqm"])  # rliable's = rl-lab's

    # IQM: four rows, each within its experiment's observed [min, max]
    iqm = res["iqm"].set_index("label")
    assert set(iqm.index) == names
    for name, f in finals.items():
        assert f.min() <= iqm.loc[name, "iqm"] <= f.max()
        assert f.min() <= iqm.loc[name, "iqm_ci_low"] <= iqm.loc[name, "iqm_ci_high"] <= f.max()
        assert (iqm.loc[name, "min"], iqm.loc[name, "max"]) == (pytest.approx(f.min()), pytest.approx(f.max()))

    # probability of improvement: in [0, 1], each pair by hand, P(A>B) + P(B>A) = 1 - P(tie) strictly
    imp = res["improvement"].set_index(["x", "y"])
    assert len(imp) == 12
    assert ((imp[["p", "ci_low", "ci_high"]] >= 0) & (imp[["p", "ci_low", "ci_high"]] <= 1)).all().all()
    for (a, b), row in imp.iterrows():
        p, tie = pairs_above(finals[a], finals[b])
        assert (row["p"], row["p_tie"]) == (pytest.approx(p), pytest.approx(tie))
        back = imp.loc[(b, a)]
        assert (row["p"] - tie / 2) + (back["p"] - tie / 2) == pytest.approx(1 - tie)

    # the outputs: compare.csv and compare.md hold them, the images exist and are logged with the table
    csv = pd.read_csv(res["csv"])
    assert {f"P(> {n})" for n in names} <= set(csv.columns)
    assert {"final_return_iqm", "final_return_iqm_ci_low", "final_return_iqm_ci_high"} <= set(csv.columns)
    md = res["markdown"].read_text()
    assert "## IQM of the final scores" in md and "## Probability of improvement" in md
    assert all(n in md for n in names)
    for image in ("compare.png", "compare_iqm.png", "compare_profile.png"):
        assert (tmp_path / "cmp" / image).stat().st_size > 10_000
    assert {a.path for a in client.list_artifacts(res["run_id"])} == {
        "compare.png", "compare_iqm.png", "compare_profile.png", "compare.csv", "compare.md", "compare_improvement.csv"}
    # a second compare, same seed: the same numbers
    again = compare(parse_args([f"sweep={sweep_dir}", f"tracking_uri={uri}", "x=steps", f"out={tmp_path / 'cmp2'}",
                                "reps=500", "log=false"]))
    pd.testing.assert_frame_equal(again["improvement"], res["improvement"])
    pd.testing.assert_frame_equal(again["iqm"], res["iqm"])
