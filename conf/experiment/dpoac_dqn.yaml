# @package _global_
# DQN on the double inverted pendulum on a cart: beat the DPOAC paper's tabular Q
# (55 of 500 steps on average after 8000 episodes, no start balanced).
#   rl-lab experiment=dpoac_dqn
# Settings: 2 x 128 ReLU, Double DQN, Adam, batch 64, target copied every
# 1000 env steps, gamma 0.99, a large replay and the step size decayed linearly from 5e-4 to 0
# over 300k updates: a plain DQN here peaks and then forgets; the decay freezes it near its best.
# Periodic greedy evaluation keeps each run's best agent (agents/), the final ones beside it
# (agents_final/); the summary reports both, with the fraction of fresh starts balanced 500 steps.
defaults:
  - override /env: dpoac
  - override /agent: dqn
  - override /schedule: linear

agent:
  network:
    hidden: [128, 128]
  double: true
  gamma: 0.99
  lr: {name: linear, start: 5.0e-4, end: 0.0, horizon: 300000, unit: updates}
  buffer_size: 400000
  batch_size: 64
  target_update: steps
  target_every: 1000

schedule:
  start: 1.0
  end: 0.02
  horizon: 10000
  unit: steps

runner:
  runs: 20
  episodes: 2600
  eval_every: 100          # a greedy check of each run every 100 of its episodes...
  eval_every_episodes: 10  # ...of 10 fresh starts; the best check's agent is kept
  keep_best: true
  eval_episodes: 100       # after training: 100 fresh starts per run, best and final agents
