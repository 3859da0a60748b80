# `rl-lab-evaluate`: greedy evaluation of saved agents or of a non-learning agent.
#   rl-lab-evaluate agent=heuristic evaluate.episodes=500 evaluate.max_steps=200
#   rl-lab-evaluate evaluate.source=outputs/runs/<date>/<time> evaluate.video=true
defaults:
  - rl_lab_evaluate_schema
  - env: cartpole
  - agent: heuristic
  - schedule: constant
  - runner: default
  - tracking: mlflow
  - _self_

hydra:
  callbacks:
    # an output folder that cannot be made or written: one line naming hydra.run.dir (or hydra.sweep.dir)
    output_dir_check:
      _target_: rl_lab.cli.OutputDirCheck
  job:
    name: rl-lab-evaluate
    chdir: false
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
