# @package _global_
# PPO with a Gaussian policy on Gymnasium's Pendulum-v1 (continuous torque in [-2, 2]) through the
# generic env path (env=gym):
#   rl-lab experiment=pendulum_ppo
# Settings: the Stable-Baselines3 zoo's Pendulum PPO (4 envs x 1024 steps per rollout, gamma 0.9,
# GAE lambda 0.95, 10 epochs of minibatches of 64, lr 1e-3, clip 0.2), without its gSDE exploration
# (rl-lab's policy is SB3's default diagonal Gaussian, state-independent log-std). 20 runs.
defaults:
  - override /env: gym
  - override /agent: ppo

env:
  id: Pendulum-v1

agent:
  n_steps: 1024
  batch_size: 64
  n_epochs: 10
  gamma: 0.9
  gae_lambda: 0.95
  lr: 1.0e-3
  clip_range: 0.2
  ent_coef: 0.0

runner:
  runs: 20
  envs_per_run: 4
  steps: 200000
  episodes: null
