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
  shards: null  # one process per core, each training its share of the runs (one process's numbers, bit for bit)
  steps: 20000
  episodes: null
  # Pendulum's episodes are 200 steps, so 20k steps are 100 episodes: the summary's final return is the
  # mean of the last 10 (the last 2000 steps), not of all of training
  final_episodes: 10
