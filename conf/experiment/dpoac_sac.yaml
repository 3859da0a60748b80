# @package _global_
# SAC pushing the DPOAC double pendulum with a continuous force in [-30, 30] N (env.force_levels=null),
# beside PPO's dpoac_ppo_continuous:
#   rl-lab experiment=dpoac_sac
# Settings: Stable-Baselines3's SAC defaults (Adam 3e-4, batch 256, tau 0.005, gamma 0.99, one gradient
# step per env step, alpha tuned automatically towards -dim(A)) but dpoac_ppo_continuous's network size,
# 2 x 64 (ReLU) for the actor and the twin critics instead of SB3's 2 x 256: the comparison is then
# between the algorithms, and each update costs about 15x fewer FLOPs (6-64-64-1 against 6-256-256-1;
# the time 20 runs take is on the SAC page). The tanh-squashed action is mapped onto the force's bounds,
# 1000 uniformly random steps come before learning, and the replay holds the whole budget. 100k env
# steps per run (a third of dpoac_ppo_continuous's 300k: SAC reuses every transition), 20 runs on both
# cores (runner.shards null), 100 greedy episodes each at the end: the final agents' share of starts
# balanced for the whole episode is the figure.
defaults:
  - override /env: dpoac
  - override /agent: sac

env:
  force_levels: null

agent:
  network:
    hidden: [64, 64]
  learning_starts: 1000
  buffer_size: 100000

runner:
  runs: 20
  shards: null
  steps: 100000
  episodes: null
  eval_episodes: 100
