# @package _global_
# The overview document's basic policy on CartPole-v1 (push towards the lean; about 42 steps).
# Its evaluation check: rl-lab-evaluate agent=heuristic runner.runs=1 evaluate.episodes=500 evaluate.max_steps=200
defaults:
  - override /env: cartpole
  - override /agent: heuristic
runner:
  runs: 20
  episodes: 1000
  eval_episodes: 0
