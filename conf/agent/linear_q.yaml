# Linear Q-learning, Q(s,a) = w_a . phi(s), semi-gradient TD(0) (DPOAC paper, sec. 5.3, Algorithm 1):
#   delta = r + gamma max_a' Q(s',a') - Q(s,a),   w_a <- w_a + alpha delta phi(s)
# features: fourier (default; Konidaris et al. 2011, per-feature step alpha/||c||), raw, paper (env=dpoac only)
defaults:
  - /schema/agent/linear_q@_here_
  - _self_

alpha: 0.0005      # tuned on CartPole (order 3): 0.0005 and 0.001 reach 500 on 3 seed sets, 0.002 collapses
gamma: 0.99
features: fourier
order: 3            # (order+1)^D features: 256 on CartPole, 4096 on DPOAC
max_coupling: null  # null: every coefficient vector; k: at most k state variables per feature
bounds: null        # null: the env's bounds (normalise to [0, 1] for the Fourier basis)
init_q: 0.0
