# @package _global_
# A tuned DQN on CartPole-v1, beside the article's own set-up (cartpole_dqn_article):
#   rl-lab experiment=cartpole_dqn
# The article's agent peaks and then forgets (its runs drift off the track).
# These settings follow the Stable-Baselines3 zoo's CartPole DQN where rl-lab has the switch
# (lr 2.3e-3, batch 64, replay 100k, gamma 0.99, target copied every 10 steps, epsilon 1 -> 0.04
# early), keep the article's 2 x 128 network and one update per env step, and decay the step size
# linearly to 0 over 150k updates. Each run stops learning at its first greedy check with 20 of 20
# starts at 500 (runner.stop_learning_at), keeping the weights that scored. Its figures are in the
# docs/benchmarks.md.
defaults:
  - override /env: cartpole
  - override /agent: dqn
  - override /schedule: linear

agent:
  network:
    hidden: [128, 128]
  gamma: 0.99
  lr: {name: linear, start: 2.3e-3, end: 0.0, horizon: 150000, unit: updates}
  buffer_size: 100000
  batch_size: 64
  target_update: steps
  target_every: 10

schedule:
  start: 1.0
  end: 0.04
  horizon: 8000
  unit: steps

runner:
  runs: 20
  episodes: 400
  eval_every: 25
  eval_every_episodes: 20
  keep_best: true
  stop_learning_at: 500
