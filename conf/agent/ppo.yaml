# PPO (Schulman et al. 2017), clipped surrogate with GAE, as Stable-Baselines3 and CleanRL:
#   rl-lab agent=ppo runner.envs_per_run=8 runner.steps=100000
# The epsilon schedule does not apply: PPO explores through its policy (no epsilon is recorded).
# Every setting, its default and its range: PPOConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/ppo@_here_
  - _self_
