# REINFORCE, the Monte-Carlo policy gradient over whole episodes, with a learned value baseline:
#   rl-lab agent=reinforce runner.envs_per_run=8 runner.steps=300000
# The epsilon schedule does not apply: REINFORCE explores through its policy (no epsilon is recorded).
# Every setting, its default and its range: ReinforceConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/reinforce@_here_
  - _self_
