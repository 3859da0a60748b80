# @package _global_
# Tabular Q-learning on Gymnasium's MountainCar-v0 through the generic env path (env=gym): the
# observation space's bounds ([-1.2, 0.6] x [-0.07, 0.07]) on a 20 x 20 grid.
#   rl-lab experiment=mountaincar_tabular
# Greedy from the start (epsilon 0): every reward is -1, so Q = 0 everywhere is optimistic and the
# untried actions are the ones that look best; that explores the grid (Sutton and Barto 2018, sec. 2.6).
# Tried on 4 runs: alpha 0.2 / gamma 0.99 ended at -186 after 1500 episodes, epsilon 1 -> 0 over 1500
# episodes at -178 after 3000, a 30 x 30 grid at -163 after 3000; these settings -157 after 1500.
defaults:
  - override /env: gym
  - override /agent: tabular_q
  - override /schedule: constant

env:
  id: MountainCar-v0
  bins: [20, 20]

agent:
  alpha: 0.5
  gamma: 1.0  # episodic, undiscounted (Sutton and Barto's Mountain Car)

schedule:
  start: 0.0  # a constant schedule holds its start

runner:
  runs: 20
  episodes: 1500
