"""What one numpy ufunc costs at the batch sizes of a few runs, by the kind of its operands.

rl_lab/batched/numerics.py makes an expression's constants arrays of the shape they meet; this prints
why: the same multiplication with a second operand of the same shape and dtype (the
reference, measured in the same invocation), a Python float, a per-dimension row that
broadcasts, and an operand of another dtype, each as a ratio to the reference.

    python benchmarks/bench_numerics.py [--runs 4 20 160]
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np

from bench_common import machine


def per_call_us(stmt: str, env: dict, number: int) -> float:
    return min(timeit.repeat(stmt, globals=env, number=number, repeat=5)) / number * 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, nargs="+", default=[4, 20, 160])
    ap.add_argument("--number", type=int, default=50_000)
    args = ap.parse_args()
    print(machine())
    print(f"{'runs':>5s} {'same shape, float64':>20s} {'Python float':>14s} {'row (4,) on (R, 4)':>19s} "
          f"{'float32 with float64':>21s}")
    for runs in args.runs:
        rng = np.random.default_rng(0)
        obs = rng.random((runs, 4))
        env = {"np": np, "obs": obs, "same": rng.random((runs, 4)), "row": rng.random(4),
               "obs32": obs.astype(np.float32)}
        ref = per_call_us("obs * same", env, args.number)
        cells = [f"{ref:8.2f} us (1.00x)"]
        for stmt in ("obs * 0.5", "obs * row", "obs32 * same"):
            us = per_call_us(stmt, env, args.number)
            cells.append(f"{us:6.2f} us ({us / ref:4.2f}x)")
        print(f"{runs:5d} {cells[0]:>20s} {cells[1]:>14s} {cells[2]:>19s} {cells[3]:>21s}")


if __name__ == "__main__":
    main()
