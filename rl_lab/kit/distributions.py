"""The policies' distributions, for R runs' batches at once (any leading axes): the
categorical (logits), the diagonal Gaussian of the policy-gradient agents (its network's
output ``[mean, log_std]``, or a state-independent log-std appended to the mean), and the
tanh-squashed Gaussian of SAC, and the state-dependent Gaussian of gSDE (plain or squashed).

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

**State-dependent exploration (gSDE).** Raffin, Kober and Stulp 2021 ("Smooth Exploration for
Robotic Reinforcement Learning", https://arxiv.org/abs/2005.05719), as Stable-Baselines3's
``StateDependentNoiseDistribution`` computes it with ``full_std=True``, ``use_expln=False``
and ``learn_features=True`` (SAC's actor): the policy's last hidden layer ``latent`` (L
features) gives the mean through a linear head, and the noise is ``latent @ M``, with an
exploration matrix ``M`` (L x A) of independent ``N(0, std^2)`` entries, ``std =
exp(log_std)`` a learned (L, A) parameter (initialised to ``log_std_init``). ``M`` is held for
several steps (redrawn every ``sde_sample_freq`` steps or at each rollout's start:
:class:`ExplorationMatrices`), so the exploration is a smooth function of the state. For a
fixed state, ``u = mean + latent @ M`` is Gaussian with per-action variance
``sum_l latent_l^2 std_la^2``; like SB3 the density is that of

    Normal(mean, sigma),   sigma = sqrt(latent^2 @ std^2 + 1e-6),

summed over the action axis, and the entropy is that Normal's. Squashed (SAC), ``a = tanh(u)``
takes the same Jacobian term as :func:`squashed_gaussian`, computed from ``u`` itself (SB3
recovers ``u`` as ``atanh(a)`` of the clipped action and adds 1e-6 inside ``log(1 - a^2)``; the
two agree wherever ``|u|`` is below about 7, tests/test_sde.py). ``M = std * eps`` with ``eps``
the caller's standard normals, so gradients reach ``log_std`` through ``M`` as through SB3's
``rsample``, and ``latent`` through both the noise and ``sigma``.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from rl_lab.agents.networks import MLP
from rl_lab.batched.heads import stacked_head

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


# ---------------------------------------------------------------- state-dependent exploration (gSDE)
SDE_EPSILON = 1e-6  # added to the variance (SB3's StateDependentNoiseDistribution epsilon)


def _squash_jacobian(u: torch.Tensor) -> torch.Tensor:
    return 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))  # log(1 - tanh(u)^2), without cancellation


def sde_std(latent: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """sigma = sqrt(latent^2 @ exp(log_std)^2 + 1e-6): ``latent`` ``(R, B, L)``, ``log_std`` ``(R, L, A)``
    -> ``(R, B, A)``, the per-action std of ``latent @ M`` for the state's features."""
    return (torch.bmm(latent.square(), log_std.exp().square()) + SDE_EPSILON).sqrt()


