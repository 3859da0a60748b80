# @package _global_
# "tabular vs linear vs DQN on CartPole" (with the random and heuristic floors): one multirun, one MLflow sweep.
#   rl-lab -m experiment=compare_cartpole
#   rl-lab-compare sweep=<the sweep dir it prints>
defaults:
  - override /env: cartpole
  - override /schedule: linear

runner:
  runs: 20
  episodes: 1000

hydra:
  sweeper:
    params:
      agent: tabular_q,linear_q,dqn,random,heuristic
