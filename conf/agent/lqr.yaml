# Linear-quadratic regulator for DPOAC (non-learning reference; ignores epsilon).
defaults:
  - /schema/agent/lqr@_here_
  - _self_
