# Tabular SARSA (on-policy TD control) on a uniform grid of bins, from the
# rl-lab-sarsa plugin:
#   Q(s,a) <- Q(s,a) + alpha (r + gamma Q(s',a') - Q(s,a)),  a' the action actually taken next
defaults:
  - /schema/agent/sarsa@_here_
  - _self_

alpha: 0.1
gamma: 0.99
bins: null       # null: the env's bins (CartPole [3, 3, 8, 10], DPOAC [3, 6, 6, 3, 6, 6])
bounds: null     # null: the env's bounds
init_q: 0.0
