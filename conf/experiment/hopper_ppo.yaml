# @package _global_
# PPO on Gymnasium's MuJoCo Hopper-v5 (needs the mujoco extra: pip install -c constraints.txt -e '.[mujoco]'):
#   rl-lab experiment=hopper_ppo
# Settings: the RL Zoo's tuned Hopper PPO (rl-baselines3-zoo hyperparams/ppo.yml, Hopper): VecNormalize on
# observations and rewards, one env per run, rollouts of 512 steps, minibatches of 32, 5 epochs, gamma 0.999,
# GAE lambda 0.99, lr 9.80828e-5, entropy 0.00229519, clip 0.2, value weight 0.835671, gradient norm 0.7;
# its policy_kwargs: 2 x 256 ReLU actor and critic, log_std_init -2, no orthogonal init; Adam's epsilon SB3's 1e-5.
# Budget: 5 runs x 500k env steps, half the Zoo's 1e6, so that the whole command (training, then 100 greedy
# episodes each) runs in under an hour on a 2-core machine. runner.shards null: one process per core, each
# training its share of the runs (the numbers of one process, bit for bit).
defaults:
  - override /env: gym
  - override /agent: ppo

env:
  id: Hopper-v5

agent:
  network:
    hidden: [256, 256]
    activation: relu
  ortho_init: false
  log_std_init: -2.0
  normalize_obs: true
  normalize_reward: true
  n_steps: 512
  batch_size: 32
  n_epochs: 5
  gamma: 0.999
  gae_lambda: 0.99
  lr: 9.80828e-5
  ent_coef: 0.00229519
  clip_range: 0.2
  vf_coef: 0.835671
  max_grad_norm: 0.7
  adam_eps: 1.0e-5

runner:
  runs: 5
  shards: null
  envs_per_run: 1
  steps: 500000
  episodes: null
