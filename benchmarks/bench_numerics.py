"""What one numpy ufunc costs at the batch sizes of a few runs, by the kind of its operands.

rl_lab/batched/numerics.py makes an expression's constants arrays of the shape they meet; this prints
why: the same multiplication with a second operand of the same shape and dtype (the
reference, measured in the same invocation), a Python float, a per-dimension row that
broadcasts, and an operand of another dtype, each as a ratio to the reference. Then the two
other levers that module names: a Q table's (run, state, action) fancy indexing against a take
on its flat view, and CartPole's vector step at N sub-envs with its physics row by row in
Python floats against its array expressions (``rl_lab.envs.cartpole.ROWS_MAX`` picks the
first up to 12 sub-envs).

    python benchmarks/bench_numerics.py [--runs 4 20 160] [--envs 1 2 4 8 12 16 32]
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
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 2, 4, 8, 12, 16, 32])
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
    table_indexing(args.runs, args.number)
    cartpole_paths(args.envs, args.number // 10)


def table_indexing(runs_list: list[int], number: int) -> None:
    """A (R, S, A) table read at one (state, action) per run: three index arrays, or one on the flat view."""
    print(f"\n{'runs':>5s} {'q[run, s, a]':>14s} {'q.reshape(-1)[flat]':>26s}")
    for runs in runs_list:
        rng = np.random.default_rng(0)
        q = rng.random((runs, 720, 2))
        env = {"q": q, "flat_q": q.reshape(-1), "run": np.arange(runs), "s": rng.integers(720, size=runs),
               "a": rng.integers(2, size=runs)}
        env["flat"] = (env["run"] * 720 + env["s"]) * 2 + env["a"]
        ref = per_call_us("q[run, s, a]", env, number)
        us = per_call_us("flat_q[flat]", env, number)
        print(f"{runs:5d} {ref:11.2f} us {us:17.2f} us ({us / ref:4.2f}x)")


def cartpole_paths(envs: list[int], number: int) -> None:
    """One CartPole vector step (a balancing policy, so few resets) on each path of its physics."""
    import rl_lab.envs.cartpole as cartpole

    print(f"\n{'sub-envs':>8s} {'array expressions':>18s} {'rows in Python floats':>30s}   (ROWS_MAX {cartpole.ROWS_MAX})")
    chosen = cartpole.ROWS_MAX
    try:
        for n in envs:
            env = cartpole.PerRunCartPoleVectorEnv(num_envs=n)
            times = []
            for rows_max in (0, n):  # arrays, then rows
                cartpole.ROWS_MAX = rows_max
                env.reset(seed=list(range(n)))

                def step() -> None:
                    env.step((env.state[2] + 0.1 * env.state[3] > 0).astype(np.int64))

                times.append(min(timeit.repeat(step, number=number, repeat=5)) / number * 1e6)
            print(f"{n:8d} {times[0]:15.2f} us {times[1]:21.2f} us ({times[1] / times[0]:4.2f}x)")
    finally:
        cartpole.ROWS_MAX = chosen


if __name__ == "__main__":
    main()
