# The documentation site: make docs (mkdocs build --strict into site/); .ci/run builds it.
# Strict: every warning fails the build, and the validation below makes warnings of a broken link,
# a broken anchor, a link that is absolute, and a page in docs/ that the nav leaves out.
site_name: rl-lab
site_description: "Config-driven reinforcement-learning experiment runner: Hydra configs, batched runs, MLflow tracking"
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  font: false  # the system's fonts: the site loads nothing from elsewhere
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

# the reference pages are generated from the code at build time (config dataclasses, presets, commands)
hooks:
  - tools/reference.py

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Get started:
      - Install: getting-started/install.md
      - Quickstart: getting-started/quickstart.md
      - Runs, seeds and budgets: getting-started/concepts.md
  - Tutorials:
      - PPO against DQN, 20 seeds: tutorials/ppo-vs-dqn.md
      - Tune an agent with Optuna: tutorials/tune-with-optuna.md
      - Write a plugin agent: writing-a-plugin.md
  - Guide:
      - Configuration and presets: guide/configuration.md
      - Budgets: guide/budgets.md
      - MLflow: guide/mlflow.md
      - Sweeps and comparisons: guide/sweeps.md
      - Hyperparameter search: guide/hyperparameter-search.md
      - Evaluation and early stopping: guide/evaluation.md
      - Checkpoints and resume: guide/checkpoints.md
      - Clusters: guide/clusters.md
      - Tracking server and outages: guide/tracking-server.md
      - How a run works: guide/how-a-run-works.md
      - Callbacks: guide/callbacks.md
      - Environments: guide/environments.md
      - Agents: guide/agents.md
      - The algorithm kit: guide/kit.md
      - Plugins: guide/plugins.md
  - Algorithms:
      - Overview: algorithms/index.md
      - Tabular Q-learning: algorithms/tabular-q.md
      - Linear Q-learning: algorithms/linear-q.md
      - DQN: algorithms/dqn.md
      - REINFORCE: algorithms/reinforce.md
      - A2C: algorithms/a2c.md
      - PPO: algorithms/ppo.md
      - SAC: algorithms/sac.md
      - TD3 and DDPG: algorithms/td3.md
  - Reference:
      - Configuration: reference/configuration.md
      - Presets: reference/presets.md
      - Commands: reference/cli.md
      - Metrics and tags: reference/logged.md
  - Benchmarks: benchmarks.md
  - Development: development.md
