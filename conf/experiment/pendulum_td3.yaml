# @package _global_
# TD3 on Gymnasium's Pendulum-v1 (continuous torque in [-2, 2]) through the generic env path:
#   rl-lab experiment=pendulum_td3
# Settings: the RL Baselines3 Zoo's Pendulum-v1 TD3 (hyperparams/td3.yml: 20k env steps, gamma 0.98,
# buffer 200k, 10k random steps first, Gaussian action noise of std 0.1, step size 1e-3, 400-300
# ReLU networks, and after every episode as many gradient steps as it had env steps: Pendulum's
# episodes are all 200 steps, so train_freq=200 and gradient_steps=200). 20 runs.
defaults:
  - override /env: gym
  - override /agent: td3

env:
  id: Pendulum-v1

agent:
  gamma: 0.98
  buffer_size: 200000
  learning_starts: 10000
  action_noise: 0.1
  train_freq: 200
  gradient_steps: 200
  lr: 1.0e-3

runner:
  runs: 20
  shards: null  # one process per core, each training its share of the runs (one process's numbers, bit for bit)
  steps: 20000
  episodes: null
  # Pendulum's episodes are 200 steps, so 20k steps are 100 episodes: the summary's final return is the
  # mean of the last 10 (the last 2000 steps), not of all of training
  final_episodes: 10
