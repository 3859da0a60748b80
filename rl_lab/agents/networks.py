"""Q-networks as ordinary ``torch.nn.Module`` s (one run, one network).

The network's author writes a plain module; running R of them at once is the
agent's business (:mod:`rl_lab.agents.dqn` stacks the parameters of R copies
on a leading run axis and evaluates them with batched matmuls). The agent
relies only on the structure given here: a trunk of ``Linear`` + ReLU layers,
then either one ``Linear`` head (Q directly) or the dueling pair
(``value``: 1 output, ``advantage``: one output per action).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


class QNetwork(nn.Module):
    """MLP Q(s, .): the CartPole article's DQN is ``QNetwork(4, 2, [128, 128])``.

    With ``dueling=True`` the head is Wang et al.'s ("Dueling Network
    Architectures for Deep Reinforcement Learning", 2016,
    https://arxiv.org/abs/1511.06581; also sec. 16 of the overview
    "Reinforcement Learning: An Evolution from Games to Real-World Impact"):
    Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a').
    """

    def __init__(self, n_inputs: int, n_actions: int, hidden: Sequence[int] = (128, 128), dueling: bool = False):
        super().__init__()
        sizes = [n_inputs, *hidden]
        self.trunk = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.dueling = dueling
        if dueling:
            self.value = nn.Linear(sizes[-1], 1)
            self.advantage = nn.Linear(sizes[-1], n_actions)
        else:
            self.head = nn.Linear(sizes[-1], n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.trunk:
            x = torch.relu(layer(x))
        if self.dueling:
            adv = self.advantage(x)
            return self.value(x) + adv - adv.mean(dim=-1, keepdim=True)
        return self.head(x)
