# @package _global_
# The DPOAC paper's tabular Q-learning set-up ("Machine Learning Methods
# for Control of a Double Pendulum on A Cart", sec. 5 and 7.1), to
# reproduce its result (55 of 500 steps on average after 8000 episodes):
#   rl-lab experiment=dpoac_qtable_paper
# From the paper: DPOAC with dt 0.02 s, 500-step episodes, starts within
# +-0.1 rad, push left/right; tabular Q with eq. (5); the linear epsilon decay
# from 1 over the whole training (N = the training length); 8000 episodes.
# The paper gives no bins, bounds, alpha or gamma: those below are ours. It
# integrated with scipy's order-8 Runge-Kutta; RK4 with 2 substeps stays
# close to it at a fraction of the cost (benchmarks/bench_dpoac.py prints both;
# env.integrator=dop853 for the paper's integrator).
defaults:
  - override /env: dpoac
  - override /agent: tabular_q
  - override /schedule: linear

agent:
  alpha: 0.1
  gamma: 0.99
  bins: [3, 6, 6, 3, 6, 6]    # [x, th1, th2, x', th1', th2'] over the env's bounds (ours)
schedule:
  start: 1.0
  end: 0.01                  # "normally epsilon never hits zero" (sec. 5.2.1)
  horizon: 8000
  unit: episodes             # n counts episodes, so the decay spans the 8000 episodes
runner:
  runs: 20
  episodes: 8000
  log_every: 500
  window: 100
