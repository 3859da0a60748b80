"""The actor-critic module of the on-policy agents, and its initialisation.

The actor maps an observation to action logits (a categorical policy over a
``Discrete`` space) or, over a 1-D ``Box`` of A dimensions, to the mean of a
diagonal Gaussian whose log standard deviations are one learned parameter per
dimension, independent of the state (``log_std``, initialised to 0:
Stable-Baselines3's ``DiagGaussianDistribution`` with its default
``log_std_init``); the critic maps it to a value. Each is a module built from
``agent.network`` (a Hydra ``_target_``, :func:`rl_lab.agents.networks.build_network`)
with the sizes filled in (with ``agent.share_trunk`` one module with both
outputs, :class:`SharedActorCritic`), and both live in one :class:`ActorCritic` whose R
copies are one :class:`~rl_lab.batched.stacked.StackedModule` (one flat
``(R, P)`` tensor, one per-run Adam).

**Initialisation** is orthogonal, as Stable-Baselines3's policies
(``ortho_init``): each ``nn.Linear`` weight ``gain * Q`` from the QR
decomposition of a normal matrix (Saxe et al. 2014, as
``torch.nn.init.orthogonal_``), drawn from the run's own generator, biases 0,
gain sqrt(2) in the trunks, 0.01 for the actor's output and 1 for the
critic's; with ``agent.ortho_init=false`` PyTorch's defaults, from the same
generator (:meth:`StackedModule.init_flat`). A Gaussian's log-stds start at
``agent.log_std_init`` (0, SB3's default) either way (:class:`LogStd`, SB3's ``log_std_init``).
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from torch import nn

from rl_lab.agents.base import require_discrete
from rl_lab.batched.stacked import stacked_call, sub_params

LOG_STD_INIT = 0.0  # Stable-Baselines3's log_std_init: every std starts at 1


class LogStd(nn.Module):
    """A Gaussian policy's log standard deviations: one parameter per action dimension, the
    same in every state (SB3's ``DiagGaussianDistribution``: ``nn.Parameter(ones(A) * log_std_init)``).
    A module of its own so that :meth:`StackedModule.init_flat` initialises it per run
    through :meth:`reset_parameters` (every run's to :data:`LOG_STD_INIT`) and leaves the
    networks' numpy draws as they are."""

    def __init__(self, n: int, init: float = LOG_STD_INIT):
        super().__init__()
        self.init = float(init)
        self.log_std = nn.Parameter(torch.full((n,), self.init))

    def reset_parameters(self) -> None:
        with torch.no_grad():
            self.log_std.fill_(self.init)


def policy_output(x: torch.Tensor, log_std: torch.Tensor | None) -> torch.Tensor:
    """The policy's output from the actor's: its logits as they are (``log_std`` None), or the
    Gaussian's ``[mean, log_std]``, the log-stds (``(A,)``, or ``(R, A)`` for ``(R, ...)``
    means) broadcast over the batch axes."""
    if log_std is None:
        return x
    shape = (*log_std.shape[:-1], *(1,) * (x.ndim - log_std.ndim), log_std.shape[-1])
    return torch.cat([x, log_std.reshape(shape).expand_as(x)], dim=-1)


class ActorCritic(nn.Module):
    """One run's policy and value, two networks: ``forward(x) -> (logits (B, A), value (B,))``;
    with ``log_std_dims = A`` (a Box) the actor's A outputs are a Gaussian's mean and
    ``forward`` gives ``[mean, log_std]`` ``(B, 2A)`` (:class:`LogStd`, entry ``dist.log_std``)."""

    def __init__(self, actor: nn.Module, critic: nn.Module, *, log_std_dims: int = 0, log_std_init: float = LOG_STD_INIT):
        super().__init__()
        self.actor, self.critic = actor, critic
        self.dist = LogStd(log_std_dims, log_std_init) if log_std_dims else None  # a categorical policy has none

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return policy_output(self.actor(x), _log_std(self)), self.critic(x).squeeze(-1)

    def stacked_forward(self, p: dict[str, torch.Tensor], x_R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """R runs at once: each network through its own ``stacked_forward`` or ``vmap``."""
        return self.policy(p, x_R), stacked_call(self.critic, sub_params(p, "critic"), x_R).squeeze(-1)

    def policy(self, p: dict[str, torch.Tensor], x_R: torch.Tensor) -> torch.Tensor:
        """The policy's output alone (acting needs no value)."""
        return policy_output(stacked_call(self.actor, sub_params(p, "actor"), x_R), p.get("dist.log_std"))


class SharedActorCritic(nn.Module):
    """One run's policy and value from one network with ``A + 1`` outputs (``agent.share_trunk``):
    its trunk is shared and its output layer holds the actor's ``A`` logits (a Box: the
    Gaussian's means, with ``log_std_dims = A`` as :class:`ActorCritic`) and the critic's
    value, which is the same as two linear heads on shared features (Stable-Baselines3's
    ``share_features_extractor``, Mnih et al. 2016's A3C network)."""

    def __init__(self, body: nn.Module, *, log_std_dims: int = 0, log_std_init: float = LOG_STD_INIT):
        super().__init__()
        self.body = body
        self.dist = LogStd(log_std_dims, log_std_init) if log_std_dims else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.body(x)
        return policy_output(out[..., :-1], _log_std(self)), out[..., -1]

    def stacked_forward(self, p: dict[str, torch.Tensor], x_R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = stacked_call(self.body, sub_params(p, "body"), x_R)
        return policy_output(out[..., :-1], p.get("dist.log_std")), out[..., -1]

    def policy(self, p: dict[str, torch.Tensor], x_R: torch.Tensor) -> torch.Tensor:
        return self.stacked_forward(p, x_R)[0]


def _log_std(module: nn.Module) -> torch.Tensor | None:
    return None if module.dist is None else module.dist.log_std


def action_layout(space: gymnasium.Space, agent: str) -> tuple[int, tuple[int, ...]]:
    """The actor's outputs and one action's shape: ``(n, ())`` for ``Discrete(n)``, ``(A, (A,))``
    for a ``Box`` of shape ``(A,)`` with finite bounds (the runner clips to them); a clear
    error for any other space."""
    if isinstance(space, gymnasium.spaces.Box):
        if len(space.shape) != 1:
            raise ValueError(f"agent {agent!r} acts in Discrete and 1-D Box action spaces; "
                             f"env's action space is {space}, of shape {space.shape}")
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"agent {agent!r} clips its Gaussian actions to the Box's bounds; "
                             f"env's action space {space} has infinite bounds")
        return int(space.shape[0]), (int(space.shape[0]),)
    if not isinstance(space, gymnasium.spaces.Discrete):
        raise ValueError(f"agent {agent!r} acts in Discrete and 1-D Box action spaces; env's action space is {space}")
    return require_discrete(space, agent), ()


def orthogonal(rng: np.random.Generator, shape: tuple[int, int], gain: float) -> np.ndarray:
    """``gain * Q`` of a normal matrix's QR decomposition, signs fixed by R's diagonal
    (the recipe of ``torch.nn.init.orthogonal_``), from ``rng``."""
    rows, cols = shape
    a = rng.normal(size=(max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q *= np.sign(np.diag(r))
    return gain * (q if rows >= cols else q.T)[:rows, :cols]
