# Tabular Q-learning on a uniform grid of bins (DPOAC paper, sec. 5.2.2):
#   Q(s,a) <- (1 - alpha) Q(s,a) + alpha (r + gamma max_a' Q(s',a'))
# Every setting, its default and its range: TabularQConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/tabular_q@_here_
  - _self_
