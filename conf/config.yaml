# rl-lab's primary config: compose an env, an agent and an epsilon schedule.
#   rl-lab env=cartpole agent=tabular_q schedule=linear runner.runs=20
# Each group option below extends its typed schema (rl_lab/config.py).
defaults:
  - rl_lab_schema
  - env: cartpole
  - agent: tabular_q
  - schedule: linear
  - runner: default
  - tracking: mlflow
  - _self_
  - optional experiment: null   # named presets, conf/experiment/*.yaml

hydra:
  job:
    chdir: false
  run:
    # microseconds: two commands started in the same second must not share a folder
    dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
