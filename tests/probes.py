"""Callbacks the CLI tests load into an `rl-lab` process (runner.callbacks); this module imports
nothing heavy, so that what it reports is what rl-lab itself imported."""

from __future__ import annotations

import sys

from rl_lab.callbacks.base import Callback


class ImportProbe(Callback):
    """Prints, when training ends, whether the training process has imported mlflow or torch."""

    def on_end(self, runner) -> None:
        print(f"PROBE mlflow={'mlflow' in sys.modules} torch={'torch' in sys.modules}", flush=True)
