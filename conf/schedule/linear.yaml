# DPOAC paper, sec. 5.2.1: r = max((N - n)/N, 0), eps = (start - end) r + end
# Every setting, its default and its range: LinearScheduleConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/schedule/linear@_here_
  - _self_
