"""gSDE, state-dependent exploration (Raffin et al. 2021), on the kit and in SAC: the batched
distribution against a plain single-run one written from the equations and against
Stable-Baselines3's ``StateDependentNoiseDistribution``; the actor's batched forward; one SAC
update with ``agent.use_sde`` against a plain single-run step for every run; reproducibility,
batch invariance and bit-identical resume."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rl_lab.agents.base import per_run_entries
from rl_lab.agents.networks import MLP, QNetwork
from rl_lab.kit.distributions import (StateDependentActor, sde_entropy, sde_log_prob, sde_noise, sde_std,
                                      squashed_sde)
from tests.conftest import RecordedCheckpoints
from tests.test_sac import plain_sac_step, runner_of, small

SDE = ["agent.use_sde=true", "agent.log_std_init=-1.5"]
R, B, L, A = 3, 6, 5, 2


def draws(dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    mean = (0.5 * torch.randn(R, B, A, generator=g, dtype=dtype)).clamp(-1, 1)
    latent = torch.relu(torch.randn(R, B, L, generator=g, dtype=dtype))
    log_std = torch.rand(R, L, A, generator=g, dtype=dtype) * 2 - 3  # |u| stays below ~2.5
    eps = torch.randn(R, L, A, generator=g, dtype=dtype)
    return mean, latent, log_std, eps


def plain_sde(mean, latent, log_std, eps):
    """One run's (2-d tensors) gSDE sample and log-probabilities from the equations: M = std eps,
    u = mean + latent M, sigma^2 = latent^2 std^2 + 1e-6, tanh's Jacobian by torch's TanhTransform."""
    std = log_std.exp()
    u = mean + latent @ (std * eps)
    normal = torch.distributions.Normal(mean, (latent.square() @ std.square() + 1e-6).sqrt())
    a = torch.tanh(u)
    squashed = normal.log_prob(u).sum(-1) - torch.distributions.TanhTransform().log_abs_det_jacobian(u, a).sum(-1)
    return u, a, normal.log_prob(u).sum(-1), squashed, normal.entropy().sum(-1)


def test_state_dependent_gaussian_equals_a_plain_single_run_one_for_every_run():
    leaves = [t.requires_grad_(True) for t in draws()[:3]]
    mean, latent, log_std = leaves
    eps = draws()[3]
    M = log_std.exp() * eps
    a, logp = squashed_sde(mean, log_std, latent, M)
    u = mean + sde_noise(latent, M)
    unsquashed, entropy = sde_log_prob(mean, log_std, latent, u), sde_entropy(log_std, latent)
    grads = torch.autograd.grad(logp.sum(), leaves)
    for k in range(R):
        one = [t[k].detach().clone().requires_grad_(True) for t in leaves]
        u_k, a_k, logp_k, squashed_k, entropy_k = plain_sde(*one, eps[k])
        torch.testing.assert_close(a[k], a_k, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(logp[k], squashed_k, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(unsquashed[k], logp_k, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(entropy[k], entropy_k, rtol=1e-5, atol=1e-5)
        for got, want in zip(grads, torch.autograd.grad(squashed_k.sum(), one)):
            torch.testing.assert_close(got[k], want, rtol=1e-4, atol=1e-5)
    # one matrix per env (acting): env e's noise is latent_e @ M_e
    M_E = torch.randn(R, B, L, A)
    np.testing.assert_allclose(sde_noise(latent.detach(), M_E)[1, 4].numpy(),
                               (latent[1, 4].detach() @ M_E[1, 4]).numpy(), rtol=1e-6)


def test_state_dependent_gaussian_is_sb3s_on_the_same_latent_weights_and_matrix():
    distributions = pytest.importorskip("stable_baselines3.common.distributions")
    mean, latent, log_std, eps = draws(torch.float64, seed=1)
    M = log_std.exp() * eps
    a, logp = squashed_sde(mean, log_std, latent, M)
    u = mean + sde_noise(latent, M)
    for k in range(R):
        for squash in (True, False):
            dist = distributions.StateDependentNoiseDistribution(A, full_std=True, use_expln=False,
                                                                 squash_output=squash, learn_features=True)
            dist.latent_sde_dim = L
            dist.proba_distribution(mean[k], log_std[k], latent[k])
            dist.exploration_mat, dist.exploration_matrices = M[k], M[k].unsqueeze(0)  # one for the batch
            sample = dist.sample()
            torch.testing.assert_close(dist.distribution.stddev, sde_std(latent, log_std)[k], rtol=1e-12, atol=0)
            if squash:  # SB3 adds 1e-6 inside log(1 - a^2) and inverts tanh: close, not equal
                torch.testing.assert_close(sample, a[k], rtol=1e-12, atol=1e-12)
                torch.testing.assert_close(dist.log_prob(sample), logp[k], rtol=1e-4, atol=1e-4)
            else:
                torch.testing.assert_close(sample, u[k], rtol=1e-12, atol=1e-12)
                torch.testing.assert_close(dist.log_prob(sample), sde_log_prob(mean, log_std, latent, u)[k])
                torch.testing.assert_close(dist.entropy(), sde_entropy(log_std, latent)[k])
    # one matrix per env, as SB3 acts in n_envs envs (its exploration_matrices, one per row)
    M_E = torch.randn(R, B, L, A, dtype=torch.float64)
    dist.exploration_matrices = M_E[1]
    torch.testing.assert_close(dist.get_noise(latent[1]), sde_noise(latent, M_E)[1])


@pytest.mark.parametrize("network", [MLP, QNetwork])
def test_the_actors_batched_forward_is_each_runs_module(network):
    """rl-lab's MLP takes the batched-matmul path, another network vmap; both are the module per run."""
    actor = StateDependentActor(network(3, A, hidden=[8, L], activation="relu"), log_std_init=-2.0, clip_mean=0.5)
    stack = type(small().agent.actor)(module=actor, num_runs=R)  # the stack class SAC's actor uses
    flat = stack.init_flat([np.random.default_rng(s) for s in range(R)])
    x = torch.randn(R, B, 3, generator=torch.Generator().manual_seed(0))
    mean, latent, log_std = stack.run_forward(stack.views(flat), x)
    assert mean.abs().max() <= 0.5 and (log_std == -2.0).all() and log_std.shape == (R, L, A)
    for k in range(R):
        module = stack.run_module(flat, k)
        assert module.log_std.value.shape == (L, A)  # SB3's (features, actions) layout
        for got, want in zip((mean, latent, log_std), module(x[k])):
            torch.testing.assert_close(got[k], want, rtol=1e-6, atol=1e-7)


