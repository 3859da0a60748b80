"""The kernel floor under the two throughput targets, printed: what is left of each
target's time budget once the kernels that any torch implementation of the same
numbers must run have run.

Issue 18 asks the article's DQN (``experiment=cartpole_dqn_article``) for 20k env
steps/s on this 2-core machine (about 12x the article's own loop, measured here
in the same invocation as bench_dqn.py measures it); issue 14 asks the RL Zoo's
PPO (``experiment=cartpole_ppo``) for 8x Stable-Baselines3's PPO run as two
single-seed processes (bench_ppo.py's reference, measured here too when
Stable-Baselines3 is installed). For each, on one torch thread (one core; the
2-core figure is half, the best two processes can do):

* DQN, per env step of a process of 10 runs (2 such processes fill the machine):
  the four 128 x 128 layer products of the update (the online and target
  forwards, the backward's dW and dX) timed alone on warm caches, and the FLOPs
  of the whole step (update and acting) at this core's measured matmul peak.
  Against them: the step's budget at the target, and rl-lab's own step, measured
  through its runner (one process of 10 runs, ``agent.workers=1``).
* PPO, per gradient step of 20 runs x 256 rows and in total over the preset's
  100k env steps per run: the 64 x 64 layer products (forward, dW, dX of the
  actor's and the critic's second layers) and the 4 tanh activations of each
  row, timed alone, plus the rollout's tanh; and the whole update's FLOPs at the
  matmul peak. Against them: the whole command's budget at 8x the reference, and
  rl-lab's own gradient step, measured through its runner (one process,
  ``agent.workers=1``, the first 10,240 env steps per run), eager and, where a C++ compiler
  is on PATH, with ``agent.compile=true``.

These are lower bounds: every other kernel (the small layers, the loss, Adam,
the replay, the env) and all of Python are left out.

    python benchmarks/bench_floor.py [--skip-sb3] [--skip-rl-lab] [--only dqn|ppo]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_common import command, machine  # noqa: E402
from bench_dqn import matmul_peak, ours, reference  # noqa: E402

from rl_lab.cli import keep_freed_memory  # noqa: E402
from rl_lab.config import compiler_missing  # noqa: E402

DQN_TARGET = 20_000  # env steps/s on both cores (issue 18)
DQN_RATIO = 12  # ... about 12x the article's loop as two processes
PPO_RATIO = 8  # rl-lab's whole command against Stable-Baselines3's two processes (issue 14)


def seconds(fn, calls: int = 200, reps: int = 7) -> float:
    """Median seconds per call of ``fn`` over ``reps`` timed blocks of ``calls`` (after a warm-up block)."""
    for _ in range(calls):
        fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls)
    return statistics.median(times)


def dqn_floor(peak: float, R: int = 10, B: int = 32, H: int = 128, O: int = 4, A: int = 2) -> dict:
    """The article's update at R runs: the 128 x 128 products alone, and the step's FLOPs at ``peak``."""
    g = torch.Generator().manual_seed(0)
    h, w, b = (torch.randn(R, B, H, generator=g), torch.randn(R, H, H, generator=g), torch.randn(R, 1, H, generator=g))
    dz = torch.randn(R, B, H, generator=g)
    big = {
        "forward (online and target), 2 x baddbmm": 2 * seconds(lambda: torch.baddbmm(b, h, w)),
        "backward dW = h^T dz, bmm": seconds(lambda: torch.bmm(h.transpose(1, 2), dz)),
        "backward dX = dz W^T, bmm": seconds(lambda: torch.bmm(dz, w.transpose(1, 2))),
    }
    macs = O * H + H * H + H * A  # one row through the MLP
    # per run: online and target forwards on B rows, the backward (dW everywhere, dX past the first
    # layer) and acting (one row), as bench_dqn.update_flops counts them
    flops = R * (2 * 2 * B * macs + 2 * B * macs + 2 * B * (macs - O * H) + 2 * macs)
    return {"big": big, "big_s": sum(big.values()), "flops": flops, "flops_s": flops / (peak * 1e9)}


def ppo_floor(peak: float, R: int = 20, rows: int = 256, H: int = 64, O: int = 4, E: int = 8, T: int = 32,
              epochs: int = 20, steps: int = 100_000) -> dict:
    """The RL Zoo's PPO at R runs (64 x 64 tanh actor and critic): per gradient step and in total."""
    g = torch.Generator().manual_seed(0)
    x, w, b = (torch.randn(R, rows, H, generator=g), torch.randn(R, H, H, generator=g), torch.randn(R, 1, H, generator=g))
    x_act = torch.randn(R, E, H, generator=g)
    per_step = {
        "tanh of 4 layers (actor 2, critic 2)": 4 * seconds(lambda: torch.tanh(x), calls=50),
        "64 x 64 forward, 2 x baddbmm": 2 * seconds(lambda: torch.baddbmm(b, x, w), calls=50),
        "64 x 64 dW, 2 x bmm": 2 * seconds(lambda: torch.bmm(x.transpose(1, 2), x), calls=50),
        "64 x 64 dX, 2 x bmm": 2 * seconds(lambda: torch.bmm(x, w.transpose(1, 2)), calls=50),
    }
    rollouts = steps // (E * T)
    grad_steps = rollouts * epochs * (E * T // rows)
    act_tanh = 4 * seconds(lambda: torch.tanh(x_act)) * rollouts * T
    macs = 2 * (O * H + H * H) + H * 2 + H  # one row through the actor and the critic
    flops = R * rows * (2 * macs + 2 * macs + 2 * (macs - 2 * O * H)) * grad_steps
    return {"per_step": per_step, "step_s": sum(per_step.values()), "grad_steps": grad_steps,
            "kernels_s": sum(per_step.values()) * grad_steps + act_tanh, "act_tanh_s": act_tanh,
            "flops": flops, "flops_s": flops / (peak * 1e9), "env_steps": R * steps}


def ppo_step(steps: int = 10_240, compile: bool = False) -> float:
    """Seconds per gradient step of ``experiment=cartpole_ppo``'s update, one process, through the runner
    (``compile``: ``agent.compile=true``, its first update, which compiles, left out as every first one is)."""
    from hydra import compose, initialize_config_module

    from rl_lab.config import register_configs, to_object
    from rl_lab.experiment import build
    from rl_lab.runner import Runner

    register_configs()
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        cfg = to_object(compose("config", overrides=["experiment=cartpole_ppo", f"runner.steps={steps}",
                                                     "agent.workers=1", f"agent.compile={str(compile).lower()}"]))
    built = build(cfg)
    agent, update, spent = built.agent, type(built.agent).update, []

    def timed_update() -> None:
        start = time.perf_counter()
        update(agent)
        spent.append(time.perf_counter() - start)

    agent.update = timed_update
    Runner(env=built.env, agent=agent, schedule=built.schedule, episodes=cfg.runner.episodes, steps=cfg.runner.steps,
           seeds=built.seeds, env_seeds=built.env_seeds).run()
    agent.close()
    epochs_x_minibatches = cfg.agent.n_epochs * cfg.runner.envs_per_run * cfg.agent.n_steps // cfg.agent.batch_size
    return statistics.median(spent[1:]) / epochs_x_minibatches


def print_dqn(peak: float, skip_rl_lab: bool) -> None:
    print("reference: the article's loop, 2 processes x 1 thread at once, 20000 env steps each ...", flush=True)
    ref = reference(20_000)["steps_per_s"]
    target = max(DQN_TARGET, DQN_RATIO * ref)
    budget = 10 / (target / 2)  # a 10-run process's step, two such processes
    floor = dqn_floor(peak)
    print(f"  combined {ref:.0f} env steps/s; target {DQN_TARGET} env steps/s ({DQN_TARGET / ref:.1f}x it), "
          f"{DQN_RATIO}x = {DQN_RATIO * ref:.0f}/s")
    print(f"DQN (article preset), one env step of a 10-run process at {target:.0f} env steps/s on 2 processes: "
          f"budget {budget * 1e3:.2f} ms")
    for name, s in floor["big"].items():
        print(f"  {name}: {s * 1e3:.3f} ms")
    print(f"  the four 128 x 128 products: {floor['big_s'] * 1e3:.3f} ms ({floor['big_s'] / budget:.0%} of the budget), "
          f"leaving {(budget - floor['big_s']) * 1e3:.2f} ms for everything else")
    print(f"  the whole step's {floor['flops'] / 1e6:.1f} MFLOP at the {peak:.0f} GFLOP/s matmul peak: "
          f"{floor['flops_s'] * 1e3:.3f} ms ({floor['flops_s'] / budget:.0%} of the budget)")
    if skip_rl_lab:
        return
    mine = ours(6000, 1, runs=10, flops=False)
    step = 10 / mine["steps_per_s"]
    print(f"  rl-lab, one process of 10 runs through its runner: {mine['steps_per_s']:.0f} env steps/s = "
          f"{step * 1e3:.2f} ms per step, of which {(step - floor['big_s']) * 1e3:.2f} ms beside the four products "
          f"(the target leaves {(budget - floor['big_s']) * 1e3:.2f})")


def print_ppo(peak: float, skip_sb3: bool, skip_rl_lab: bool) -> None:
    floor = ppo_floor(peak)
    print(f"PPO (cartpole_ppo), a gradient step of 20 runs x 256 rows, one core ({floor['grad_steps']} steps "
          f"in the command):")
    for name, s in floor["per_step"].items():
        print(f"  {name}: {s * 1e3:.3f} ms")
    one_core = floor["kernels_s"]
    print(f"  these kernels over the command: {one_core:.1f} s on one core (the rollout's tanh "
          f"{floor['act_tanh_s']:.1f} s of it), {one_core / 2:.1f} s on 2 cores")
    print(f"  the update's {floor['flops'] / 1e12:.2f} TFLOP at the {peak:.0f} GFLOP/s matmul peak: "
          f"{floor['flops_s']:.1f} s on one core, {floor['flops_s'] / 2:.1f} s on 2")
    if not skip_rl_lab:
        for compiled in (False, True) if compiler_missing() is None else (False,):
            mine = ppo_step(compile=compiled)
            print(f"  rl-lab's gradient step ({'agent.compile=true' if compiled else 'eager'}), one process through "
                  f"its runner: {mine * 1e3:.2f} ms, {(mine - floor['step_s']) * 1e3:.2f} ms of it beside these kernels "
                  f"({(mine - floor['step_s']) / mine:.0%} of the step)", flush=True)
    if skip_sb3 or importlib.util.find_spec("stable_baselines3") is None:
        print("  (Stable-Baselines3 not measured: pip install -c constraints.txt -e '.[bench]' for the budget)")
        return
    from bench_ppo import sb3_reference

    ref = sb3_reference("ppo", 100_000)
    budget = floor["env_steps"] / (PPO_RATIO * ref["steps_per_s"])
    print(f"  Stable-Baselines3, 2 single-seed processes at once: {ref['steps_per_s']:.0f} env steps/s combined; "
          f"{PPO_RATIO}x leaves rl-lab's whole command {budget:.1f} s for {floor['env_steps']} env steps; "
          f"these kernels alone take {one_core / 2 / budget:.0%} of it on 2 cores")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-sb3", action="store_true", help="no Stable-Baselines3 reference (no PPO budget)")
    ap.add_argument("--skip-rl-lab", action="store_true", help="no rl-lab steps through the runner")
    ap.add_argument("--only", choices=("dqn", "ppo"), help="one of the two floors")
    args = ap.parse_args()
    print(f"== the kernel floor under the throughput targets ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    torch.set_num_threads(1)
    keep_freed_memory()  # as the rl-lab command does
    peak = matmul_peak()
    print(f"fp32 matmul peak, one thread: {peak:.1f} GFLOP/s")
    if args.only != "ppo":
        print_dqn(peak, args.skip_rl_lab)
    if args.only != "dqn":
        print_ppo(peak, args.skip_sb3, args.skip_rl_lab)


if __name__ == "__main__":
    main()
