# Tabular Q-learning on a uniform grid of bins (DPOAC paper, sec. 5.2.2):
#   Q(s,a) <- (1 - alpha) Q(s,a) + alpha (r + gamma max_a' Q(s',a'))
defaults:
  - /schema/agent/tabular_q@_here_
  - _self_

alpha: 0.1
gamma: 0.99
bins: [3, 3, 8, 10]   # [x, x_dot, theta, theta_dot]: tuned for CartPole-v1 (README, Figures)
bounds: null     # null: the env's bounds
init_q: 0.0
