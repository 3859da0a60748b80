# @package _global_
# The foundation's reference figure: tabular Q on CartPole-v1, 20 runs x 1000 episodes.
#   rl-lab experiment=cartpole_tabular
defaults:
  - override /env: cartpole
  - override /agent: tabular_q
  - override /schedule: linear

runner:
  runs: 20
  episodes: 1000
