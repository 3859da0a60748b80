# Double inverted pendulum on a cart (the DPOAC paper, "Machine Learning Methods for Control of a
# Double Pendulum on A Cart", 2022): Lagrangian model,
# RK4 (or scipy DOP853) at dt = 0.02 s, 500-step episodes, starts within 0.1 rad of upright.
#   rl-lab env=dpoac agent=tabular_q      |  rl-lab env=dpoac agent=lqr
# Every setting, its default and its range: DPOACConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/env/dpoac@_here_
  - _self_

# typical ranges of [x, th1, th2, x', th1', th2'] for discretising/normalising agents
bounds: [[-2.4, 2.4], [-0.5, 0.5], [-0.5, 0.5], [-3.0, 3.0], [-5.0, 5.0], [-8.0, 8.0]]
# default grid of discretising agents (tabular_q): 3 x 6^4 x 3 = 11664 cells
bins: [3, 6, 6, 3, 6, 6]
