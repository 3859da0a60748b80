"""Target networks for R runs: a second ``(R, P)`` parameter tensor that follows the online one.

Two ways, as Stable-Baselines3 and CleanRL write them for one run: a hard copy every N
updates (DQN, Mnih et al. 2015) and the Polyak average ``target <- (1 - tau) target + tau
online`` after every update (DDPG, TD3, SAC; SB3's ``polyak_update``). A run left out of the
mask keeps its target bit for bit.

>>> import torch
>>> online, target = torch.ones(2, 3), torch.zeros(2, 3)
>>> polyak_(target, online, 0.25, mask_R=torch.tensor([True, False]))
>>> target.tolist()
[[0.25, 0.25, 0.25], [0.0, 0.0, 0.0]]
"""

from __future__ import annotations

import torch


def polyak_(target_RP: torch.Tensor, online_RP: torch.Tensor, tau: float, mask_R: torch.Tensor | None = None) -> None:
    """``target <- (1 - tau) target + tau online`` in place, in SB3's order (``mul_`` by
    ``1 - tau``, then ``add_`` of ``tau online``), for the runs in ``mask_R`` (None: all)."""
    if mask_R is None or bool(mask_R.all()):  # every run: in place, no gather and scatter
        target_RP.mul_(1.0 - tau).add_(online_RP, alpha=tau)
        return
    rows = mask_R.nonzero().squeeze(1)
    if rows.numel():
        target_RP.index_copy_(0, rows, target_RP[rows].mul_(1.0 - tau).add_(online_RP[rows], alpha=tau))


def hard_copy_(target_RP: torch.Tensor, online_RP: torch.Tensor, mask_R: torch.Tensor | None = None) -> None:
    """``target <- online`` for the runs in ``mask_R`` (None: all)."""
    if mask_R is None or bool(mask_R.all()):
        target_RP.copy_(online_RP)
    else:
        rows = mask_R.nonzero().squeeze(1)
        target_RP.index_copy_(0, rows, online_RP[rows])


def sync_(target_RP: torch.Tensor, online_RP: torch.Tensor, tau: float, runs_R) -> None:
    """The runs ``runs_R`` (a bool array) move their target: a hard copy for ``tau`` 1, else Polyak."""
    if runs_R.any():
        mask = torch.as_tensor(runs_R, device=target_RP.device)
        if tau == 1.0:
            hard_copy_(target_RP, online_RP, mask)
        else:
            polyak_(target_RP, online_RP, tau, mask)
