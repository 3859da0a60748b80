"""Q(s, a) critics for continuous actions: n networks on the concatenated (observation, action).

TD3's and SAC's twin critics (Fujimoto et al. 2018, "Addressing Function Approximation Error
in Actor-Critic Methods": the smaller of two estimates curbs the overestimation of one) are
``Critics(make, n=2)``; each is any module from ``agent.critic_network`` with ``n_inputs =
obs + action`` and one output.

>>> import torch
>>> from rl_lab.agents.networks import MLP
>>> Critics(lambda: MLP(3, 1, hidden=[8]), n=2)(torch.zeros(5, 3)).shape
torch.Size([5, 2])
"""

from __future__ import annotations

from typing import Callable, Mapping

import torch
from torch import nn

from rl_lab.batched.stacked import stacked_call, sub_params


class Critics(nn.Module):
    """``n`` Q-networks ``q0 .. q{n-1}``; ``forward(x)`` stacks their outputs on the last axis."""

    def __init__(self, make: Callable[[], nn.Module], n: int = 2):
        super().__init__()
        self.names = [f"q{i}" for i in range(n)]
        for name in self.names:
            self.add_module(name, make())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([getattr(self, name)(x) for name in self.names], dim=-1)

    def stacked_forward(self, p: Mapping[str, torch.Tensor], x_R: torch.Tensor) -> torch.Tensor:
        """R runs at once: each critic's own stacked forward (rl_lab.batched.stacked.stacked_call)."""
        return torch.cat([stacked_call(getattr(self, name), sub_params(p, name), x_R) for name in self.names], dim=-1)
