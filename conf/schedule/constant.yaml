# A fixed epsilon (the CartPole article's DQN explored with 0.1 throughout).
# Every setting, its default and its range: ConstantScheduleConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/schedule/constant@_here_
  - _self_
