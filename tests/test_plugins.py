"""Plugins end to end: the guide's own snippets as an installed package, its commands, broken and clashing plugins.

Each throwaway plugin is really built and installed by pip (a wheel with its
dist-info and entry points), but into a folder under ``tmp_path`` that the
``rl-lab`` subprocesses get on ``PYTHONPATH``, not into the shared venv:
nothing has to be uninstalled afterwards, a crashed test leaves nothing
behind, and a test run next to this one never sees a broken plugin.

The guide's commands are its own ``bash`` blocks, run as the page writes them with the
overrides of the ``<!-- test: ... -->`` comment before each (``tests/doc_commands.py``, the
tutorials' convention), in one working dir with rl-lab's default store, and with the plugin
on ``PYTHONPATH`` in place of the page's ``pip install -e`` (that block is marked skip). The
page's ``src/my_nets/q.py`` is installed with the plugin, so section 9's network is importable.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import numpy as np
import pandas as pd
import torch
from mlflow.tracking import MlflowClient
from tests.conftest import copied_store
from tests.doc_commands import blocks, fences, page_dir, run_block

REPO = Path(__file__).resolve().parents[1]
GUIDE = REPO / "docs" / "writing-a-plugin.md"
# a fenced block whose first line is `# file: <path>` is a file of the guide's plugin
FILE_MARK = re.compile(r"# file: (\S+)")
GUIDE_PROGRAMS = ("rl-lab", "rl-lab-info")  # what the guide's run blocks may call


def guide_files() -> dict[str, str]:
    files = {}
    for fence in fences(GUIDE):
        first, _, body = fence["body"].partition("\n")
        mark = FILE_MARK.fullmatch(first.strip())
        if mark:
            assert mark.group(1) not in files, f"the guide writes {mark.group(1)} twice"
            files[mark.group(1)] = body
    return files


def write_package(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def pip_install(package: Path, site: Path) -> Path:
    """Build and install ``package`` into ``site`` offline, with the venv's setuptools."""
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
         "--disable-pip-version-check", "--target", str(site), str(package)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return site


