"""Any registered Gymnasium id as an rl-lab env: ``env=gym env.id=<id>``.

rl-lab needs three things of a vector env (:mod:`rl_lab.envs`): next-step
autoreset, one RNG per sub-env (``reset(seed=[...])``), so that run k's numbers
depend only on its seed, and, for checkpoints, a snapshot of every sub-env.
This module builds one from the id's spec:

* **native** (``env.vectorization=auto``, the default): an id whose own vector
  env rl-lab trusts to seed each sub-env and steps all sub-envs as array
  expressions (:data:`NATIVE`: CartPole-v1, rl-lab's per-run ``CartPoleVectorEnv``;
  Pendulum-v1, :class:`rl_lab.envs.pendulum.PendulumVectorEnv`; Acrobot-v1,
  :class:`rl_lab.envs.acrobot.AcrobotVectorEnv`; MountainCar-v0 and
  MountainCarContinuous-v0, :mod:`rl_lab.envs.mountain_car`; or any
  ``vector_entry_point`` class that sets ``per_sub_env_seeding = True``). rl-lab's
  own equal ``gymnasium.make(id)`` sub-env by sub-env, bit for bit (tested).
  Gymnasium's own ``CartPoleVectorEnv`` draws every reset from one shared
  generator, so it is *not* used as it is.
* **sync** (``env.vectorization=sync``, and ``auto`` for other ids): Gymnasium's
  ``SyncVectorEnv`` of ``gymnasium.make(id, **kwargs)`` sub-envs, stepped one
  after another in this process. Its ``reset(seed=[...])`` seeds each sub-env,
  and an autoreset continues that sub-env's own generator.
* **async** (``env.vectorization=async``): Gymnasium's ``AsyncVectorEnv``, one
  process per sub-env, for envs slow enough to pay for the pipes. It cannot be
  snapshotted: it trains without checkpoints (the experiment says so).

**Snapshots.** :class:`SnapshotSyncVectorEnv` checkpoints sub-envs whose state
is plain data: Gymnasium's classic-control and toy-text envs (CartPole,
Acrobot, MountainCar, MountainCarContinuous, Pendulum, FrozenLake ...), and any
env whose unwrapped class defines ``get_state()``/``set_state(state)`` itself.
Their snapshot is every array/number attribute of each wrapper layer and of the
unwrapped env (``TimeLimit``'s elapsed steps, the physics state, Pendulum's last
torque) plus the generator's bit state. MuJoCo envs (Hopper-v5, Ant-v5 ...) add
their ``MjData``: its integration state (``mj_getState``) and derived arrays
(:mod:`rl_lab.envs.mujoco_snapshot`). Other envs (Box2D) hold state in C objects
that cannot be captured this way: they get a plain ``SyncVectorEnv``.

>>> env = make_gym_vector("Acrobot-v1", num_envs=3)
>>> obs, _ = env.reset(seed=[7, 8, 9])
>>> single, _ = gymnasium.make("Acrobot-v1").reset(seed=8)
>>> bool(np.array_equal(obs[1], single))
True
"""

from __future__ import annotations

import copy
import functools
from typing import Any, Callable, Optional

import gymnasium
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

from rl_lab.config import ConfigError, GymEnvConfig, gymnasium_spec
from rl_lab.envs.mujoco_snapshot import mujoco_parts, mujoco_state, set_mujoco_state
from rl_lab.registry import load_entry_point

# ids whose rl-lab vector env steps all sub-envs as one array expression with per-sub-env RNGs
NATIVE: dict[str, str] = {"CartPole-v1": "rl_lab.envs.cartpole:PerRunCartPoleVectorEnv",
                          "Pendulum-v1": "rl_lab.envs.pendulum:PendulumVectorEnv",
                          "Acrobot-v1": "rl_lab.envs.acrobot:AcrobotVectorEnv",
                          "MountainCar-v0": "rl_lab.envs.mountain_car:MountainCarVectorEnv",
                          "MountainCarContinuous-v0": "rl_lab.envs.mountain_car:MountainCarContinuousVectorEnv"}
