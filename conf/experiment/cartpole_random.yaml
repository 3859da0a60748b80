# @package _global_
# The floor: uniformly random actions on CartPole-v1 (about 22 steps per episode).
defaults:
  - override /env: cartpole
  - override /agent: random
runner:
  runs: 20
  episodes: 1000
  eval_episodes: 0
