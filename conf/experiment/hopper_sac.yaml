# @package _global_
# SAC on Gymnasium's MuJoCo Hopper-v5 (needs the mujoco extra: pip install -c constraints.txt -e '.[mujoco]'):
#   rl-lab experiment=hopper_sac
# Settings: the RL Zoo's Hopper SAC (rl-baselines3-zoo hyperparams/sac.yml, its MuJoCo defaults): 10k uniformly
# random steps before learning, the rest SB3's SAC defaults (2 x 256 ReLU actor and twin critics, Adam 3e-4,
# batch 256, replay 1e6, tau 0.005, gamma 0.99, one gradient step per env step, alpha tuned automatically).
# Budget: 5 runs x 60k env steps, against the Zoo's 1e6, so that the whole command (one gradient step per env
# step after the first 10k, then 100 greedy episodes each) runs in under an hour on a 2-core machine; the
# curve is an early one. runner.shards null: one process per core, each training its share of the runs.
defaults:
  - override /env: gym
  - override /agent: sac

env:
  id: Hopper-v5

agent:
  learning_starts: 10000

runner:
  runs: 5
  shards: null
  steps: 60000
  episodes: null
