# The overview's basic policy ("Reinforcement Learning: An Evolution from Games to Real-World Impact"): push left when the pole angle
# is negative, else right; on DPOAC the same rule on the lower rod. Ignores epsilon.
defaults:
  - /schema/agent/heuristic@_here_
  - _self_

angle_index: null   # null: the env's angle component
