"""Shared helpers: compose configs the way `rl-lab` does, real sqlite stores."""

from __future__ import annotations

import atexit
import copy
import functools
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

import rl_lab  # noqa: F401  (registers envs and agents)
from rl_lab import checkpoint as ckpt
from rl_lab.callbacks.checkpoint import CheckpointCallback
from rl_lab.config import RLLabConfig, apply_typed_budget, register_configs, to_object

register_configs()

REPO = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=None)
def _composed(overrides: tuple[str, ...]):
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    apply_typed_budget(cfg, list(overrides))
    return cfg


@functools.lru_cache(maxsize=None)
def _validated(overrides: tuple[str, ...]) -> RLLabConfig:
    return to_object(_composed(overrides))


def compose_cfg(*overrides: str):
    """The DictConfig `rl-lab <overrides>` would run (the budget typed wins, as in rl_lab.cli).
    Hydra's composition takes about 0.12 s, and the tests compose the same overrides again and
    again: each list is composed once per test process, and every call gets its own copy."""
    return copy.deepcopy(_composed(tuple(overrides)))


def make_cfg(*overrides: str) -> RLLabConfig:
    """Composed and validated, as the CLI does before training (a copy of the cached one)."""
    return copy.deepcopy(_validated(tuple(overrides)))


@pytest.fixture
def one_torch_thread():
    """Bit-for-bit comparisons hold at equal thread settings; tiny ops run fastest on one thread."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


_TEMPLATE: list[Path] = []  # the empty store copied_store copies, made once per test process


def copied_store(path: Path) -> str:
    """A copy at ``path`` of an empty MLflow sqlite store (real and current: MLflow made it, with
    all its migrations, once per test process: about 4 s saved per store); its sqlite URI. For the
    tests whose subject is not a store's creation."""
    if not _TEMPLATE:
        from mlflow.tracking import MlflowClient

        folder = Path(tempfile.mkdtemp(prefix="rl-lab-mlflow-template-"))
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
        MlflowClient(f"sqlite:///{folder / 'mlflow.db'}").search_experiments(max_results=1)
        _TEMPLATE.append(folder / "mlflow.db")
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(_TEMPLATE[0], path)
    return f"sqlite:///{path}"


@pytest.fixture
def sqlite_uri(tmp_path: Path) -> str:
    return copied_store(tmp_path / "mlflow.db")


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


def pytest_configure(config):
    """One torch and one BLAS thread in each test process: pytest-xdist runs one process per
    core, and a second thread would only fight the other process for its core (the small
    products of these tests ran up to 10x slower so). A test that needs more sets them itself."""
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    threadpool_limits(1)
