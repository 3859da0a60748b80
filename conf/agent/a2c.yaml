# A2C, the synchronous advantage actor-critic, with Stable-Baselines3's defaults (RMSprop, n_steps 5):
#   rl-lab agent=a2c runner.envs_per_run=8 runner.steps=500000
# The epsilon schedule does not apply: A2C explores through its policy (no epsilon is recorded).
# Every setting, its default and its range: A2CConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/a2c@_here_
  - _self_
