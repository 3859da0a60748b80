"""The callback protocol: how work outside the loop hooks into the runner.

The runner (:mod:`rl_lab.runner`) owns stepping and episode accounting.
Everything else that happens during training (periodic evaluation,
checkpoints, MLflow logging, the progress bar, a user's own metric) is a
:class:`Callback`, after Stable-Baselines3's ``BaseCallback``: the runner
calls its hooks at fixed points of the loop, and a hook reads the runner's
arrays (``returns_RE``, ``episodes_R``, ``steps_R``, ``live_R`` ...) and may
change a few things on purpose (``runner.learning_R[k] = False`` stops run k
learning; ``runner.log_metrics`` logs to the experiment's MLflow parent run).

The hooks, in the order the runner calls them::

    on_start(runner)                    before the first step (after a resume's restore)
    on_step(runner)                     after every vector-env step (only if overridden)
    on_episodes(runner, runs_K, ep_K)   runs ``runs_K`` finished their episode ``ep_K`` (0-based)
    on_runs_failed(runner, runs)        a divergence stopped these runs (runner.on_divergence=stop_run)
    on_interrupt(runner) -> path|None   a signal stopped training; save what must survive
    on_end(runner)                      the loop ended (finished or not)

A callback with state that a resumed experiment needs (scores, snapshots)
returns it from :meth:`Callback.state_dict`: arrays, numbers, strings, lists
and dicts (see :mod:`rl_lab.checkpoint`); the runner's checkpoint carries it.

Users add callbacks through config, each a Hydra ``_target_`` entry::

    rl-lab 'runner.callbacks=[{_target_: my_pkg.LogLength, every: 50}]'
"""

from __future__ import annotations

from typing import Any, Iterable, Optional

import numpy as np

# The hooks' ``runner`` is an rl_lab.runner.Runner; the runner imports this module, so this
# module does not import it back (the annotations stay strings).


class Callback:
    """Base class: every hook is a no-op; override the ones you need."""

    def on_start(self, runner: "Runner") -> None:
        """Before the first step of :meth:`Runner.run` (a resumed runner is restored by then)."""

    def on_step(self, runner: "Runner") -> None:
        """After every vector-env step. Called only for callbacks that override it: a
        per-step Python call costs time on the hot path."""

    def on_episodes(self, runner: "Runner", runs_K: np.ndarray, episodes_K: np.ndarray) -> None:
        """Runs ``runs_K`` just finished their episode number ``episodes_K`` (0-based); their
        return is ``runner.returns_RE[runs_K, episodes_K]``."""

    def on_runs_failed(self, runner: "Runner", runs: list[int]) -> None:
        """These runs stopped: their numbers were no longer finite (``runner.failed`` says why)."""

    def on_interrupt(self, runner: "Runner") -> Optional[str]:
        """A signal asked training to stop, between two steps; returns a checkpoint path, if any."""
        return None

    def on_end(self, runner: "Runner") -> None:
        """The loop ended, normally or by an exception."""

    def state_dict(self) -> Optional[dict[str, Any]]:
        """State a resumed experiment needs, or None (stateless)."""
        return None

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""


class CallbackList:
    """The runner's callbacks, called in list order (see the module docstring)."""

    def __init__(self, callbacks: Iterable[Callback] = ()):
        self.callbacks = list(callbacks)
        for cb in self.callbacks:
            if not isinstance(cb, Callback):
                raise TypeError(f"{type(cb).__name__} is not an rl_lab.callbacks.Callback")
        self.per_step = [cb for cb in self.callbacks if type(cb).on_step is not Callback.on_step]

    def on_start(self, runner: "Runner") -> None:
        for cb in self.callbacks:
            cb.on_start(runner)

    def on_step(self, runner: "Runner") -> None:
        for cb in self.per_step:
            cb.on_step(runner)

    def on_episodes(self, runner: "Runner", runs_K: np.ndarray, episodes_K: np.ndarray) -> None:
        for cb in self.callbacks:
            cb.on_episodes(runner, runs_K, episodes_K)

    def on_runs_failed(self, runner: "Runner", runs: list[int]) -> None:
        for cb in self.callbacks:
            cb.on_runs_failed(runner, runs)

    def on_interrupt(self, runner: "Runner") -> Optional[str]:
        paths = [cb.on_interrupt(runner) for cb in self.callbacks]
        return next((p for p in paths if p), None)

    def on_end(self, runner: "Runner") -> None:
        for cb in self.callbacks:
            cb.on_end(runner)

    def _key(self, i: int, cb: Callback) -> str:
        return f"{i}:{type(cb).__name__}"

    def state_dict(self) -> dict[str, Any]:
        states = {self._key(i, cb): cb.state_dict() for i, cb in enumerate(self.callbacks)}
        return {key: state for key, state in states.items() if state is not None}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for i, cb in enumerate(self.callbacks):
            key = self._key(i, cb)
            if key in state:
                cb.load_state_dict(state[key])


def instantiate_callbacks(entries: Iterable[Any], key: str = "runner.callbacks") -> list[Callback]:
    """User callbacks from config: each entry a Hydra ``_target_`` mapping with its arguments.

    Errors name the entry (``runner.callbacks[0]``) and the cause, before any training.
    """
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    from rl_lab.config import ConfigError

    callbacks = []
    for i, entry in enumerate(entries):
        try:
            cb = instantiate(entry)
        except InstantiationException as exc:
            cause = " ".join(line.strip() for line in str(exc.__cause__ or exc).splitlines() if line.strip())
            raise ConfigError(f"{key}[{i}]: cannot instantiate {entry.get('_target_')!r}: {cause}") from None
        if not isinstance(cb, Callback):
            raise ConfigError(f"{key}[{i}]: {entry.get('_target_')!r} made a {type(cb).__name__}, "
                              "not an rl_lab.callbacks.Callback subclass")
        callbacks.append(cb)
    return callbacks
