# @package _global_
# SAC pushing the DPOAC double pendulum with a continuous force in [-30, 30] N (env.force_levels=null),
# beside PPO's dpoac_ppo_continuous:
#   rl-lab experiment=dpoac_sac
# Settings: Stable-Baselines3's SAC defaults (2 x 256 ReLU actor and twin critics, Adam 3e-4, batch 256,
# tau 0.005, gamma 0.99, one gradient step per env step, alpha tuned automatically towards -dim(A)), the
# tanh-squashed action mapped onto the force's bounds, 1000 uniformly random steps before learning, a
# replay holding the whole budget. 100k env steps per run (a third of dpoac_ppo_continuous's 300k: SAC
# reuses every transition), 20 runs, 100 greedy episodes each at the end: the final agents' share of
# starts balanced for the whole episode is the figure.
defaults:
  - override /env: dpoac
  - override /agent: sac

env:
  force_levels: null

agent:
  learning_starts: 1000
  buffer_size: 100000

runner:
  runs: 20
  steps: 100000
  episodes: null
  eval_episodes: 100
