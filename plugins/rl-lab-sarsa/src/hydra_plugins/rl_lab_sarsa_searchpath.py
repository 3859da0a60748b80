"""Hydra search-path plugin of rl-lab-sarsa: adds its ``agent/sarsa.yaml`` to rl-lab.

Hydra imports every module under the ``hydra_plugins`` namespace package when
*any* Hydra app starts, so this module imports nothing beyond Hydra's own
plugin base class. The schema (which needs rl-lab) is stored only when the
search path being built is rl-lab's; rl-lab is imported by then anyway, and
other Hydra apps on the machine never see an ``agent=sarsa`` option.
"""

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

RL_LAB_CONFIG = "pkg://rl_lab.conf"  # the config_path of rl-lab and rl-lab-evaluate


class RlLabSarsaSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if not any(element.path == RL_LAB_CONFIG for element in search_path.get_path()):
            return
        from rl_lab_sarsa.config import store_schema

        store_schema()
        # appended: rl-lab's own options win if a name ever exists in both
        search_path.append(provider="rl-lab-sarsa", path="pkg://rl_lab_sarsa.conf")
