# Tabular Q-learning on a uniform grid of bins (DPOAC paper, sec. 5.2.2):
#   Q(s,a) <- (1 - alpha) Q(s,a) + alpha (r + gamma max_a' Q(s',a'))
defaults:
  - /schema/agent/tabular_q@_here_
  - _self_

alpha: 0.1
gamma: 0.99
bins: null       # null: the env's bins (CartPole [3, 3, 8, 10], DPOAC [3, 6, 6, 3, 6, 6])
bounds: null     # null: the env's bounds
init_q: 0.0
