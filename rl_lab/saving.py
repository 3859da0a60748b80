"""Saved agents: each run's learned state as ``agents/run-<k>.npz`` (or ``.pt``).

Only arrays go in: the per-run entries of ``agent.state_dict()`` (its
top-level arrays, :func:`rl_lab.agents.base.per_run_entries`), sliced to run k, plus marker entries that identify the file
as an rl-lab agent. numpy state goes to ``.npz`` (loadable with
``allow_pickle=False``); torch state (DQN weights) to ``.pt``, a plain
state_dict loadable with ``torch.load(weights_only=True)``. Loading stacks the
chosen runs back onto a run axis.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rl_lab.agents.base import per_run_entries

MARKER = "__rl_lab_agent__"


class AgentFileError(ValueError):
    """A file that is not a readable rl-lab agent; the message names it."""


def save_agents(agent: Any, directory: str | Path, *, agent_name: str, seeds: Sequence[int]) -> list[Path]:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    runs = len(seeds)
    full = agent.state_dict()
    state = {k: full[k] for k in per_run_entries(full, runs)}
    use_torch = any(hasattr(v, "clone") for v in state.values())
    paths = []
    for k, seed in enumerate(seeds):
        if use_torch:
            import torch

            path = directory / f"run-{k}.pt"
            tmp = directory / f".run-{k}.tmp.pt"
            torch.save({**{name: torch.as_tensor(arr[k]).detach().cpu().clone() for name, arr in state.items()},
                        MARKER: agent_name, "__run_index__": k, "__seed__": int(seed)}, tmp)
        else:
            path = directory / f"run-{k}.npz"
            tmp = path.with_suffix(".tmp.npz")
            np.savez(
                tmp,
                **{name: np.asarray(arr[k]) for name, arr in state.items()},
                **{MARKER: np.array(agent_name), "__run_index__": np.array(k), "__seed__": np.array(int(seed))},
            )
        tmp.replace(path)  # atomic: a crash never leaves half a file under the final name
        paths.append(path)
    return paths


def load_run_state(path: str | Path, *, agent_name: str | None = None) -> dict[str, np.ndarray]:
    """One run's arrays; clear errors for a foreign, truncated or mismatched file."""
    path = Path(path)
    try:
        if path.suffix == ".pt":
            import torch

            arrays = torch.load(path, weights_only=True, map_location="cpu")
            if not isinstance(arrays, dict):
                raise ValueError("not a state dict")
        else:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise AgentFileError(f"{path}: no such saved agent") from None
    except Exception as exc:  # numpy and torch raise many kinds on a damaged file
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
    out = {}
    for k in keys:
        if hasattr(states[0][k], "clone"):
            import torch

            out[k] = torch.stack([st[k] for st in states])
        else:
            out[k] = np.stack([st[k] for st in states])
    return out
