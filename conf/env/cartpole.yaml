# Gymnasium's CartPole-v1 (its own physics), one sub-env per run.
# Every setting, its default and its range: CartPoleConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/env/cartpole@_here_
  - _self_

# typical ranges of [x, x_dot, theta, theta_dot]; the episode ends at |x| > 2.4, |theta| > 0.2095
bounds: [[-2.4, 2.4], [-3.0, 3.0], [-0.2095, 0.2095], [-3.5, 3.5]]
# default grid of discretising agents (tabular_q): tuned for CartPole-v1 (docs/benchmarks.md)
bins: [3, 3, 8, 10]
