"""Resuming an experiment: which checkpoint to continue, and the lock that says
an experiment is still running.

``runner.resume`` picks the checkpoint (:func:`find_resume`): ``never``;
``auto``, the newest unfinished MLflow parent run with the same config
identity whose checkpoint exists and whose process is gone; or a path (a
run's output dir or its checkpoint file) or an MLflow parent run id, refused
if its config differs. The experiment's process holds :class:`RunLock` on its
output dir while it runs, so a second command never continues an experiment
that is still alive.
"""

from __future__ import annotations

import fcntl
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from rl_lab import checkpoint as ckpt
from rl_lab.config import ConfigError

log = logging.getLogger(__name__)

LOCK_NAME = ".rl_lab.lock"


class RunLock:
    """An exclusive ``flock`` on ``directory/.rl_lab.lock``, held while the experiment runs
    (the kernel drops it when the process dies, however it dies)."""

    def __init__(self, directory: Path):
        self.handle = open(directory / LOCK_NAME, "a")
        try:
            fcntl.flock(self.handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.handle.close()
            raise ConfigError(f"another rl-lab process is running the experiment in {directory}") from None

    def release(self) -> None:
        self.handle.close()

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def is_running(directory: Path) -> bool:
    """Whether a live process holds ``directory``'s run lock."""
    path = directory / LOCK_NAME
    if not path.exists():
        return False
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
    return False


@dataclass
class Resume:
    """A checkpoint to continue: the experiment's first output dir and the payload."""

    output_dir: Path
    payload: dict[str, Any]


def find_resume(mode: str, resolved: dict, identity: str, tracker: Any, tracking_uri: str) -> Optional[Resume]:
    """The checkpoint this experiment continues from, per ``runner.resume`` (see the module)."""
    if mode == "never":
        return None
    if mode == "auto":
        return _newest_unfinished(identity, tracker)
    path = Path(mode).expanduser()
    if not path.exists():
        directory = tracker.output_dir_of(mode)
        if directory is None:
            raise ConfigError(f"runner.resume={mode} is neither a checkpoint path nor an MLflow run id in {tracking_uri}")
        path = Path(directory)
    directory = path.parent if path.is_file() else path
    payload = ckpt.load_file(path) if path.is_file() else ckpt.load_latest(directory)
    if payload["config_hash"] != identity:
        diff = [d for d in ckpt.config_diff(payload["config"], resolved)
                if not d.split(":")[0].startswith(ckpt.VOLATILE_KEYS)]
        raise ConfigError(
            f"runner.resume={mode}: the config differs from the checkpoint's ({'; '.join(diff)}); MLflow params "
            f"cannot change, so resume with the same config or pass runner.resume=never to start a new experiment"
        )
    if is_running(directory):
        raise ConfigError(f"runner.resume={mode}: another rl-lab process is still running it")
    return Resume(directory, payload)


def _newest_unfinished(identity: str, tracker: Any) -> Optional[Resume]:
    from rl_lab.outbox import PENDING_NAME

    for directory in map(Path, tracker.unfinished_output_dirs(identity)):
        if (directory / PENDING_NAME).exists():  # finished on disk while the server was away
            log.warning("%s finished while MLflow was unreachable; its runs stay RUNNING until: rl-lab-sync %s",
                        directory, directory)
        has_checkpoint = (directory / ckpt.NAME).exists() or (directory / ckpt.PREVIOUS).exists()
        if has_checkpoint and not is_running(directory):
            return Resume(directory, ckpt.load_latest(directory))
    return None
