"""DPOAC benchmark: env-steps/s per integrator, the LQR reference, and (``--accuracy``) RK4's accuracy.

Prints

* env-steps/s of the numpy-vectorised RK4 env at N = 1, 20 and 1000 sub-envs
  (and of the single ``DPOACEnv``) and of the per-env DOP853 reference, with
  the ratio RK4@1000 / DOP853 (target >= 100x);
* the success rate of the snapped LQR reference (rl_lab/agents/lqr.py) over
  1000 random starts at the default force settings (target >= 99%), and a
  small sweep over force settings;
* with ``--accuracy``: the largest state deviation of RK4 (substeps 1, 2, 4)
  from a DOP853 reference (rtol = atol = 1e-12) over 500-step closed-loop
  episodes under the continuous LQR law (the criterion for the default
  substeps) and under the snapped LQR, and the relative energy drift of RK4
  over 10 s of free swinging (takes a minute or two).

Every env is stepped with one pre-drawn stream of random actions, so episodes
fall and autoreset as in early training. Exit status 1 if a criterion fails.

Run: ``PYTHONPATH=. python benchmarks/bench_dpoac.py [--accuracy]``
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from bench_common import command, machine  # benchmarks/
from rl_lab.agents.lqr import lqr_action, lqr_gain, nearest_level
from rl_lab.envs.dpoac import DPOACEnv, DPOACParams, DPOACVectorEnv, dop853_step, energy, force_values, rk4_step


def _steps_per_s(env, n_envs: int, min_seconds: float, max_steps: int) -> float:
    """Env-steps per second (sub-env steps summed) over at least min_seconds."""
    rng = np.random.default_rng(0)
    actions = rng.integers(env.single_action_space.n if n_envs else env.action_space.n, size=(4096, max(n_envs, 1)))
    env.reset(seed=0)
    steps = 0
    t0 = time.perf_counter()
    while True:
        for k in range(64):
            a = actions[(steps + k) % len(actions)]
            if n_envs:
                env.step(a)
            else:  # a single DPOACEnv: reset by hand when an episode ends
                _, _, term, trunc, _ = env.step(int(a[0]))
                if term or trunc:
                    env.reset()
        steps += 64
        elapsed = time.perf_counter() - t0
        if elapsed >= min_seconds or steps >= max_steps:
            return steps * max(n_envs, 1) / elapsed


def lqr_success(num_starts: int = 1000, seed: int = 0, **kwargs) -> float:
    """Fraction of starts the snapped LQR balances for a whole episode."""
    venv = DPOACVectorEnv(num_envs=num_starts, **kwargs)
    venv.reset(seed=seed)
    K = lqr_gain(venv.params)
    failed = np.zeros(num_starts, dtype=bool)
    for _ in range(venv.max_steps):
        _, _, terminated, _, _ = venv.step(lqr_action(venv.state, K, venv.forces))
        failed |= terminated
    return 1.0 - failed.mean()


def closed_loop_deviation(substeps_list=(1, 2, 4), n_random: int = 16, snapped: bool = False) -> dict[int, float]:
    """Max |RK4 - DOP853| over 500 steps under u = clip(-K s, +-30), or snapped to 2 x 30 N (held per step)."""
    p = DPOACParams()
    K = lqr_gain(p)[0]
    forces = force_values(30.0, 2)
    rng = np.random.default_rng(123)
    corners = [[0, a, b, 0, 0, 0] for a in (-0.1, 0.1) for b in (-0.1, 0.1)]
    randoms = [np.r_[0, rng.uniform(-0.1, 0.1, 2), 0, 0, 0] for _ in range(n_random)]
    starts = np.array(corners + randoms, dtype=float)

    def u_of(s):
        if snapped:
            return forces[nearest_level(-(s @ K), forces)]
        return np.clip(-(s @ K), -30.0, 30.0)

    ref = [starts]
    y = starts.copy()
    for _ in range(500):
        u = u_of(y)
        y = np.array([dop853_step(y[i], u[i], 0.02, p, rtol=1e-12, atol=1e-12) for i in range(len(y))])
        ref.append(y)
    out = {}
    for n in substeps_list:
        y = starts.copy()
        worst = 0.0
        for k in range(500):
            y = rk4_step(y, u_of(y), 0.02, n, p)
            worst = max(worst, float(np.abs(y - ref[k + 1]).max()))
        out[n] = worst
    return out


def energy_drift(substeps: int) -> dict[str, float]:
    """Largest relative drift of T + V over 10 s (500 steps of 0.02 s) with u = 0, RK4."""
    starts = {"near upright": [0.0, 0.1, -0.05, 0.0, 0.0, 0.0], "large swing": [0.3, 2.5, -1.0, 0.5, 3.0, -2.0]}
    out = {}
    for name, s0 in starts.items():
        s = np.array([s0])
        e0 = float(energy(s[0]))
        drift = 0.0
        for _ in range(500):
            s = rk4_step(s, 0.0, 0.02, substeps)
            drift = max(drift, abs(float(energy(s[0])) - e0) / abs(e0))
        out[name] = drift
    return out


def accuracy_report() -> None:
    print("\nRK4 vs DOP853 (rtol=atol=1e-12), 500-step closed loop u = clip(-K s, +-30), 20 starts:")
    for n, dev in closed_loop_deviation().items():
        print(f"  substeps={n}: max state deviation {dev:.2e}")
    print("the same under the snapped LQR (2 x 30 N: bang-bang), where no pointwise bound is expected:")
    for n, dev in closed_loop_deviation((1, 2, 4, 8), snapped=True).items():
        print(f"  substeps={n}: max state deviation {dev:.2e}")
    print("RK4 relative energy drift, u = 0, 10 s of free swinging:")
    for n in (2, 4):
        print(f"  substeps={n}: " + ", ".join(f"{k} {v:.1e}" for k, v in energy_drift(n).items()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="minimum timing window per row")
    parser.add_argument("--accuracy", action="store_true", help="also measure RK4 vs DOP853 (a minute or two)")
    args = parser.parse_args()
    print(f"== DPOAC: env steps/s and the LQR ({machine()})", flush=True)
    print(f"   {command()}", flush=True)

    ok = True
    defaults = DPOACEnv()
    print(
        f"DPOAC defaults: force_max={defaults.forces.max():g} N, force_levels={len(defaults.forces)}, "
        f"dt={defaults.dt}, substeps={defaults.substeps}, max_steps={defaults.max_steps}"
    )
    print("\nenv-steps/s (random actions, autoresets included)")
    print(f"{'integrator':<10} {'N':>6} {'env-steps/s':>14}")
    rows = {}
    rows["rk4 single"] = _steps_per_s(DPOACEnv(), 0, args.seconds, 10**6)
    print(f"{'rk4':<10} {'Env':>6} {rows['rk4 single']:>14,.0f}   (DPOACEnv, one env)")
    for n in (1, 20, 1000):
        rows[f"rk4 {n}"] = _steps_per_s(DPOACVectorEnv(num_envs=n), n, args.seconds, 10**7)
        print(f"{'rk4':<10} {n:>6} {rows[f'rk4 {n}']:>14,.0f}")
    rows["dop853 1"] = _steps_per_s(DPOACVectorEnv(num_envs=1, integrator="dop853"), 1, args.seconds, 10**5)
    print(f"{'dop853':<10} {1:>6} {rows['dop853 1']:>14,.0f}   (per env; N envs cost N times as much)")
    ratio = rows["rk4 1000"] / rows["dop853 1"]
    print(f"\nratio rk4@1000 / dop853 per env: {ratio:,.0f}x  (required >= 100x)")
    ok &= ratio >= 100

    rate = lqr_success(1000, seed=0)
    print(f"\nLQR (snapped to the default levels) success over 1000 random starts, 500 steps: {rate:.1%}"
          "  (required >= 99%)")
    ok &= rate >= 0.99

    print("\nLQR success over 1000 starts by force setting (force_max N x force_levels):")
    print(f"{'F':>5} " + " ".join(f"{'K=' + str(k):>7}" for k in (2, 3, 5, 11)))
    for f in (10.0, 20.0, 30.0, 40.0):
        rates = [lqr_success(1000, seed=0, force_max=f, force_levels=k) for k in (2, 3, 5, 11)]
        print(f"{f:>5g} " + " ".join(f"{r:>7.1%}" for r in rates))

    if args.accuracy:
        accuracy_report()

    print("\nALL CRITERIA MET" if ok else "\nA CRITERION FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
