# @package _global_
# PPO, A2C, REINFORCE and the tuned DQN side by side on CartPole-v1, on one env-step budget.
# One multirun, one MLflow sweep: each job is one of the four tuned presets (cartpole_ppo, cartpole_a2c,
# cartpole_reinforce, cartpole_dqn: their agents, envs per run and 20 runs, seeds runner.seed + k)
# with the same budget, runner.steps=100000 env steps per run (PPO's tuned budget; it replaces the
# presets' own, A2C's 500k, REINFORCE's 200k and DQN's 400 episodes). PPO, A2C and REINFORCE step 8
# envs per run, DQN one: steps, not episodes or updates, are what the four spend alike, so compare
# them on x=steps.
#   rl-lab -m experiment=compare_cartpole_steps
#   rl-lab-compare sweep=<the sweep dir it prints> x=steps
# rl-lab-compare overlays the four learning curves by env step (compare.png) and, from each run's
# final return (the mean of its last runner.final_episodes episodes), prints and saves the IQM with
# stratified bootstrap CIs (compare_iqm.png), the performance profiles (compare_profile.png) and the
# probability of improvement of each agent over each other one (Agarwal et al. 2021; needs
# pip install 'rl-lab[compare]'). A smaller trial (the budget typed on the command line wins):
#   rl-lab -m experiment=compare_cartpole_steps runner.runs=4 runner.steps=20000
# Other seeds: runner.seed=100; in parallel: hydra/launcher=joblib (pip install 'rl-lab[launchers]').
defaults:
  - override /env: cartpole

hydra:
  sweeper:
    params:
      # each job adds one preset (the `+` and `@_global_` put it beside this one, after it)
      +experiment@_global_: cartpole_ppo,cartpole_a2c,cartpole_reinforce,cartpole_dqn
      runner.steps: 100000
