"""Snapshots of MuJoCo envs (Gymnasium's ``MujocoEnv``: Hopper-v5, Ant-v5 ...) as plain arrays.

A MuJoCo env's physics lives in the C structs ``MjModel`` (constant) and ``MjData``
(the simulation), which :mod:`rl_lab.envs.gym`'s attribute snapshot cannot see. Two
parts of ``MjData`` make a sub-env continue bit for bit:

* the **integration state**, ``mj_getState(model, data, state, mjSTATE_INTEGRATION)``:
  time, qpos, qvel, act, the constraint solver's warm start, the controls and applied
  forces, mocap, user and plugin data, "everything required to reproduce the
  simulation" (MuJoCo's docs, Computation > The state, and ``mjtState``);
* the **derived quantities** the env reads *before* its next ``mj_step``. After
  ``mj_step``, ``MjData``'s positions of bodies (``xpos``, ``xipos``), contact forces
  (``cfrc_ext``) and the like hold the values of the last substep's forward pass, not
  of the new qpos (google-deepmind/mujoco#889: ``xpos`` does not match ``qpos`` after
  ``mj_step`` until ``mj_forward``), and Ant-v5 and Humanoid-v5 read them in
  ``step`` before simulating (``get_body_com``, ``mass_center``; without them a
  restored from the integration state alone differs at its first step). A ``mj_forward`` after restoring would recompute them at the new
  qpos, not the stale values the uninterrupted env reads: so every array field of
  ``MjData`` is kept as it is and copied back in place. Arrays whose size depends
  on the current contacts (``efc_*``) are copied back where their shape is the same,
  and otherwise left: the next ``mj_step`` recomputes them from the integration state
  before any use.

The model is not saved: a resumed experiment rebuilds the same env from its config.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np


def mujoco_parts(env: Any) -> Optional[tuple[Any, Any]]:
    """``(model, data)`` of an unwrapped env that simulates with MuJoCo, else None."""
    data = getattr(env, "data", None)
    if type(data).__name__ != "MjData" or not type(data).__module__.startswith(("mujoco", "pybind11")):
        return None
    return env.model, data


def _arrays(data: Any) -> dict[str, np.ndarray]:
    """Every public array field of ``data`` (views into the struct)."""
    out = {}
    for name in dir(data):
        if name.startswith("_"):
            continue
        try:
            value = getattr(data, name)
        except Exception:  # noqa: BLE001 - a binding property that needs a model or a size it has not
            continue
        if isinstance(value, np.ndarray):
            out[name] = value
    return out


def mujoco_state(model: Any, data: Any) -> dict[str, Any]:
    """The integration state and a copy of every array field (module docstring)."""
    import mujoco

    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
    mujoco.mj_getState(model, data, state, spec)
    return {"integration": state, "spec": int(spec),
            "arrays": {name: value.copy() for name, value in _arrays(data).items()}}


def set_mujoco_state(model: Any, data: Any, saved: dict[str, Any]) -> None:
    """Restores :func:`mujoco_state` into ``data`` (the same model)."""
    import mujoco

    spec = mujoco.mjtState(int(saved["spec"]))
    state = np.asarray(saved["integration"], dtype=np.float64)
    if state.shape != (mujoco.mj_stateSize(model, spec),):
        raise ValueError(f"the MuJoCo snapshot has {state.size} state values, the model {mujoco.mj_stateSize(model, spec)}")
    current = _arrays(data)
    for name, value in saved["arrays"].items():
        target = current.get(name)
        if target is not None and target.shape == np.shape(value) and target.flags.writeable:
            target[...] = value
    # last, so that the state's own fields are exactly the saved state whatever the copies did
    mujoco.mj_setState(model, data, state, spec)