def plugin_env(sites: list[Path]) -> dict[str, str]:
    """The environment of a process that has the given plugin folders installed (on its sys.path)."""
    path = os.pathsep.join([*map(str, sites), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return {**os.environ, "PYTHONPATH": path, "HYDRA_FULL_ERROR": "0"}


def run(exe: str, *args: str, sites: list[Path], cwd: Path) -> subprocess.CompletedProcess:
    """An rl-lab console script with the given plugin folders installed."""
    return subprocess.run([str(Path(sys.executable).with_name(exe)), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300, env=plugin_env(sites))


def quick(*args: str) -> list[str]:
    """Overrides for a training run that only has to show it starts and finishes."""
    return [*args, "runner.runs=1", "runner.episodes=2", "runner.eval_episodes=0", "runner.progress=none",
            "tracking.enabled=false"]


@pytest.fixture(scope="module")
def guide_site(tmp_path_factory) -> Path:
    """The guide's plugin, written from its snippets and pip-installed."""
    root = tmp_path_factory.mktemp("guide")
    files = guide_files()
    assert {"pyproject.toml", "src/rl_lab_signq/agent.py", "src/hydra_plugins/rl_lab_signq_searchpath.py",
            "src/rl_lab_signq/env.py"} <= set(files)
    return pip_install(write_package(root / "rl-lab-signq", files), root / "site")


def throwaway(root: Path, name: str, entry_points: str, modules: dict[str, str]) -> Path:
    """A minimal pip-installable plugin package (no Hydra config)."""
    pyproject = f"""
        [build-system]
        requires = ["setuptools>=70.1"]
        build-backend = "setuptools.build_meta"

        [project]
        name = "{name}"
        version = "0.0.1"
        {entry_points}
    """
    files = {"pyproject.toml": textwrap.dedent(pyproject)}
    files |= {f"{mod}.py": textwrap.dedent(src) for mod, src in modules.items()}
    return write_package(root / name, files)


@pytest.fixture(scope="module")
def broken_site(tmp_path_factory) -> Path:
    """A plugin whose agent module needs a dependency that is not installed."""
    root = tmp_path_factory.mktemp("broken")
    pkg = throwaway(
        root, "rl-lab-test-broken",
        '[project.entry-points."rl_lab.agents"]\n        broken_agent = "rl_lab_test_broken:Agent"',
        {"rl_lab_test_broken": "import rl_lab_test_missing_dependency\n"},
    )
    return pip_install(pkg, root / "site")


@pytest.fixture(scope="module")
def clash_site(tmp_path_factory) -> Path:
    """A second package that registers the guide plugin's agent name."""
    root = tmp_path_factory.mktemp("clash")
    pkg = throwaway(
        root, "rl-lab-test-clash",
        '[project.entry-points."rl_lab.agents"]\n        sign_q = "rl_lab_test_clash:Agent"',
        {"rl_lab_test_clash": "Agent = None\n"},
    )
    return pip_install(pkg, root / "site")


def test_every_command_of_the_guide_is_run_or_says_why_not():
    """Every command on the page is in a titled bash block with its test comment, so none goes
    untested by accident; the page's other blocks are the plugin's files and its layout."""
    for fence in fences(GUIDE):
        info = (fence["info"].split() or [""])[0]
        assert info in ("bash", "python", "toml", "yaml", "text"), f"a ```{fence['info']} block: {fence['body'][:80]!r}"
        if info in ("python", "toml", "yaml"):
            assert FILE_MARK.fullmatch(fence["body"].partition("\n")[0].strip()), fence["body"][:80]
    found = blocks(GUIDE)
    assert [t for t, b in found.items() if b.overrides is None] == ["Once it is installed", "Install it"]
    for block in found.values():
        assert block.commands, block.title
        if block.overrides is not None:
            assert all(argv[0] in GUIDE_PROGRAMS for argv in block.commands), block.title
            assert all("=" in o for o in block.overrides), (block.title, block.spec)
    # what the reader types is full size; only the tests' comments make it small
    (train,) = found["Train it"].commands
    assert train == ["rl-lab", "agent=sign_q", "runner.runs=5", "runner.episodes=300", "schedule.horizon=5000"]
    assert found["Install it"].commands == [["pip", "install", "-e", "rl-lab-signq"]]
    files = guide_files()
    assert 'sign_q = "rl_lab_signq.agent:SignQ"' in files["pyproject.toml"]
    assert "/schema/agent/sign_q@_here_" in files["src/rl_lab_signq/conf/agent/sign_q.yaml"]


@pytest.fixture(scope="module")
def guide_dir(tmp_path_factory) -> Path:
    """The working dir of the guide's commands, with rl-lab's default store (outputs/mlflow.db)."""
    return page_dir(tmp_path_factory, "guide-commands")


def run_guide_block(title: str, site: Path, cwd: Path) -> list[subprocess.CompletedProcess]:
    return run_block(blocks(GUIDE)[title], cwd, env=plugin_env([site]), programs=GUIDE_PROGRAMS)


def test_guide_check_commands_list_the_plugin_and_its_config(guide_site, guide_dir):
    info, cfg, searchpath, plugins = run_guide_block("Check that rl-lab sees it", guide_site, guide_dir)
    rows = {tuple(line.split()[:5]) for line in info.stdout.splitlines()}
    assert ("agent", "sign_q", "rl-lab-signq", "0.1.0", "yes") in rows  # the page's comment shows this row
    assert ("agent", "expected_sarsa", "rl-lab-signq", "0.1.0", "yes") in rows
    assert ("env", "corridor", "rl-lab-signq", "0.1.0", "yes") in rows
    assert ("agent", "tabular_q", "rl-lab", "0.1.0", "yes") in rows
    assert "rl_lab_signq.agent:SignQ" in info.stdout
    assert "name: sign_q" in cfg.stdout and "alpha: 0.1" in cfg.stdout and "gamma: 0.99" in cfg.stdout
    assert re.search(r"rl-lab-signq\s*\|\s*pkg://rl_lab_signq.conf", searchpath.stdout), searchpath.stdout
    assert "RlLabSignQSearchPathPlugin" in plugins.stdout


def override(block, key: str) -> str:
    """The value the test gives ``key`` (the last one: it wins)."""
    return [o.split("=", 1)[1] for o in block.overrides if o.split("=", 1)[0] == key][-1]


def summary(proc: subprocess.CompletedProcess, client: MlflowClient):
    """The parent run, the curves and the saved-agents folder that an rl-lab summary names."""
    run_id = re.search(r"parent run (\w+) ", proc.stdout)[1]
    curves = pd.read_csv(re.search(r"^  curves: (\S+)$", proc.stdout, re.M)[1])
    agents = Path(re.search(r"^  agents: (\S+) ", proc.stdout, re.M)[1])
    return client.get_run(run_id), curves, agents


def children(client: MlflowClient, parent) -> list:
    return client.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{parent.info.run_id}'")


@pytest.mark.slow  # the guide's five training commands, rl-lab processes into MLflow: 47 s on 2 shared cores (AMD EPYC)
def test_guide_training_commands_run_into_mlflow(guide_site, guide_dir):
    found = blocks(GUIDE)
    client = MlflowClient(f"sqlite:///{guide_dir / 'outputs' / 'mlflow.db'}")

    def ran(title):
        (proc,) = run_guide_block(title, guide_site, guide_dir)
        runs, episodes = int(override(found[title], "runner.runs")), int(override(found[title], "runner.episodes"))
        parent, curves, agents = summary(proc, client)
        assert parent.info.status == "FINISHED" and len(children(client, parent)) == runs
        assert sorted(curves.groupby("run").size()) == [episodes] * runs  # one row per run and episode
        return proc, parent, curves, agents

    # section 6: the numpy agent on CartPole
    proc, parent, curves, agents = ran("Train it")
    assert "rl-lab: sign_q on cartpole, 2 runs x 20 episodes" in proc.stdout
    assert parent.data.tags["rl_lab.agent"] == "sign_q" and parent.data.params["schedule.horizon"] == "5000"
    assert all(eps.is_monotonic_decreasing for _, eps in curves.groupby("run")["epsilon"])  # the linear schedule
    assert sorted(p.name for p in agents.iterdir()) == ["run-0.npz", "run-1.npz"]
    assert np.load(agents / "run-0.npz")["q_RSA"].shape == (16, 2)  # 4 signs, 2 actions: run 0's table

    # section 7: on the plugin's env; reward -1 per step, so each return is minus its length (at most 100)
    proc, parent, curves, _ = ran("Train on the corridor")
    assert "rl-lab: sign_q on corridor, 2 runs x 10 episodes" in proc.stdout
    assert parent.data.tags["rl_lab.env"] == "corridor"
    assert parent.data.params["env.max_steps"] == "100" and parent.data.params["env.noise"] == "0.02"
    assert (curves["return"] == -curves["length"]).all() and curves["length"].max() <= 100
    assert -100 <= parent.data.metrics["final_return_mean"] < 0

    # section 9: DQN on the page's own torch module; its saved agent holds GatedQ's parameter names
    proc, parent, _, agents = ran("DQN on your network")
    assert "rl-lab: dqn on cartpole, 2 runs x 10 episodes" in proc.stdout
    assert parent.data.params["agent.network._target_"] == "my_nets.q.GatedQ"
    saved = torch.load(agents / "run-0.pt", weights_only=True)
    assert saved["gate.weight"].shape == (32, 4) and saved["out.weight"].shape == (2, 32)  # width=32
    assert int(saved["updates_R"]) > 0  # it trained past agent.learning_starts

    # section 10: the page's callback logged at episodes 2 and 4 of the slowest run, a count of runs each time
    proc, parent, _, agents = ran("Train with the callback")
    assert "rl-lab: sign_q on corridor, 2 runs x 5 episodes" in proc.stdout
    logged = client.get_metric_history(parent.info.run_id, "runs_at_full_length")
    assert sorted(m.step for m in logged) == [2, 4] and all(m.value in (0.0, 1.0, 2.0) for m in logged)
    assert {a.path for a in client.list_artifacts(parent.info.run_id, "agents")} == {"agents/run-0.npz",
                                                                                      "agents/run-1.npz"}

    # section 11: the torch agent on the kit, exploring with the runner's epsilon schedule
    proc, parent, curves, _ = ran("Train expected SARSA")
    assert "rl-lab: expected_sarsa on cartpole, 2 runs x 10 episodes" in proc.stdout
    assert parent.data.params["schedule.horizon"] == "20000"
    assert curves["epsilon"].between(0.0, 1.0, inclusive="right").all() and curves["epsilon"].min() < 1.0
    assert np.isfinite(parent.data.metrics["final_return_mean"])


@pytest.mark.slow  # an rl-lab process with checkpoints every episode: make e2e
def test_guide_env_trains_through_a_checkpoint(guide_site, tmp_path):
    """Checkpoints capture the env too; a plugin env built with gymnasium.make_vec must survive one.

    The runner's periodic checkpoint (every ``runner.checkpoint_every`` episodes,
    default 100) calls ``env.get_state()``, which Gymnasium's own vector envs do
    not have: either the env contract and the guide's env grow get_state /
    set_state, or the runner checkpoints such envs without their state.
    """
    proc = run("rl-lab", *quick("agent=sign_q", "env=corridor", "runner.checkpoint_every=1"), sites=[guide_site],
               cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_broken_plugin_fails_with_one_line_and_the_rest_keeps_working(broken_site, guide_site, tmp_path):
    sites = [broken_site, guide_site]
    # the broken package ships no config option, so select its name through a built-in's option
    proc = run("rl-lab", *quick("agent=random", "agent.name=broken_agent"), sites=sites, cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines == [
        "rl-lab: error: agent 'broken_agent' from 'rl-lab-test-broken' failed to load (rl_lab_test_broken:Agent): "
        "ModuleNotFoundError: No module named 'rl_lab_test_missing_dependency'"
    ], proc.stderr
    # another agent trains, here a built-in one on the other plugin's env (with the env's default bins)
    proc = run("rl-lab", *quick("agent=tabular_q", "env=corridor"), sites=sites, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "rl-lab: tabular_q on corridor, 1 runs x 2 episodes" in proc.stdout
    info = run("rl-lab-info", "--check", sites=sites, cwd=tmp_path)
    assert info.returncode == 1
    broken = [line for line in info.stdout.splitlines() if line.split()[:2] == ["agent", "broken_agent"]]
    assert len(broken) == 1 and "MISSING" in broken[0]
    assert "FAILED: agent 'broken_agent' from 'rl-lab-test-broken' failed to load" in broken[0]
    assert "no Hydra config option for: agent=broken_agent" in info.stdout


def test_two_packages_registering_one_name_is_an_error_naming_both(clash_site, guide_site, tmp_path):
    sites = [clash_site, guide_site]
    proc = run("rl-lab", *quick("agent=sign_q", "env=corridor"), sites=sites, cwd=tmp_path)
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("rl-lab: error: agent 'sign_q' is registered twice: by ")
    assert "'rl-lab-signq'" in line and "'rl-lab-test-clash'" in line and "uninstall one of them" in line
    info = run("rl-lab-info", sites=sites, cwd=tmp_path)
    assert info.returncode == 2 and "'rl-lab-test-clash'" in info.stderr and "Traceback" not in info.stderr


# the guide's torch agent (section 11), trained in a process that sees the installed plugin:
# reproducible, batch-invariant, and bit-identical after a checkpoint and restore
KIT_AGENT_CHECKS = r"""
import json, sys, tempfile
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, sys.argv[1])
from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

SMALL = ["agent=expected_sarsa", "agent.learning_starts=50", "agent.batch_size=16", "agent.target_update_interval=20",
         "agent.network.hidden=[16]", "schedule.horizon=1000", "runner.episodes=null"]

def train(*overrides, runs=3, steps=200, callbacks=(), state=None):
    built = build(make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", *overrides))
    runner = Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                    seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)
    if state is not None:
        runner.restore(state)
    return built.agent, runner.run()

a3, r3 = train()
again, r3b = train()
a2, r2 = train("runner.seed=1", runs=2)
n = r2.episodes_R[1]
checks = RecordedCheckpoints(Path(tempfile.mkdtemp()), every=5)
ref_agent, ref = train(runs=2, callbacks=[checks])
state = checks.saved[0]
resumed_agent, resumed = train(runs=2, state=state)
print(json.dumps({
    "type": type(a3).__name__, "updates": a3.gradient_steps, "epsilon_seen": float(a3.epsilon_R[0]),
    "reproducible": bool(torch.equal(a3.q_p, again.q_p) and np.array_equal(r3.returns_RE, r3b.returns_RE, equal_nan=True)),
    "batch_invariant": bool(torch.equal(a3.q_p[2], a2.q_p[1]) and np.array_equal(r3.returns_RE[2, :n], r2.returns_RE[1, :n])),
    "resume_from_step": int(state["agent"]["vector_steps"]),
    "resumed_equal": bool(np.array_equal(resumed.returns_RE, ref.returns_RE, equal_nan=True)
                          and torch.equal(resumed_agent.q_p, ref_agent.q_p)),
}))
"""


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_guide_torch_agent_on_the_kit_reproduces_batch_invariant_and_resumes(guide_site, tmp_path):
    files = guide_files()
    lines = sum(len(files[f].splitlines()) for f in ("src/rl_lab_signq/esarsa.py",
                                                     "src/rl_lab_signq/conf/agent/expected_sarsa.yaml"))
    assert lines <= 120, lines  # the guide's promise: a torch agent on the kit is its loss and its update
    proc = subprocess.run([sys.executable, "-c", KIT_AGENT_CHECKS, str(guide_site)], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["type"] == "ExpectedSarsa" and got["updates"] > 100  # 200 steps, 50 of them random
    assert 0.0 < got["epsilon_seen"] < 1.0  # learn was given the schedule's epsilon of its step
    assert got["reproducible"] and got["batch_invariant"] and got["resumed_equal"], got
    assert 0 < got["resume_from_step"] < 200
