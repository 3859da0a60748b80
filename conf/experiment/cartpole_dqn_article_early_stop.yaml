# @package _global_
# The CartPole article's experiment (cartpole_dqn_article: its agent, its fixed epsilon 0.1,
# 20 runs x 3000 episodes) with per-run early stopping, a runner feature the article does not have:
#   rl-lab experiment=cartpole_dqn_article_early_stop
# Every 50 episodes a run's agent plays 20 fresh starts at the training epsilon (0.1), so a check
# scores it as its curve will play it; at CartPole-v1's reward threshold (a mean of 475) the run
# stops learning, set back to the weights that scored, and plays on. The figures, beside the
# article preset's, are in docs/benchmarks.md.
defaults:
  - cartpole_dqn_article
  - _self_

runner:
  eval_epsilon: 0.1
  stop_learning_at: 475
