# @package _global_
# PPO with a Gaussian policy pushing the DPOAC double pendulum with a continuous force in [-30, 30] N
# (env.force_levels=null), beside the two-level dpoac_ppo:
#   rl-lab experiment=dpoac_ppo_continuous
# dpoac_ppo's settings (2 x 64 tanh, 8 envs x 128 steps per rollout, batch 256, 20 epochs, clip 0.1,
# lr 3e-4 decayed linearly to 0) with the policy in [-1, 1] units mapped onto +-30 N
# (agent.scale_actions), 300k env steps per run, 20 runs. In newtons (a log-std starting at 0, i.e.
# a 1 N spread against 30 N forces) the same settings reached 193 of 500 after 1M steps (17.7% of
# greedy starts balanced); scaled, 4 runs reached 497 within 300k. The final agents' greedy success
# rate is the figure (benchmarks/bench_dpoac_continuous.py).
defaults:
  - dpoac_ppo
  - _self_

env:
  force_levels: null

agent:
  scale_actions: true

runner:
  steps: 300000
