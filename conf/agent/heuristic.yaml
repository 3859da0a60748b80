# The overview document's basic policy (001 seed): push left when the pole angle
# is negative, else right; on DPOAC the same rule on the lower rod. Ignores epsilon.
defaults:
  - /schema/agent/heuristic@_here_
  - _self_

angle_index: null   # null: the env's angle component
