"""The tanh-squashed diagonal Gaussian of SAC, for R runs' batches at once.

Haarnoja et al. 2018 ("Soft Actor-Critic Algorithms and Applications", appendix C): an action
``a = tanh(u)``, ``u = mean + std z`` with ``z`` standard normal, has the log-density

    log pi(a | s) = sum_i [ log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2) ],

and ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u))`` holds without the cancellation
that ``1 - tanh(u)^2`` suffers at large ``|u|`` (torch's ``TanhTransform.log_abs_det_jacobian``;
Stable-Baselines3 and CleanRL add 1e-6 inside the log instead). The noise ``z`` is the
caller's, drawn from the runs' own streams, so the sample is reparameterised: gradients reach
``mean`` and ``log_std`` through ``u``.

>>> import torch
>>> a, logp = squashed_gaussian(torch.zeros(1, 1, 1), torch.zeros(1, 1, 1), torch.zeros(1, 1, 1))
>>> a.item(), round(logp.item(), 6)  # tanh(0), and log N(0; 0, 1) with a unit Jacobian
(0.0, -0.918939)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

# the log-std clamp of Stable-Baselines3's SAC actor (sb3/common/policies.py: LOG_STD_MIN, LOG_STD_MAX)
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def squashed_gaussian(mean: torch.Tensor, log_std: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The action ``tanh(mean + exp(log_std) z)`` in (-1, 1) and its log-probability, summed
    over the last (action) axis."""
    u = mean + log_std.exp() * z
    gaussian = -0.5 * z.square() - log_std - _HALF_LOG_2PI  # log N(u; mean, std), since (u - mean) / std = z
    jacobian = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (gaussian - jacobian).sum(dim=-1)


def clamped_log_std(raw: torch.Tensor) -> torch.Tensor:
    """A network's log-std output clamped to [LOG_STD_MIN, LOG_STD_MAX], as SB3's SAC actor does."""
    return raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
