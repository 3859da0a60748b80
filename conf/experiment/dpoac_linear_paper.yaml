# @package _global_
# The DPOAC paper's linear Q-learning set-up ("Machine Learning Methods for Control of a
# Double Pendulum on A Cart", sec. 5.3 and Algorithm 1) on the
# double inverted pendulum on a cart:
#   rl-lab experiment=dpoac_linear_paper
# The paper describes this method but never ran it (its sec. 7.2), so it gives no step size,
# discount or schedule length for it. Which value comes from where:
#   from the paper: its feature vector [x, th1, th2, x', th1', th2', y2 - y1, 2L - y2]
#     (plus our bias); two actions, push left / push right (sec. 5.3); epsilon starts at 1 and
#     decays linearly per step, eps = (1 - e) max((N - n)/N, 0) + e (sec. 5.2.1); the episode
#     set-up of its Q-table experiment (sec. 7.1: 500 steps of 0.02 s, starts within 0.1 rad,
#     failure off the track or below horizontal; these are the env's defaults) and its
#     length of 8000 episodes;
#   chosen here: alpha, gamma, N (horizon), e (end; the paper only says epsilon "normally
#     never hits zero"), 20 runs, and the env's force (2 x 30 N, rl-lab's dpoac default).
defaults:
  - override /env: dpoac
  - override /agent: linear_q
  - override /schedule: linear

agent:
  features: paper
  alpha: 0.001   # chosen: the raw features are unnormalised (angular rates of several rad/s)
  gamma: 0.99    # chosen
  init_q: 0.0    # chosen, as the paper's zero-initialised Q table (sec. 5.2.2)

schedule:
  start: 1.0       # paper: epsilon is initialised to 1
  end: 0.01        # chosen: the paper's e is not given, only that epsilon normally stays above 0
  horizon: 100000  # chosen: N in steps; episodes last ~25 steps early on, so about the first half of 8000
  unit: steps      # paper: n counts training steps

runner:
  runs: 20
  episodes: 8000   # paper: its Q-table experiment ran 8000 episodes (sec. 7.1)
