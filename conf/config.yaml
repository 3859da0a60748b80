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
  callbacks:
    # an output folder that cannot be made or written: one line naming hydra.run.dir (or hydra.sweep.dir)
    output_dir_check:
      _target_: rl_lab.cli.OutputDirCheck
  job:
    name: rl-lab
    chdir: false
  help:
    app_name: rl-lab
    header: |
      rl-lab: config-driven reinforcement-learning experiments (R runs trained as one batch, logged to MLflow).
        rl-lab env=cartpole agent=tabular_q schedule=linear runner.runs=20 runner.episodes=1000
        rl-lab --cfg job agent=linear_q        rl-lab -m agent=tabular_q,linear_q
      Groups env/agent/schedule/runner/tracking/experiment are the options; schema/* hold their typed schemas.
    footer: |
      Also: rl-lab-evaluate (greedy evaluation, videos), rl-lab-compare (overlaid curves), rl-lab-info (registries).
      Powered by Hydra (https://hydra.cc); use --hydra-help for Hydra's own flags.
  run:
    # microseconds: two commands started in the same second must not share a folder
    dir: outputs/runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra.job.num}
