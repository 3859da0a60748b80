"""DPOAC with a continuous force: PPO's Gaussian policy beside the two-level PPO and LQR, printed.

The figure (as ``bench_dpoac_dqn.py``'s): the fraction of fresh starts a greedy
agent keeps balanced for the whole 500-step episode, per run, averaged over
runs, on the same starts for every row:

* ``experiment=dpoac_ppo_continuous``: the final agents (greedy = the policy's
  mean force, clipped to +-30 N);
* ``experiment=dpoac_ppo``: the final agents on the paper's two levels;
* the LQR reference (``agent=lqr``), u = -K s unsnapped (``env.force_levels=null``)
  and snapped to the two levels.

Training both PPO presets takes about 35 minutes on 2 cores; ``--continuous DIR``
/ ``--discrete DIR`` evaluate existing output directories instead.

    python benchmarks/bench_dpoac_continuous.py [--continuous DIR] [--discrete DIR] [--starts 100]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import command, machine  # noqa: E402
from bench_dpoac_dqn import balanced, greedy_balanced, train  # noqa: E402  (the same starts and training)


def lqr_balanced(force_levels: str, runs: int, starts: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The LQR agent on ``starts`` fresh starts per run (the benchmark's env seeds)."""
    from hydra import compose, initialize_config_module

    from rl_lab.config import register_configs, to_object
    from rl_lab.experiment import build

    register_configs()
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        cfg = to_object(compose("config", overrides=["env=dpoac", "agent=lqr", f"env.force_levels={force_levels}",
                                                     f"runner.runs={runs}"]))
    return greedy_balanced(cfg, build(cfg), starts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--continuous", type=Path, help="an output dir of experiment=dpoac_ppo_continuous")
    parser.add_argument("--discrete", type=Path, help="an output dir of experiment=dpoac_ppo")
    parser.add_argument("--starts", type=int, default=100, help="fresh starts per run (default 100)")
    args = parser.parse_args()
    print(f"== DPOAC with a continuous force, greedy ({machine()})", flush=True)
    print(f"   {command()}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_dpoac_continuous-"))
    times = {}
    for name, preset in (("continuous", "dpoac_ppo_continuous"), ("discrete", "dpoac_ppo")):
        if getattr(args, name) is None:
            setattr(args, name, tmp / name)
            times[preset] = train(preset, getattr(args, name))
    rows = [("PPO final agents, continuous force", balanced(args.continuous, "agents", args.starts)),
            ("PPO final agents, two force levels", balanced(args.discrete, "agents", args.starts))]
    runs = rows[0][1][0].size
    rows += [("LQR, continuous u = -K s (reference)", lqr_balanced("null", runs, args.starts)),
             ("LQR snapped to two levels (reference)", lqr_balanced("2", runs, args.starts))]
    print(f"\nDPOAC, greedy, {args.starts} fresh starts per run (the same starts in every row):")
    print(f"{'agents':<40} {'runs':>4} {'balanced (mean)':>16} {'worst run':>10} {'steps (mean)':>13}")
    for label, (rate_R, length_R, limit) in rows:
        print(f"{label:<40} {rate_R.size:>4} {rate_R.mean():>16.1%} {rate_R.min():>10.1%} {length_R.mean():>9.1f}/{limit}")
    for name, seconds in times.items():
        print(f"trained {name} in {seconds / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
