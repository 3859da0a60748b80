"""Callbacks: periodic evaluation, checkpoints, MLflow logging, progress, and yours.

The protocol is :class:`Callback` (:mod:`rl_lab.callbacks.base`); the built-in
callbacks live beside it: :mod:`~rl_lab.callbacks.evaluation` (periodic
checks, best-agent selection, early stopping), :mod:`~rl_lab.callbacks.checkpoint`,
:mod:`~rl_lab.callbacks.tracking` (MLflow) and :mod:`~rl_lab.callbacks.progress`.
"""

from rl_lab.callbacks.base import Callback, CallbackList

__all__ = ["Callback", "CallbackList"]
