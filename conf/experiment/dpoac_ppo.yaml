# @package _global_
# PPO on the double inverted pendulum on a cart, the DPOAC paper's two force levels (+-30 N, 500-step
# episodes): the final agents, with no checkpoint picking, are the figure (benchmarks/bench_dpoac_dqn.py).
#   rl-lab experiment=dpoac_ppo
# Settings: SB3's PPO defaults (2 x 64 tanh actor and critic, gamma 0.99, GAE lambda 0.95, batch 256
# of rollouts of 8 envs x 128 steps per run), with 20 epochs and clip range 0.1, the step size 3e-4
# decayed linearly to 0 over the 1M env steps of each run. Tried on 4 runs: SB3's 10 epochs and clip 0.2
# level off near 455 of 500 (92% of greedy starts balanced); these settings reached 500 (100%). 20 runs.
defaults:
  - override /env: dpoac
  - override /agent: ppo

agent:
  n_steps: 128
  batch_size: 256
  n_epochs: 20
  gamma: 0.99
  gae_lambda: 0.95
  lr: {name: linear, start: 3.0e-4, end: 0.0, horizon: "${runner.steps}"}  # to 0 over the step budget
  clip_range: 0.1
  ent_coef: 0.0

runner:
  runs: 20
  envs_per_run: 8
  steps: 1000000
  episodes: null
  eval_episodes: 100
