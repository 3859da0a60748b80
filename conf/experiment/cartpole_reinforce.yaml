# @package _global_
# REINFORCE with a learned value baseline on CartPole-v1, tuned here (4-run then 20-run trials):
# 8 envs per run and n_steps 32 (an update every 256 transitions per run, from the episodes that ended
# in it; the others are carried over), Adam at 3e-3 decayed linearly to 0 over the budget (a steady
# policy at the end), no gradient clipping (the critic's MSE on unnormalised returns would set the
# clip's scale), normalised G - V, gamma 0.99, no entropy bonus, 200k env steps per run, SB3's
# 2 x 64 tanh policy and value nets. 20 runs.
#   rl-lab experiment=cartpole_reinforce
defaults:
  - override /env: cartpole
  - override /agent: reinforce

agent:
  n_steps: 32
  lr: {name: linear, start: 3.0e-3, end: 0.0, horizon: "${runner.steps}"}  # to 0 over the step budget
  max_grad_norm: null
  gamma: 0.99
  baseline: true
  normalize_returns: true
  ent_coef: 0.0

runner:
  runs: 20
  envs_per_run: 8
  steps: 200000
  episodes: null
  eval_episodes: 100
