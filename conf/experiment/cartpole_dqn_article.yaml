# @package _global_
# The CartPole article's DQN experiment ("Introduction to Reinforcement Learning for Robot Developers"): 20 runs x 3000 episodes, averaged.
# Its agent: 2 x 128 ReLU MLP, Adam lr 5e-4, gamma 0.98, replay 10,000, batch 32, one update per
# env step, target synced every 20 episodes, epsilon-greedy with a fixed epsilon = 0.1.
#   rl-lab experiment=cartpole_dqn_article            (add agent.device=cuda on a GPU)
defaults:
  - override /env: cartpole
  - override /agent: dqn
  - override /schedule: constant

# epsilon: the constant schedule's own 0.1 (setting schedule.start here would carry over
# to `experiment=cartpole_dqn_article schedule=linear` as that schedule's start)

runner:
  runs: 20
  episodes: 3000
  # not in the article: greedy checks during training (20 fresh starts every 50 episodes of a run;
  # they change nothing in training) and each run's best checked agent kept in agents/, as
  # Stable-Baselines3's EvalCallback keeps best_model; the final agents go to agents_final/.
  # The summary evaluates both on the same 100 fresh starts per run.
  eval_every: 50
  eval_every_episodes: 20
  keep_best: true
  # not in the article either: one shard process per core, each training its share of the runs
  # from start to end (the same numbers as one process, faster; rl_lab/shards.py)
  shards: null