def sde_log_prob(mean: torch.Tensor, log_std: torch.Tensor, latent: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """log N(u; mean, sigma) summed over the action axis, ``(R, B)`` (SB3's ``log_prob`` without a squash)."""
    sigma = sde_std(latent, log_std)
    return (-0.5 * ((u - mean) / sigma).square() - sigma.log() - 0.5 * LOG_2PI).sum(dim=-1)


def sde_entropy(log_std: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
    """That Normal's entropy, sum over A of ``1/2 + log(2 pi) / 2 + log sigma``, ``(R, B)``."""
    return (0.5 + 0.5 * LOG_2PI + sde_std(latent, log_std).log()).sum(dim=-1)


def sde_noise(latent: torch.Tensor, matrices: torch.Tensor) -> torch.Tensor:
    """``latent @ M``: ``latent`` ``(R, B, L)`` with one matrix per run ``(R, L, A)`` (a minibatch
    shares its run's), or ``(R, E, L)`` with one per env ``(R, E, L, A)`` (acting) -> ``(..., A)``."""
    if matrices.ndim == 3:
        return torch.bmm(latent, matrices)
    return torch.matmul(latent.unsqueeze(-2), matrices).squeeze(-2)


def squashed_sde(mean: torch.Tensor, log_std: torch.Tensor, latent: torch.Tensor,
                 matrices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The action ``tanh(mean + latent @ M)`` and its log-probability ``(R, B)`` (SB3's squashed
    gSDE ``sample`` and ``log_prob``; ``M`` ``(R, L, A)``, shared by a run's batch)."""
    u = mean + sde_noise(latent, matrices)
    return torch.tanh(u), sde_log_prob(mean, log_std, latent, u) - _squash_jacobian(u).sum(dim=-1)


class LogStd(nn.Module):
    """gSDE's learned (L, A) log-std, initialised to ``init`` (``reset_parameters``: constant)."""

    def __init__(self, n_features: int, n_actions: int, init: float):
        super().__init__()
        self.init = init
        self.value = nn.Parameter(torch.full((n_features, n_actions), float(init)))

    def reset_parameters(self) -> None:
        with torch.no_grad():
            self.value.fill_(self.init)


class StateDependentActor(nn.Module):
    """SB3's gSDE actor on a policy network ``net`` with ``features(x) -> latent`` (L features)
    and a linear ``head`` (L -> A): ``forward(x)`` is ``(mean, latent, log_std)``, the mean
    clipped to [-clip_mean, clip_mean] (SB3's Hardtanh; 0: unclipped). rl-lab's MLP is such a
    network (SB3's ``latent_pi`` is its trunk, ``mu`` its head)."""

    def __init__(self, net: nn.Module, *, log_std_init: float, clip_mean: float = 2.0):
        super().__init__()
        if not (callable(getattr(net, "features", None)) and isinstance(getattr(net, "head", None), nn.Linear)):
            raise ValueError(f"agent.use_sde needs a policy network with a features(x) method and a linear head "
                             f"(rl-lab's MLP), got {type(net).__name__}")
        self.net = net
        self.log_std = LogStd(net.head.in_features, net.head.out_features, log_std_init)
        self.clip_mean = clip_mean
        self.latent_dim = net.head.in_features

    def _clip(self, mean: torch.Tensor) -> torch.Tensor:
        return F.hardtanh(mean, -self.clip_mean, self.clip_mean) if self.clip_mean > 0 else mean

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        latent = self.net.features(x)
        return self._clip(self.net.head(latent)), latent, self.log_std.value

    def stacked_forward(self, p: dict[str, Any], x_R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """R runs at once (rl_lab.batched.stacked): rl-lab's MLP as batched matmuls, another
        network through ``vmap``; ``log_std`` ``(R, L, A)`` (stored transposed: a view)."""
        if type(self.net) is not MLP:
            call = lambda params, x: torch.func.functional_call(self, params, (x,))  # noqa: E731
            return torch.vmap(call)({n: v.transpose(1, 2) if v.ndim == 3 else v for n, v in p.items()}, x_R)
        h = x_R
        for i in range(len(self.net.trunk)):
            h = self.net.act.forward(torch.baddbmm(p[f"net.trunk.{i}.bias"].unsqueeze(1), h, p[f"net.trunk.{i}.weight"]))
        mean = stacked_head(h, p["net.head.weight"], p["net.head.bias"])
        return self._clip(mean), h, p["log_std.value"].transpose(1, 2)


class ExplorationMatrices:
    """Each run's gSDE exploration matrices for acting, one per env: ``(R, E, L, A)``, ``std *
    eps`` at the std of the step they were drawn at, with ``eps`` from the runs' own normal
    streams (``streams.per_step = E L A``). :meth:`resample` draws every run's, so no run's
    draws depend on another's. The matrices are per-run state (the run axis first) and the
    stream's position nested state: both resume bit for bit."""

    def __init__(self, streams: Any, shape: tuple[int, int, int, int], device: torch.device | str = "cpu"):
        self.streams = streams
        self.matrices = torch.zeros(shape, device=device)

    def resample(self, log_std: torch.Tensor) -> None:
        """New matrices at ``log_std`` ``(R, L, A)``."""
        eps = torch.as_tensor(self.streams.next(), dtype=self.matrices.dtype, device=self.matrices.device)
        self.matrices.copy_(log_std.detach().exp().unsqueeze(1) * eps.reshape(self.matrices.shape))

    def noise(self, latent: torch.Tensor) -> torch.Tensor:
        """``latent @ M`` of each env: ``latent`` ``(R, E, L)`` -> ``(R, E, A)``."""
        return sde_noise(latent, self.matrices)
