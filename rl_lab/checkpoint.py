"""Checkpoints: everything a stopped experiment needs to continue bit for bit.

A checkpoint is one ``torch.save`` file that loads with
``torch.load(weights_only=True)``: only tensors, numbers, strings, lists and
dicts, no pickled code. numpy arrays travel as tensors tagged
``{"__ndarray__": tensor}`` and come back as numpy arrays of the same dtype.

Writes are atomic: the new file is written beside the old one, flushed to
disk, then renamed over it, and the previous checkpoint is kept as
``checkpoint.prev.pt``. A crash mid-write leaves both old files intact; a
truncated or corrupted file is detected on load and the previous one used.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

FORMAT = "rl-lab-checkpoint"
# 2: the runner with callbacks (callback states under "callbacks", runner.learning_R)
VERSION = 2
NAME = "checkpoint.pt"
PREVIOUS = "checkpoint.prev.pt"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and why."""


def to_safe(obj: Any) -> Any:
    """Recursively turn numpy values into weights_only-loadable objects."""
    import torch

    if isinstance(obj, np.ndarray):
        # np.array, not np.ascontiguousarray: the latter makes a 0-d array 1-d, and a resumed
        # run's snapshots (a counter's row) would no longer stack with new ones
        return {"__ndarray__": torch.from_numpy(np.array(obj, order="C", copy=True))}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): to_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_safe(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot checkpoint a {type(obj).__name__}: use arrays, numbers, strings, lists, dicts")


def from_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__ndarray__"}:
            return obj["__ndarray__"].numpy()
        return {k: from_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_safe(v) for v in obj]
    return obj


# Settings that change how an experiment runs but not its numbers: a resume may change them.
VOLATILE_RUNNER = ("progress", "threads", "resume", "checkpoint_every", "checkpoint_interval_s", "log_every",
                   "plot_x", "curve_points")
# how many processes share DQN's update does not change its numbers (tests/test_dqn_workers.py)
VOLATILE_AGENT = ("workers",)
VOLATILE_KEYS = (*(f"runner.{k}" for k in VOLATILE_RUNNER), *(f"agent.{k}" for k in VOLATILE_AGENT),
                 "tracking.uri", "tracking.run_name", "tracking.artifact")


def config_hash(resolved: dict[str, Any]) -> str:
    """Identity of an experiment: its config without the keys that do not change results."""
    keep = {k: v for k, v in resolved.items() if k in ("env", "agent", "schedule", "runner")}
    keep["runner"] = {k: v for k, v in dict(keep.get("runner", {})).items() if k not in VOLATILE_RUNNER}
    keep["agent"] = {k: v for k, v in dict(keep.get("agent", {})).items() if k not in VOLATILE_AGENT}
    keep["experiment"] = resolved.get("tracking", {}).get("experiment")
    text = json.dumps(keep, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save(directory: str | Path, payload: dict[str, Any]) -> Path:
    """Atomically write ``payload`` as ``directory/checkpoint.pt`` (previous kept)."""
    import torch

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path, previous = directory / NAME, directory / PREVIOUS
    tmp = directory / f".{NAME}.{os.getpid()}.tmp"
    with open(tmp, "wb") as handle:
        torch.save({"format": FORMAT, "version": VERSION, **to_safe(payload)}, handle)
        handle.flush()
        os.fsync(handle.fileno())
    if path.exists():
        os.replace(path, previous)
    os.replace(tmp, path)
    return path


def remove(directory: str | Path) -> None:
    """Delete ``directory``'s checkpoints (a finished experiment's saved agents are what stays)."""
    for name in (NAME, PREVIOUS):
        (Path(directory) / name).unlink(missing_ok=True)


def load_file(path: str | Path) -> dict[str, Any]:
    """One checkpoint file, or :class:`CheckpointError` saying why not."""
    import torch

    path = Path(path)
    try:
        data = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as exc:  # torch raises many kinds (RuntimeError, KeyError, UnpicklingError...) on damage
        reason = str(exc).splitlines()[0][:200] if str(exc) else ""
        raise CheckpointError(f"{path} is truncated or not a checkpoint ({type(exc).__name__}: {reason})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an rl-lab checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {data.get('version')}, this rl-lab reads version {VERSION} only "
            "(checkpoints written before the runner's callbacks cannot be continued); "
            "pass runner.resume=never to start the experiment afresh")
    return from_safe(data)


def load_latest(directory: str | Path) -> dict[str, Any]:
    """The newest usable checkpoint in ``directory``: ``checkpoint.pt``, else the previous one."""
    directory = Path(directory)
    errors = []
    for name in (NAME, PREVIOUS):
        try:
            return load_file(directory / name)
        except CheckpointError as exc:
            errors.append(str(exc))
            if (directory / name).exists():
                log.warning("skipping unusable checkpoint: %s", exc)
    raise CheckpointError("no usable checkpoint: " + "; ".join(errors))


def config_diff(saved: dict[str, Any], current: dict[str, Any], prefix: str = "") -> list[str]:
    """Keys whose values differ between two resolved configs (``a.b: old -> new``)."""
    out = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key, "<absent>"), current.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_diff(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return out
