# DQN (the CartPole article, "Introduction to Reinforcement Learning for Robot Developers"): a 2 x 128 ReLU MLP Q(s, .; theta), replay, a target net theta^-,
#   loss = mean_batch (y - Q(s, a; theta))^2,   y = r + gamma max_a' Q(s', a'; theta^-)   (no bootstrap on termination)
# one gradient step (Adam) per env step once the buffer holds a batch; all runs train as one batched computation.
# Options (the overview, "Reinforcement Learning: An Evolution from Games to Real-World Impact"): double (Double DQN target), dueling (V + A - mean A), loss=huber,
# tau < 1 (soft/Polyak target updates), lr_schedule=linear.
defaults:
  - /schema/agent/dqn@_here_
  - _self_

hidden: [128, 128]
dueling: false
double: false
loss: mse
huber_delta: 1.0
gamma: 0.98
lr: 5.0e-4
lr_schedule: constant   # linear: lr -> lr_end over lr_horizon gradient steps of each run
lr_end: 0.0
lr_horizon: 100000
adam_eps: 1.0e-8
buffer_size: 10000
batch_size: 32
target_update: episodes   # or steps
target_every: 20          # the article: after every 20th episode of the run
tau: 1.0                  # 1: copy; e.g. target_update=steps target_every=1 tau=0.005 for soft updates
device: cpu               # cuda: networks and replay on the GPU (the env stays numpy)