def plain_sde_policy(actor, obs, eps):
    """One run's gSDE actor as SB3's: latent_pi, mu clipped by Hardtanh(-2, 2), log_std (L, A)."""
    latent = actor.net.features(obs)
    mean = F.hardtanh(actor.net.head(latent), -2.0, 2.0)
    _, a, _, logp, _ = plain_sde(mean, latent, actor.log_std.value, eps)
    return a, logp


def test_one_sde_update_equals_a_plain_single_run_sac_for_every_run():
    agent = small(*SDE, "agent.ent_coef=auto").agent
    O, Bt, L16 = 3, 8, 16
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.randn(R, Bt, O, generator=g), "action": torch.rand(R, Bt, 1, generator=g) * 2 - 1,
             "reward": torch.randn(R, Bt, generator=g), "next_obs": torch.randn(R, Bt, O, generator=g),
             "terminated": (torch.rand(R, Bt, generator=g) < 0.3).float(), "discount": torch.full((R, Bt), 0.99)}
    agent.critic_p.add_(0.1 * torch.randn(agent.critic_p.shape, generator=g))
    before = {k: [copy.deepcopy(net.run_module(p, k)) for k in range(R)] for k, net, p in
              (("actor", agent.actor, agent.actor_p), ("critic", agent.critics, agent.critic_p),
               ("target", agent.critics, agent.target_p))}
    log_alpha = agent.log_alpha.clone()
    eps = torch.as_tensor(copy.deepcopy(agent._update_z).next(), dtype=torch.float32).reshape(R, L16, 1)
    metrics = agent.update(batch, np.ones(R, dtype=bool))
    cfg = agent.config
    for k in range(R):
        actor, critics, target = before["actor"][k], before["critic"][k], before["target"][k]
        la = log_alpha[k].clone().requires_grad_(True)
        critic_loss, actor_loss = plain_sac_step(actor, critics, target, la, {n: v[k] for n, v in batch.items()},
                                                 (eps[k], eps[k]), gamma=cfg.gamma, tau=cfg.tau, lr=cfg.lr,
                                                 target_entropy=-1.0, policy=plain_sde_policy)
        assert metrics["critic_loss"][k].item() == pytest.approx(critic_loss, rel=1e-5)
        assert metrics["actor_loss"][k].item() == pytest.approx(actor_loss, rel=1e-5, abs=1e-6)
        got = agent.actor.run_state_dict(agent.actor_p, k)
        for key, want in actor.state_dict().items():  # log_std.value included: it learned through M and sigma
            np.testing.assert_allclose(got[key].numpy(), want.numpy(), rtol=1e-5, atol=1e-6, err_msg=key)
        assert agent.log_alpha[k].item() == pytest.approx(la.item(), abs=1e-7)
    assert (agent.actor.run_module(agent.actor_p, 0).log_std.value != -1.5).any()  # stepped from log_std_init


