# @package _global_
# SAC on Gymnasium's Pendulum-v1 (continuous torque in [-2, 2]) through the generic env path:
#   rl-lab experiment=pendulum_sac
# Settings: the RL Baselines3 Zoo's Pendulum-v1 SAC (hyperparams/sac.yml: 20k env steps, step
# size 1e-3, the rest SB3's defaults: 2 x 256 ReLU actor and critics, batch 256, tau 0.005,
# gamma 0.99, learning_starts 100, one gradient step per env step, alpha tuned automatically). 20 runs.
defaults:
  - override /env: gym
  - override /agent: sac

env:
  id: Pendulum-v1

agent:
  lr: 1.0e-3

runner:
  runs: 20
  steps: 20000
  episodes: null
