# Uniformly random actions (non-learning baseline).
defaults:
  - /schema/agent/random@_here_
  - _self_
