"""MLflow logging during training: each finished episode goes to its run's child."""

from __future__ import annotations

from typing import Any

from rl_lab.callbacks.base import Callback


class TrackingCallback(Callback):
    """Hands finished episodes to the tracker (:class:`rl_lab.tracking.MlflowTracker`),
    which batches them into ``log_batch`` calls every ``runner.log_every`` episodes."""

    def __init__(self, tracker: Any):
        self.tracker = tracker

    def on_episodes(self, runner, runs_K, episodes_K) -> None:
        self.tracker.log_episodes(runs_K, episodes_K)
