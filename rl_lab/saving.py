"""Saved agents: each run's learned state as ``agents/run-<k>.npz``.

Only arrays go in (numpy ``.npz``, loadable with ``allow_pickle=False``): the
entries of ``agent.state_dict()`` whose leading axis is the run axis, sliced
to run k, plus a few marker entries that identify the file as an rl-lab
agent. Loading stacks the chosen runs back onto a run axis.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

MARKER = "__rl_lab_agent__"


class AgentFileError(ValueError):
    """A file that is not a readable rl-lab agent; the message names it."""


def save_agents(agent: Any, directory: str | Path, *, agent_name: str, seeds: Sequence[int]) -> list[Path]:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    runs = len(seeds)
    state = {
        k: np.asarray(v)
        for k, v in agent.state_dict().items()
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == runs
    }
    paths = []
    for k, seed in enumerate(seeds):
        path = directory / f"run-{k}.npz"
        tmp = path.with_suffix(".tmp.npz")
        np.savez(
            tmp,
            **{name: arr[k] for name, arr in state.items()},
            **{MARKER: np.array(agent_name), "__run_index__": np.array(k), "__seed__": np.array(int(seed))},
        )
        tmp.replace(path)  # atomic: a crash never leaves half a file under the final name
        paths.append(path)
    return paths


def load_run_state(path: str | Path, *, agent_name: str | None = None) -> dict[str, np.ndarray]:
    """One run's arrays; clear errors for a foreign, truncated or mismatched file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise AgentFileError(f"{path}: no such saved agent") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise AgentFileError(f"{path} is not a readable rl-lab agent file ({type(exc).__name__}: {exc})") from None
    if MARKER not in arrays:
        raise AgentFileError(f"{path} is not an rl-lab agent file (no {MARKER} entry)")
    saved_name = str(arrays.pop(MARKER))
    if agent_name is not None and saved_name != agent_name:
        raise AgentFileError(f"{path} holds a {saved_name!r} agent, not {agent_name!r}")
    arrays.pop("__run_index__", None)
    arrays.pop("__seed__", None)
    return arrays


def load_agents(paths: Sequence[str | Path], *, agent_name: str | None = None) -> dict[str, np.ndarray]:
    """Stack the runs in ``paths`` (in that order) onto a leading run axis."""
    states = [load_run_state(p, agent_name=agent_name) for p in paths]
    keys = set(states[0])
    for p, st in zip(paths, states):
        if set(st) != keys:
            raise AgentFileError(f"{p} has entries {sorted(st)}, expected {sorted(keys)}")
    return {k: np.stack([st[k] for st in states]) for k in keys}
