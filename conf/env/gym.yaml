# Any registered Gymnasium id, R x E sub-envs with per-run seeds (rl_lab/envs/gym.py):
#   rl-lab env=gym env.id=Acrobot-v1 agent=ppo        rl-lab env=gym env.id=Pendulum-v1 agent=ppo
#   rl-lab env=gym env.id=MountainCar-v0 +env.kwargs.goal_velocity=0.01 agent=tabular_q env.bins=[20,20]
# Time limit and "solved" return come from the id's spec (env.max_episode_steps / env.reward_threshold
# override them); discretising agents take their bounds from the observation space, or env.bounds.
# Every setting, its default and its range: GymEnvConfig in rl_lab/config.py (written only there).
defaults:
  - /schema/env/gym@_here_
  - _self_