def test_sde_sac_is_batch_invariant_reproducible_and_redraws_on_time():
    """Run 2 of seeds 0-2 is run 1 of seeds 1-2, matrices and all; the greedy action ignores them."""
    over = (*SDE, "agent.ent_coef=0.1", "agent.train_freq=10", "agent.gradient_steps=10", "agent.sde_sample_freq=4")
    three = small(*over)
    res3 = runner_of(three, 120).run()
    two = small(*over, "runner.seed=1", runs=2)
    res2 = runner_of(two, 120).run()
    assert three.agent.gradient_steps == 120
    for name in ("actor_p", "critic_p", "log_alpha"):
        np.testing.assert_array_equal(getattr(three.agent, name)[2].numpy(), getattr(two.agent, name)[1].numpy())
    np.testing.assert_array_equal(three.agent._act_z.matrices[2].numpy(), two.agent._act_z.matrices[1].numpy())
    n = res2.episodes_R[1]
    np.testing.assert_array_equal(res3.returns_RE[2, :n], res2.returns_RE[1, :n])
    again = small(*over)
    runner_of(again, 120).run()
    assert torch.equal(again.agent.critic_p, three.agent.critic_p)
    agent = three.agent
    obs = torch.randn(3, 1, 3)
    before = agent.greedy_action(obs)
    agent._act_z.resample(agent.actor.run_forward(agent.views["actor"], obs)[2])
    assert torch.equal(agent.greedy_action(obs), before)


@pytest.mark.parametrize("freq,steps", [(-1, {0}), (4, {0, 4, 8})])
def test_the_acting_matrices_are_redrawn_each_round_and_every_sde_sample_freq_steps(freq, steps):
    """SB3's collect_rollouts: reset_noise at each rollout's start (a round of train_freq steps
    here) and, with sde_sample_freq > 0, every that many steps of the rollout."""
    built = small(*SDE, "agent.ent_coef=0.1", "agent.train_freq=10", f"agent.sde_sample_freq={freq}", runs=2, steps=40)
    agent, at = built.agent, []
    resample = agent._act_z.resample
    agent._act_z.resample = lambda log_std: (at.append(agent.vector_steps), resample(log_std))
    runner_of(built, 40).run()
    assert at == [t for t in range(40) if t % 10 in steps]


def test_sde_state_is_per_run_and_resumes_bit_for_bit(tmp_path):
    over = (*SDE, "agent.ent_coef=0.1", "agent.train_freq=8", "agent.gradient_steps=8")
    reference = small(*over, runs=2, steps=150)
    ref = runner_of(reference, 150).run()
    first = small(*over, runs=2, steps=150)
    checkpoints = RecordedCheckpoints(tmp_path, every=1)
    runner_of(first, 150, [checkpoints]).run()
    state = checkpoints.saved[1]
    assert 0 < state["agent"]["vector_steps"] < 150 and state["agent"]["vector_steps"] % 8
    assert "exploration_matrices" in per_run_entries(reference.agent.state_dict(), 2)
    again = small(*over, runs=2, steps=150)
    resumed = runner_of(again, 150)
    resumed.restore(state)
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, ref.returns_RE)
    for name in ("actor_p", "critic_p", "target_p"):
        assert torch.equal(getattr(again.agent, name), getattr(reference.agent, name)), name
    assert torch.equal(again.agent._act_z.matrices, reference.agent._act_z.matrices)
