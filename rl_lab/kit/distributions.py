"""The policies' distributions, for R runs' batches at once (any leading axes): the
categorical (logits), the diagonal Gaussian of the policy-gradient agents (its network's
output ``[mean, log_std]``, or a state-independent log-std appended to the mean), and the
tanh-squashed Gaussian of SAC.

**Categorical and diagonal Gaussian.** :func:`log_prob` and :func:`entropy` are
``torch.distributions.Categorical`` / ``Normal(mu, std)`` summed over the action axis
(SB3's ``sum_independent_dims``), written out (tests/test_gaussian_policy.py).

**Squashed Gaussian.** Haarnoja et al. 2018 ("Soft Actor-Critic Algorithms and Applications", appendix C): an action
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

LOG_2PI = math.log(2.0 * math.pi)


def gaussian_split(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean and the log-std halves of a Gaussian policy's output ``[mean, log_std]`` (last axis 2A)."""
    half = out.shape[-1] // 2
    return out[..., :half], out[..., half:]


def log_prob(out: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """log pi(action) under the policy output ``out``, any leading axes. A float ``action``
    ``(..., A)`` is a diagonal Gaussian's sample (``out = [mean, log_std]``):
    sum over A of ``-((a - mu) / std)^2 / 2 - log_std - log(2 pi) / 2``, as
    ``torch.distributions.Normal(mu, std).log_prob(a).sum(-1)`` (SB3's
    ``sum_independent_dims``). An integer ``action`` ``(...)`` is a categorical's index
    (``out``: logits): its log-softmax."""
    if action.is_floating_point():
        mean, log_std = gaussian_split(out)
        return (-0.5 * ((action - mean) / log_std.exp()) ** 2 - log_std - 0.5 * LOG_2PI).sum(-1)
    return torch.log_softmax(out, dim=-1).gather(-1, action.unsqueeze(-1)).squeeze(-1)


def entropy(out: torch.Tensor, *, gaussian: bool) -> torch.Tensor:
    """The policy's entropy at each of ``out``'s rows: a diagonal Gaussian's, sum over A of
    ``1/2 + log(2 pi) / 2 + log_std`` (``Normal(mu, std).entropy().sum(-1)``), or a
    categorical's, ``-sum p log p``."""
    if gaussian:
        return (0.5 + 0.5 * LOG_2PI + gaussian_split(out)[1]).sum(-1)
    logp_all = torch.log_softmax(out, dim=-1)
    return -(logp_all.exp() * logp_all).sum(-1)


# the log-std clamp of Stable-Baselines3's SAC actor (sb3/common/policies.py: LOG_STD_MIN, LOG_STD_MAX)
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def squashed_gaussian(mean: torch.Tensor, log_std: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The action ``tanh(mean + exp(log_std) z)`` in (-1, 1) and its log-probability, summed
    over the last (action) axis."""
    u = mean + log_std.exp() * z
    gaussian = -0.5 * z.square() - log_std - 0.5 * LOG_2PI  # log N(u; mean, std), since (u - mean) / std = z
    jacobian = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (gaussian - jacobian).sum(dim=-1)


def clamped_log_std(raw: torch.Tensor) -> torch.Tensor:
    """A network's log-std output clamped to [LOG_STD_MIN, LOG_STD_MAX], as SB3's SAC actor does."""
    return raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
