# DQN (the CartPole article, "Introduction to Reinforcement Learning for Robot Developers"): a 2 x 128 ReLU MLP Q(s, .; theta), replay, a target net theta^-,
#   loss = mean_batch (y - Q(s, a; theta))^2,   y = r + gamma max_a' Q(s', a'; theta^-)   (no bootstrap on termination)
# one gradient step (Adam) per env step once the buffer holds a batch; all runs train as one batched computation.
# Options (the overview, "Reinforcement Learning: An Evolution from Games to Real-World Impact"): double (Double DQN target), dueling (V + A - mean A), loss=huber,
# tau < 1 (soft/Polyak target updates), agent.lr a schedule (rl_lab/schedules.py), prioritized (prioritized replay,
#   Schaul et al. 2016: per_alpha, per_beta a schedule over env steps, per_eps).
# The network: agent.network, a Hydra _target_ mapping built with n_inputs/n_outputs filled in (default: rl_lab.agents.networks.MLP,
#   2 x 128 ReLU), e.g. agent.network.hidden=[64,64] agent.network.activation=tanh, or any importable torch.nn.Module.
# Every setting, its default and its range: DQNConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/dqn@_here_
  - _self_
