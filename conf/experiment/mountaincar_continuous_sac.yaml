# @package _global_
# SAC with gSDE on Gymnasium's MountainCarContinuous-v0 (a force in [-1, 1]; +100 at the flag, minus
# 0.1 a^2 per step, 999 steps at most) through the generic env path:
#   rl-lab experiment=mountaincar_continuous_sac
# Settings: the RL Baselines3 Zoo's tuned MountainCarContinuous-v0 SAC (hyperparams/sac.yml: 50k env
# steps, step size 3e-4, buffer 50k, batch 512, a fixed entropy weight 0.1, 32 gradient steps after every
# 32 env steps, gamma 0.9999, tau 0.01, no random warm-up, gSDE exploration (use_sde) with
# log_std_init -3.67, and net_arch [64, 64]: 2 x 64 ReLU actor and critics). 20 runs.
defaults:
  - override /env: gym
  - override /agent: sac

env:
  id: MountainCarContinuous-v0

agent:
  network:
    hidden: [64, 64]
  lr: 3.0e-4
  buffer_size: 50000
  batch_size: 512
  ent_coef: 0.1
  train_freq: 32
  gradient_steps: 32
  gamma: 0.9999
  tau: 0.01
  learning_starts: 0
  use_sde: true
  log_std_init: -3.67

runner:
  runs: 20
  steps: 50000
  episodes: null
  # episodes last 999 steps until a run reaches the flag and ~100 after, so 50k steps are 50 to a few
  # hundred episodes: the summary's final return is the mean of each run's last 10 (about its last
  # 1000 steps once solved), not of all of training
  final_episodes: 10
