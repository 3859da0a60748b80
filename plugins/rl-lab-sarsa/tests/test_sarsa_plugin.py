"""The installed plugin, as rl-lab sees it: entry point, lazy import, Hydra config, CLI to MLflow.

These need rl-lab-sarsa installed (`pip install -e plugins/rl-lab-sarsa`;
rl-lab's `make test` does it) and run the real `rl-lab` console script.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from importlib import metadata
from pathlib import Path

try:
    metadata.distribution("rl-lab-sarsa")
except metadata.PackageNotFoundError:  # a clear collection error, not twenty obscure failures
    raise RuntimeError("rl-lab-sarsa is not installed: pip install -e plugins/rl-lab-sarsa (make test does it)")


def cli(*args: str, cwd: Path, exe: str = "rl-lab") -> subprocess.CompletedProcess:
    path = Path(sys.executable).with_name(exe)
    return subprocess.run([str(path), *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "HYDRA_FULL_ERROR": "0"})


def test_entry_point_registers_sarsa_with_its_package():
    from rl_lab import registry

    entry = registry.agents.entry("sarsa")
    assert entry.provider == "rl-lab-sarsa"
    assert entry.entry_point == "rl_lab_sarsa.agent:Sarsa"


def test_agent_module_is_imported_only_when_sarsa_is_used(tmp_path):
    """Importing rl_lab, listing agents and composing configs (even agent=sarsa) import no agent code."""
    script = textwrap.dedent(
        """
        import sys
        from hydra import compose, initialize_config_module
        import rl_lab
        from rl_lab import registry
        from rl_lab.config import register_configs
        register_configs()
        assert "sarsa" in registry.agents.names()
        with initialize_config_module("rl_lab.conf", version_base="1.3"):
            compose("config")
            assert "hydra_plugins.rl_lab_sarsa_searchpath" in sys.modules  # Hydra did scan it
            assert compose("config", overrides=["agent=sarsa"]).agent.name == "sarsa"
        assert "rl_lab_sarsa.agent" not in sys.modules, "composing imported the agent"
        registry.agents.load("sarsa")
        assert "rl_lab_sarsa.agent" in sys.modules
        print("lazy ok")
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "lazy ok" in proc.stdout


def test_other_hydra_apps_do_not_get_an_agent_group(tmp_path):
    """The search-path plugin only extends rl-lab's own config search path."""
    from hydra import initialize_config_dir, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    def agent_options():
        return GlobalHydra.instance().config_loader().get_group_options("agent")

    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        assert {"sarsa", "tabular_q"} <= set(agent_options())
    (tmp_path / "config.yaml").write_text("x: 1\n")
    with initialize_config_dir(str(tmp_path), version_base="1.3"):
        assert agent_options() == []


def test_cfg_job_shows_the_plugin_config(tmp_path):
    proc = cli("--cfg", "job", "agent=sarsa", "agent.alpha=0.2", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "name: sarsa" in proc.stdout and "alpha: 0.2" in proc.stdout and "bins: null" in proc.stdout


@pytest.mark.slow  # an rl-lab process into MLflow: make e2e
def test_tiny_experiment_lands_in_mlflow_like_a_builtin(tmp_path):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'm.db'}"
    proc = cli("agent=sarsa", "env=cartpole", "runner.runs=2", "runner.episodes=5", "runner.eval_episodes=3",
               "runner.progress=none", f"tracking.uri={uri}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "rl-lab: sarsa on cartpole, 2 runs x 5 episodes" in proc.stdout
    client = MlflowClient(uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parents[0].info.run_id]
    assert len(parents) == 1 and len(children) == 2 and len(runs) == 3
    parent = parents[0]
    assert parent.data.tags["rl_lab.agent"] == "sarsa"
    assert parent.data.params["agent.alpha"] == "0.1" and parent.data.params["agent.bins"] == "None"
    assert {"final_return_mean", "eval_return_mean"} <= set(parent.data.metrics)
    assert all("episode_return" in c.data.metrics for c in children)
    saved = {a.path for a in client.list_artifacts(parent.info.run_id, "agents")}
    assert saved == {"agents/run-0.npz", "agents/run-1.npz"}
    assert any(a.path == "value_slice.png" for a in client.list_artifacts(parent.info.run_id))
