# @package _global_
# DQN on Gymnasium's Acrobot-v1 through the generic env path (env=gym):
#   rl-lab experiment=acrobot_dqn
# Settings after the Stable-Baselines3 zoo's Acrobot DQN where rl-lab has the switch (gamma 0.99,
# lr 6.3e-4, replay 50k, target copied every 250 steps, epsilon 1 -> 0.1 over the first 12k steps),
# with a 2 x 128 network, batch 64 and one update per env step; 100k env steps per run, 20 runs.
defaults:
  - override /env: gym
  - override /agent: dqn
  - override /schedule: linear

env:
  id: Acrobot-v1

agent:
  network:
    hidden: [128, 128]
  gamma: 0.99
  lr: 6.3e-4
  buffer_size: 50000
  batch_size: 64
  target_update: steps
  target_every: 250
  loss: huber

schedule:
  start: 1.0
  end: 0.1
  horizon: 12000
  unit: steps

runner:
  runs: 20
  steps: 100000
  episodes: null
