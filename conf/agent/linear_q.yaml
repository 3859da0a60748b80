# Linear Q-learning, Q(s,a) = w_a . phi(s), semi-gradient TD(0) (DPOAC paper, sec. 5.3, Algorithm 1):
#   delta = r + gamma max_a' Q(s',a') - Q(s,a),   w_a <- w_a + alpha delta phi(s)
# features: fourier (default; Konidaris et al. 2011, per-feature step alpha/||c||), raw, paper (env=dpoac only)
# Every setting, its default and its range: LinearQConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/linear_q@_here_
  - _self_
