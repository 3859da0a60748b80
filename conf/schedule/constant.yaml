# A fixed epsilon (the CartPole article's DQN explored with 0.1 throughout).
defaults:
  - /schema/schedule/constant@_here_
  - _self_

value: 0.1
