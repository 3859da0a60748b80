"""rl-lab-sarsa: tabular SARSA as an rl-lab plugin (``rl-lab agent=sarsa``).

Nothing is imported here: rl-lab finds the agent through the ``rl_lab.agents``
entry point (``rl_lab_sarsa.agent:Sarsa``) and imports it only when
``agent=sarsa`` is used; Hydra finds the config option through
``hydra_plugins/rl_lab_sarsa_searchpath.py``.
"""

__version__ = "0.1.0"
