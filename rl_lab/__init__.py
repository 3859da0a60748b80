"""rl-lab: config-driven reinforcement-learning experiments.

Importing the package registers its envs and agents (lazily: nothing heavy is
imported until a name is used) and the Gymnasium id ``rl_lab/DPOAC-v0``.
"""

__version__ = "0.1.0"

from rl_lab import agents as _agents  # noqa: F401,E402  (registers built-in agents)
from rl_lab import envs as _envs  # noqa: F401,E402  (registers built-in envs)
from rl_lab import schedules as _schedules  # noqa: F401,E402
