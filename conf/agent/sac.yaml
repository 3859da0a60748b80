# SAC (Haarnoja et al. 2018), twin critics, automatic entropy tuning, as Stable-Baselines3:
#   rl-lab agent=sac env=gym env.id=Pendulum-v1 runner.steps=20000
# Box action spaces only. The epsilon schedule does not apply: SAC explores through its policy.
# Every setting, its default and its range: SACConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/sac@_here_
  - _self_
