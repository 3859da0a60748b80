# @package _global_
# Linear Q-learning with its default order-3 Fourier basis on CartPole-v1, 20 runs x 1000 episodes.
#   rl-lab experiment=cartpole_linear_q
# Its figure, the mean return over episodes 900-999, is in docs/benchmarks.md.
defaults:
  - override /env: cartpole
  - override /agent: linear_q
  - override /schedule: linear

runner:
  runs: 20
  episodes: 1000
