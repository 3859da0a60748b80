# @package _global_
# PPO on CartPole-v1 with the RL Zoo's tuned hyperparameters (rl-baselines3-zoo, hyperparams/ppo.yml,
# CartPole-v1): 8 envs per run, n_steps 32, batch 256, gamma 0.98, GAE lambda 0.8, 20 epochs, step size
# 1e-3 and clip range 0.2 both decayed linearly to 0, no entropy bonus, 100k env steps per run, and
# Stable-Baselines3's default policy (2 x 64 tanh, orthogonal init). 20 runs.
#   rl-lab experiment=cartpole_ppo
defaults:
  - override /env: cartpole
  - override /agent: ppo

agent:
  n_steps: 32
  batch_size: 256
  n_epochs: 20
  gamma: 0.98
  gae_lambda: 0.8
  # both decayed linearly to 0 over the run's step budget (SB3's linear_schedule)
  lr: {name: linear, start: 1.0e-3, end: 0.0, horizon: "${runner.steps}"}
  clip_range: {name: linear, start: 0.2, end: 0.0, horizon: "${runner.steps}"}
  ent_coef: 0.0

runner:
  runs: 20
  envs_per_run: 8
  steps: 100000
  episodes: null
  eval_episodes: 100
