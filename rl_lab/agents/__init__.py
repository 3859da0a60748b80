"""Agents: the registry entries rl-lab provides (interface in :mod:`rl_lab.agents.base`)."""

from rl_lab.registry import agents

agents.register("tabular_q", "rl_lab.agents.tabular_q:TabularQ", description="tabular Q-learning on discretised bins")
agents.register("linear_q", "rl_lab.agents.linear_q:LinearQ", description="linear Q-learning on fixed features (Fourier, raw, paper)")
agents.register("random", "rl_lab.agents.baselines:RandomAgent", description="uniform random actions")
agents.register("heuristic", "rl_lab.agents.baselines:HeuristicAgent", description="push towards the lean (the overview's basic policy)")
agents.register("lqr", "rl_lab.agents.lqr:LQRAgent", description="DPOAC LQR controller (reference)")
agents.register("dqn", "rl_lab.agents.dqn:DQN", description="DQN, all runs batched in torch (Double, dueling, Huber, soft target options)")
agents.register("ppo", "rl_lab.agents.ppo:PPO", description="PPO (clipped surrogate, GAE), any torch modules as actor and critic")
agents.register("a2c", "rl_lab.agents.a2c:A2C", description="A2C (n-step or GAE advantage actor-critic), any torch modules")
agents.register("reinforce", "rl_lab.agents.reinforce:REINFORCE", description="REINFORCE (Monte-Carlo policy gradient, optional value baseline)")
agents.register("sac", "rl_lab.agents.sac:SAC", description="SAC (twin critics, squashed Gaussian, automatic entropy), Box actions")
agents.register("td3", "rl_lab.agents.td3:TD3", description="TD3 (clipped double Q, smoothing, delayed actor; DDPG by flags), Box actions")
