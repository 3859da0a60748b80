"""Shared helpers: compose configs the way `rl-lab` does, real sqlite stores."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

import rl_lab  # noqa: F401  (registers envs and agents)
from rl_lab import checkpoint as ckpt
from rl_lab.callbacks.checkpoint import CheckpointCallback
from rl_lab.config import RLLabConfig, apply_typed_budget, register_configs, to_object

register_configs()

REPO = Path(__file__).resolve().parents[1]


def compose_cfg(*overrides: str):
    """The DictConfig `rl-lab <overrides>` would run (the budget typed wins, as in rl_lab.cli)."""
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    apply_typed_budget(cfg, list(overrides))
    return cfg


def make_cfg(*overrides: str) -> RLLabConfig:
    """Composed and validated, as the CLI does before training."""
    return to_object(compose_cfg(*overrides))


@pytest.fixture
def one_torch_thread():
    """Bit-for-bit comparisons hold at equal thread settings; tiny ops run fastest on one thread."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def sqlite_uri(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def rl_lab_cli(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the installed `rl-lab` console script as a user would."""
    exe = Path(sys.executable).with_name("rl-lab")
    env = {**os.environ, "HYDRA_FULL_ERROR": "0"}
    return subprocess.run(
        [str(exe), *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )


class RecordedCheckpoints(CheckpointCallback):
    """The real checkpoint callback (files in ``directory``); each checkpoint's runner state
    is also read back from disk and kept, in order, in ``saved``."""

    def __init__(self, directory: Path, **kwargs):
        super().__init__(directory, **kwargs)
        self.saved: list[dict] = []

    def save(self, runner) -> str:
        path = super().save(runner)
        self.saved.append(ckpt.load_file(path)["runner"])
        return path
