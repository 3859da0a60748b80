"""Ends of an experiment on purpose, before its budget: a signal, a search's pruner.

Tracking ends such an experiment's runs KILLED rather than FAILED and puts the exception's
``tags`` on each; it knows this base, not who raises it (the runner's signals, the pruning
callback).
"""

from __future__ import annotations


class StoppedOnPurpose(Exception):
    """Base of the exceptions that stop an experiment on purpose."""

    @property
    def tags(self) -> dict[str, str]:
        """MLflow tags for every run of the stopped experiment (e.g. the UI filter
        ``tags.rl_lab.pruned = 'true'``)."""
        return {}
