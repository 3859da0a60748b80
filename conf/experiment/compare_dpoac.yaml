# @package _global_
# "tabular vs linear vs DQN vs the references (random, heuristic, LQR) on DPOAC": one multirun, one MLflow sweep.
#   rl-lab -m experiment=compare_dpoac
defaults:
  - override /env: dpoac
  - override /schedule: linear

runner:
  runs: 20
  episodes: 2000

hydra:
  sweeper:
    params:
      agent: tabular_q,linear_q,dqn,random,heuristic,lqr
