# @package _global_
# A2C on CartPole-v1 with the RL Zoo's settings (rl-baselines3-zoo, hyperparams/a2c.yml, CartPole-v1):
# 8 envs per run, 500k env steps per run, no entropy bonus, otherwise Stable-Baselines3's A2C defaults
# (n_steps 5, gamma 0.99, RMSprop lr 7e-4, n-step returns, 2 x 64 tanh). 20 runs.
#   rl-lab experiment=cartpole_a2c
defaults:
  - override /env: cartpole
  - override /agent: a2c

agent:
  ent_coef: 0.0

runner:
  runs: 20
  envs_per_run: 8
  steps: 500000
  episodes: null
  eval_episodes: 100
