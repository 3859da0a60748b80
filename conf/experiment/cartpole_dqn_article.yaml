# @package _global_
# The CartPole article's DQN experiment (000 seed): 20 runs x 3000 episodes, averaged.
# Its agent: 2 x 128 ReLU MLP, Adam lr 5e-4, gamma 0.98, replay 10,000, batch 32, one update per
# env step, target synced every 20 episodes, epsilon-greedy with a fixed epsilon = 0.1.
#   rl-lab experiment=cartpole_dqn_article            (add agent.device=cuda on a GPU)
defaults:
  - override /env: cartpole
  - override /agent: dqn
  - override /schedule: constant

schedule:
  value: 0.1

runner:
  runs: 20
  episodes: 3000
