"""A runner callback for the start-up benchmark (benchmarks/bench_startup.py): at the runner's
``on_start``, after the env's reset and right before its first step, it prints the wall clock
(``FIRST_STEP_AT <time.time()>``) and, with ``RL_LAB_BENCH_EXIT=1``, ends the process there.

    PYTHONPATH=benchmarks rl-lab 'runner.callbacks=[{_target_: first_step.FirstStep}]'
"""

from __future__ import annotations

import os
import sys
import time

from rl_lab.callbacks.base import Callback


class FirstStep(Callback):
    def on_start(self, runner) -> None:
        print(f"FIRST_STEP_AT {time.time():.4f}", flush=True)
        if os.environ.get("RL_LAB_BENCH_EXIT") == "1":
            sys.stdout.flush()
            os._exit(0)  # the figure is taken; nothing after it is measured
