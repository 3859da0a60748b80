# The overview's basic policy ("Reinforcement Learning: An Evolution from Games to Real-World Impact"): push left when the pole angle
# is negative, else right; on DPOAC the same rule on the lower rod. Ignores epsilon.
# Every setting, its default and its range: HeuristicConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/heuristic@_here_
  - _self_
