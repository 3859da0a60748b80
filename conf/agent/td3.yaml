# TD3 (Fujimoto et al. 2018): clipped double Q, target-policy smoothing, delayed actor updates, as
# Stable-Baselines3; DDPG is agent.policy_delay=1 agent.target_policy_noise=0 agent.n_critics=1:
#   rl-lab agent=td3 env=gym env.id=Pendulum-v1 runner.steps=20000 agent.action_noise=0.1
# Box action spaces only. The epsilon schedule does not apply: TD3 explores by action noise.
# Every setting, its default and its range: TD3Config in rl_lab/config.py (written only there).
defaults:
  - /schema/agent/td3@_here_
  - _self_
