# @package _global_
# The classical-control reference on DPOAC: LQR snapped to the force levels.
defaults:
  - override /env: dpoac
  - override /agent: lqr
runner:
  runs: 20
  episodes: 100
  eval_episodes: 0
