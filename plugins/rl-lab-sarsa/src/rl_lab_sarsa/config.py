"""The structured schema of ``agent=sarsa``, in rl-lab's style.

The search-path plugin stores it in Hydra's ConfigStore as
``schema/agent/sarsa`` (package ``agent``), and ``conf/agent/sarsa.yaml``
extends it, exactly like rl-lab's built-in agents. It subclasses rl-lab's
``AgentConfig`` because rl-lab's root schema types ``agent`` as one, and uses
``rl_lab.config.field`` so rl-lab's start-up check enforces the ranges.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from rl_lab.config import AgentConfig, field


@dataclass
class SarsaConfig(AgentConfig):
    """Tabular SARSA: Q(s,a) <- Q(s,a) + alpha (r + gamma Q(s',a') - Q(s,a)), a' the action taken next."""

    name: str = "sarsa"
    alpha: float = field(0.1, gt=0.0, le=1.0)  # step size
    gamma: float = field(0.99, ge=0.0, le=1.0)  # discount factor
    # bins per observation dimension (one value is used for every dimension);
    # null: the env's `bins` (its default grid for discretising agents, as tabular_q)
    bins: Optional[list[int]] = field(None, ge=1)
    # [low, high] clip bounds per dimension; null takes the env's `bounds`
    bounds: Optional[list[list[float]]] = None
    init_q: float = 0.0  # initial Q value; > 0 is optimistic and explores more

    def check(self) -> list[tuple[str, str]]:
        for i, pair in enumerate(self.bounds or []):
            if len(pair) != 2 or not pair[0] < pair[1]:
                return [("bounds", f"entry {i} must be [low, high] with low < high, got {list(pair)}")]
        return []


def store_schema() -> None:
    """Put the schema where ``conf/agent/sarsa.yaml``'s defaults list looks for it."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(group="schema/agent", name="sarsa", node=SarsaConfig, package="agent")
