"""rl-lab's Hydra sweeper on current Optuna: ``rl-lab -m hydra/sweeper=optuna ...``.

Hydra finds it by importing ``hydra_plugins.*``; importing this package registers
the ``hydra/sweeper=optuna`` config (see :mod:`.config`). Optuna itself is only
imported when a sweep starts (``pip install -c constraints.txt -e ".[tune]"``).
"""

from hydra_plugins.rl_lab_optuna_sweeper.config import OptunaSweeperConf  # noqa: F401  (registers)

__all__ = ["OptunaSweeperConf"]
