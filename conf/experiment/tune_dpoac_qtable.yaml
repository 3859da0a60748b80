# @package _global_
# Tune the DPOAC paper's tabular Q-learning (experiment=dpoac_qtable_paper): the
# paper gives no bins, alpha or gamma, and our preset's guesses stay below its
# 55 of 500 steps. An Optuna study of 30 trials over bins, alpha, gamma and the
# epsilon schedule, each trial the paper's 8000 episodes:
#   rl-lab -m experiment=tune_dpoac_qtable
# Each trial runs 5 runs, not 20: a batched env costs about the same per vector
# step either way, so 5 runs take well under half of 20's time. After the trials
# the best one is re-run at the paper's 20 runs (rerun_best), and that is the
# figure to compare with the paper's.
# Trials report a greedy check every 500 episodes (20 fresh starts per run, no
# exploration; they change nothing in training); the median pruner stops a trial
# below the median of the earlier ones at the same episode, after 5 complete
# trials and 2000 episodes. Greedy checks, not the training returns: those are
# played with the schedule's epsilon, so at episode 2000 a trial that decays over
# 8000 episodes looks worse than one that decays over 4000, and a median pruner on
# them stopped every long-horizon trial at its first chance.
defaults:
  - dpoac_qtable_paper
  - override /hydra/sweeper: optuna

runner:
  runs: 5
  eval_every: 500
  eval_every_episodes: 20
  eval_episodes: 100
  save_agents: false
  value_slice: false
  progress: log

hydra:
  sweeper:
    n_trials: 30
    direction: maximize
    study_name: tune_dpoac_qtable
    rerun_best: ["runner.runs=20"]
    pruner: median
    pruner_args: {n_startup_trials: 5, n_warmup_steps: 2000}
    params:
      # [x, th1, th2, x', th1', th2'] over the env's bounds; 3-6-6-3-6-6 is the paper preset's
      agent.bins: choice([3,6,6,3,6,6],[1,6,6,1,6,6],[1,8,8,1,8,8],[3,8,8,3,8,8],[1,4,4,3,6,6],[1,10,10,1,10,10])
      agent.alpha: tag(log,interval(0.02,0.5))
      agent.gamma: choice(0.9,0.95,0.99,0.995)
      schedule.end: choice(0.0,0.01,0.05)
      schedule.horizon: choice(4000,6000,8000)   # the decay's N, in episodes (the paper: the whole 8000)
