# @package _global_
# PPO on Gymnasium's Acrobot-v1 (swing the tip above the bar; -1 per step, 500-step limit) through the
# generic env path (env=gym):
#   rl-lab experiment=acrobot_ppo
# Settings: the Stable-Baselines3 zoo's Acrobot PPO (rollouts of 256 steps, gamma 0.99, GAE lambda
# 0.94, 4 epochs, no entropy bonus) with 8 envs per run instead of its 16, SB3's default minibatch
# of 64 and step size 3e-4, and no observation normalisation; 200k env steps per run, 20 runs.
defaults:
  - override /env: gym
  - override /agent: ppo

env:
  id: Acrobot-v1

agent:
  n_steps: 256
  batch_size: 64
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.94
  lr: 3.0e-4
  ent_coef: 0.0

runner:
  runs: 20
  envs_per_run: 8
  steps: 200000
  episodes: null
