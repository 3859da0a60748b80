# DPOAC paper, sec. 5.2.1: r = max((N - n)/N, 0), eps = (start - end) r + end
defaults:
  - /schema/schedule/linear@_here_
  - _self_

start: 1.0
end: 0.0        # greedy (ties broken at random) once n >= horizon
horizon: 40000
unit: steps
