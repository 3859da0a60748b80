"""Plugins end to end: the guide's own snippets as an installed package, broken and clashing plugins.

Each throwaway plugin is really built and installed by pip (a wheel with its
dist-info and entry points), but into a folder under ``tmp_path`` that the
``rl-lab`` subprocesses get on ``PYTHONPATH``, not into the shared venv:
nothing has to be uninstalled afterwards, a crashed test leaves nothing
behind, and a test run next to this one never sees a broken plugin.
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
from mlflow.tracking import MlflowClient
from tests.conftest import copied_store

REPO = Path(__file__).resolve().parents[1]
GUIDE = REPO / "docs" / "writing-a-plugin.md"
# a fenced block whose first line is `# file: <path>` is a file of the guide's plugin
FENCE = re.compile(r"^```[\w-]*\n(.*?)^```$", re.M | re.S)
FILE_MARK = re.compile(r"# file: (\S+)")


def guide_files() -> dict[str, str]:
    files = {}
    for block in FENCE.findall(GUIDE.read_text()):
        first, _, body = block.partition("\n")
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


def run(exe: str, *args: str, sites: list[Path], cwd: Path) -> subprocess.CompletedProcess:
    """An rl-lab console script with the given plugin folders installed (on its sys.path)."""
    path = os.pathsep.join([*map(str, sites), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env = {**os.environ, "PYTHONPATH": path, "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([str(Path(sys.executable).with_name(exe)), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300, env=env)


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


def test_guide_commands_match_its_snippets():
    text = GUIDE.read_text()
    files = guide_files()
    assert "rl-lab agent=sign_q env=corridor" in text
    assert 'sign_q = "rl_lab_signq.agent:SignQ"' in files["pyproject.toml"]
    assert "/schema/agent/sign_q@_here_" in files["src/rl_lab_signq/conf/agent/sign_q.yaml"]


@pytest.mark.slow  # rl-lab subprocesses end to end into MLflow, 10-15 s: make e2e
def test_guide_plugin_agent_and_env_run_into_mlflow(guide_site, tmp_path):
    uri = copied_store(tmp_path / "m.db")
    proc = run("rl-lab", "agent=sign_q", "env=corridor", "runner.runs=2", "runner.episodes=5",
               "runner.eval_episodes=2", "runner.progress=none", f"tracking.uri={uri}",
               "runner.callbacks=[{_target_: rl_lab_signq.callbacks.LogLongEpisodes, every: 2}]",  # the guide's
               sites=[guide_site], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "rl-lab: sign_q on corridor, 2 runs x 5 episodes" in proc.stdout
    client = MlflowClient(uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 1 and len(runs) == 3
    parent = parents[0]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(children) == 2
    assert parent.data.tags["rl_lab.agent"] == "sign_q" and parent.data.tags["rl_lab.env"] == "corridor"
    assert parent.data.params["agent.alpha"] == "0.1" and parent.data.params["env.max_steps"] == "100"
    # reward -1 per step: each episode's return is minus its length, at most 100 steps
    assert -100 <= parent.data.metrics["final_return_mean"] < 0
    saved = {a.path for a in client.list_artifacts(parent.info.run_id, "agents")}
    assert saved == {"agents/run-0.npz", "agents/run-1.npz"}
    # the guide's callback logged at episodes 2 and 4 of the slowest run, a count of runs each time
    logged = client.get_metric_history(parent.info.run_id, "runs_at_full_length")
    assert sorted(m.step for m in logged) == [2, 4] and all(m.value in (0.0, 1.0, 2.0) for m in logged)


def test_guide_plugin_is_listed_with_its_package_and_config(guide_site, tmp_path):
    proc = run("rl-lab-info", sites=[guide_site], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = {tuple(line.split()[:5]) for line in proc.stdout.splitlines()}
    assert ("agent", "sign_q", "rl-lab-signq", "0.1.0", "yes") in rows
    assert ("env", "corridor", "rl-lab-signq", "0.1.0", "yes") in rows
    assert ("agent", "tabular_q", "rl-lab", "0.1.0", "yes") in rows
    cfg = run("rl-lab", "--cfg", "job", "agent=sign_q", "env=corridor", "env.noise=0.5", sites=[guide_site],
              cwd=tmp_path)
    assert cfg.returncode == 0, cfg.stderr
    assert "name: sign_q" in cfg.stdout and "noise: 0.5" in cfg.stdout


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