# Gymnasium packages whose envs keep their whole state in plain attributes
SNAPSHOT_MODULES = ("gymnasium.envs.classic_control", "gymnasium.envs.toy_text")
# attributes of rendering, not of the dynamics (pygame surfaces; a snapshot never restores a window)
_RENDER_ATTRS = frozenset({"screen", "clock", "surf", "viewer", "window", "render_mode", "isopen"})
# Gymnasium's extras that rl-lab has one of too (pyproject.toml), pinned in constraints.txt
_EXTRAS = ("mujoco",)
_PLAIN = (np.ndarray, np.generic, int, float, bool, type(None))


def make_sub_env(env_id: str, kwargs: dict[str, Any], max_episode_steps: Optional[int],
                 render_mode: Optional[str] = None) -> gymnasium.Env:
    """``gymnasium.make`` with rl-lab's errors: a missing extra package (box2d, mujoco) in one
    line naming ``env.id`` and the install command Gymnasium suggests; bad kwargs naming ``env.kwargs``."""
    extra = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    if render_mode is not None:
        extra["render_mode"] = render_mode
    try:
        return gymnasium.make(env_id, **kwargs, **extra)
    except gymnasium.error.DependencyNotInstalled as exc:
        hint = " ".join(str(exc).split())
        extra = next((name for name in _EXTRAS if name in hint.lower()), None)
        if extra is not None:  # the version rl-lab is tested with, not the newest Gymnasium's extra allows
            hint += f"; or rl-lab's extra, pinned: pip install -c constraints.txt -e '.[{extra}]'"
        raise ConfigError(f"env.id={env_id!r} needs a package that is not installed: {hint}") from None
    except ModuleNotFoundError as exc:
        raise ConfigError(f"env.id={env_id!r} needs a package that is not installed: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"env.kwargs={kwargs!r} do not fit env.id={env_id!r}: {' '.join(str(exc).split())}") from None


def snapshottable(env: gymnasium.Env) -> bool:
    """Whether :class:`SnapshotSyncVectorEnv` can capture ``env``'s whole state (module docstring)."""
    inner = env.unwrapped
    own = hasattr(inner, "get_state") and hasattr(inner, "set_state")
    return own or type(inner).__module__.startswith(SNAPSHOT_MODULES) or mujoco_parts(inner) is not None


def _layers(env: gymnasium.Env) -> list[gymnasium.Env]:
    """The wrapper chain, outermost first, ending at the unwrapped env."""
    out = [env]
    while isinstance(out[-1], gymnasium.Wrapper):
        out.append(out[-1].env)
    return out


def _capture(obj: Any) -> dict[str, Any]:
    """Array/number attributes of one layer (copied) and its generator's bit state."""
    out: dict[str, Any] = {}
    for name, value in vars(obj).items():
        if name in _RENDER_ATTRS or name == "env":
            continue
        if isinstance(value, np.random.Generator):
            out[name] = {"bit_generator": value.bit_generator.state}
        elif isinstance(value, _PLAIN):
            out[name] = copy.copy(value)
    return out


def _restore(obj: Any, saved: dict[str, Any]) -> None:
    for name, value in saved.items():
        if isinstance(value, dict) and "bit_generator" in value:
            rng = getattr(obj, name, None)
            if not isinstance(rng, np.random.Generator):  # not created yet: a generator to hold the state
                rng = np.random.Generator(np.random.PCG64())
                setattr(obj, name, rng)
            rng.bit_generator.state = value["bit_generator"]
        else:
            setattr(obj, name, copy.copy(value))


def env_state(env: gymnasium.Env) -> list[dict[str, Any]]:
    """One sub-env's snapshot: its own ``get_state()`` for the unwrapped env if it has one;
    a MuJoCo env's ``MjData`` besides its attributes (:mod:`rl_lab.envs.mujoco_snapshot`)."""
    out = []
    for layer in _layers(env):
        if layer is env.unwrapped and hasattr(layer, "get_state"):
            out.append({"get_state": layer.get_state()})
        elif layer is env.unwrapped and mujoco_parts(layer) is not None:
            out.append({**_capture(layer), "mujoco": mujoco_state(*mujoco_parts(layer))})
        else:
            out.append(_capture(layer))
    return out


def set_env_state(env: gymnasium.Env, saved: list[dict[str, Any]]) -> None:
    layers = _layers(env)
    if len(layers) != len(saved):
        raise ValueError(f"the snapshot has {len(saved)} wrapper layers, the env {len(layers)}")
    for layer, state in zip(layers, saved):
        if "get_state" in state:
            layer.set_state(state["get_state"])
        elif "mujoco" in state:
            set_mujoco_state(*mujoco_parts(layer), state["mujoco"])
            _restore(layer, {k: v for k, v in state.items() if k != "mujoco"})
        else:
            _restore(layer, state)


class SnapshotSyncVectorEnv(SyncVectorEnv):
    """``SyncVectorEnv`` (next-step autoreset) with ``get_state``/``set_state`` for rl-lab's
    checkpoints: each sub-env's snapshot (:func:`env_state`) and the vector env's own
    between-step state (which sub-envs reset on the next step, the last observations)."""

    def get_state(self) -> dict[str, Any]:
        return {"envs": [env_state(env) for env in self.envs],
                "autoreset_envs": self._autoreset_envs.copy(),
                "env_obs": [np.array(o) if o is not None else None for o in self._env_obs],
                "observations": np.array(self._observations)}

    def set_state(self, saved: dict[str, Any]) -> None:
        for env, state in zip(self.envs, saved["envs"], strict=True):
            set_env_state(env, state)
        self._autoreset_envs = np.array(saved["autoreset_envs"], dtype=np.bool_)
        self._env_obs = [np.array(o) if o is not None else None for o in saved["env_obs"]]
        self._observations = np.array(saved["observations"])


def native_class(env_id: str) -> Optional[Callable[..., gymnasium.vector.VectorEnv]]:
    """The id's own vector env, where it seeds each sub-env as rl-lab needs (module docstring)."""
    name = env_id.partition(":")[2] or env_id
    if name in NATIVE:
        return load_entry_point(NATIVE[name])
    entry = gymnasium_spec(env_id).vector_entry_point
    if entry is None:
        return None
    cls = load_entry_point(entry) if isinstance(entry, str) else entry
    return cls if getattr(cls, "per_sub_env_seeding", False) else None


def make_gym_vector(env_id: str, num_envs: int, *, kwargs: Optional[dict[str, Any]] = None,
                    max_episode_steps: Optional[int] = None, vectorization: str = "auto",
                    render_mode: Optional[str] = None) -> gymnasium.vector.VectorEnv:
    """``num_envs`` sub-envs of ``env_id``: native, sync or async (module docstring)."""
    kwargs = dict(kwargs or {})
    spec = gymnasium_spec(env_id)
    limit = max_episode_steps if max_episode_steps is not None else spec.max_episode_steps
    native = native_class(env_id) if vectorization == "auto" else None
    if native is not None:
        extra = {} if limit is None else {"max_episode_steps": limit}
        try:
            return native(num_envs=num_envs, render_mode=render_mode, **{**spec.kwargs, **kwargs, **extra})
        except TypeError as exc:
            raise ConfigError(f"env.kwargs={kwargs!r} do not fit env.id={env_id!r}: {' '.join(str(exc).split())}") from None
    make = functools.partial(make_sub_env, env_id, kwargs, max_episode_steps, render_mode)
    if vectorization == "async":
        make()  # fail here, in one line, not in a worker process
        return AsyncVectorEnv([make] * num_envs, autoreset_mode=AutoresetMode.NEXT_STEP)
    envs = [make() for _ in range(num_envs)]
    cls = SnapshotSyncVectorEnv if all(snapshottable(e) for e in envs) else SyncVectorEnv
    return cls([functools.partial(_given, e) for e in envs], autoreset_mode=AutoresetMode.NEXT_STEP)


def _given(env: gymnasium.Env) -> gymnasium.Env:
    return env


def make_vector(config: GymEnvConfig, num_envs: int, render_mode: str | None = None) -> gymnasium.vector.VectorEnv:
    """The registry's factory for ``env=gym``."""
    return make_gym_vector(config.id, num_envs, kwargs=config.kwargs, max_episode_steps=config.max_episode_steps,
                           vectorization=config.vectorization, render_mode=render_mode)
