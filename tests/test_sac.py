"""SAC and the kit it is built on: one update against a plain single-run SAC written from the
paper's equations for every run in the stack, the squashed Gaussian against torch's
distributions, the replay buffer, batch invariance, and bit-identical resume."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from rl_lab.experiment import build
from rl_lab.kit.distributions import squashed_gaussian
from rl_lab.kit.replay import ReplayBuffer
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

SMALL = ["agent=sac", "env=gym", "env.id=Pendulum-v1", "env.max_episode_steps=50", "agent.network.hidden=[16,16]",
         "agent.batch_size=8", "agent.learning_starts=20", "runner.episodes=null"]


def small(*overrides, runs=3, steps=120):
    cfg = make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", *overrides)
    return build(cfg)


def runner_of(built, steps, callbacks=()):
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                  seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)


def test_squashed_gaussian_log_prob_is_torchs_tanh_transformed_normal():
    g = torch.Generator().manual_seed(0)
    mean, log_std, z = torch.randn(3, 50, 2, generator=g), torch.rand(3, 50, 2, generator=g) - 1, torch.randn(3, 50, 2, generator=g)
    action, logp = squashed_gaussian(mean, log_std, z)
    dist = torch.distributions.TransformedDistribution(torch.distributions.Normal(mean, log_std.exp()),
                                                       [torch.distributions.TanhTransform()])
    assert (action.abs() < 1).all()
    torch.testing.assert_close(logp, dist.log_prob(action).sum(-1), rtol=1e-4, atol=1e-4)
    # far in the tails the stable form stays finite where 1 - tanh(u)^2 underflows to 0
    _, tail = squashed_gaussian(torch.full((1, 1), 30.0), torch.zeros(1, 1), torch.zeros(1, 1))
    assert torch.isfinite(tail).all() and tail.item() > 40


def plain_sac_step(actor, critics, target, log_alpha, b, z, *, gamma, tau, lr, target_entropy, policy=None):
    """One run's SB3 SAC gradient step, from the equations (torch.distributions for the policy;
    ``policy(actor, obs, noise) -> (action, logp)`` in place of the squashed diagonal Gaussian)."""
    def sample(obs, noise):
        if policy is not None:
            return policy(actor, obs, noise)
        mean, log_std = actor(obs).chunk(2, dim=-1)
        std = log_std.clamp(-20, 2).exp()
        u = mean + std * noise
        a = torch.tanh(u)
        logp = (torch.distributions.Normal(mean, std).log_prob(u)
                - torch.distributions.TanhTransform().log_abs_det_jacobian(u, a)).sum(-1)
        return a, logp

    optims = [torch.optim.Adam(m.parameters(), lr=lr) for m in (actor, critics)]
    alpha_opt = torch.optim.Adam([log_alpha], lr=lr)
    a_pi, logp = sample(b["obs"], z[0])
    alpha = log_alpha.detach().exp()
    alpha_loss = -(log_alpha * (logp + target_entropy).detach()).mean()
    with torch.no_grad():
        a2, logp2 = sample(b["next_obs"], z[1])
        q2 = target(torch.cat([b["next_obs"], a2], -1)).min(-1).values - alpha * logp2
        y = b["reward"] + (1 - b["terminated"]) * gamma * q2  # gamma: the one-step discount
    q = critics(torch.cat([b["obs"], b["action"]], -1))
    critic_loss = 0.5 * sum(((q[:, i] - y) ** 2).mean() for i in range(q.shape[1]))
    optims[1].zero_grad()
    critic_loss.backward()
    optims[1].step()
    actor_loss = (alpha * logp - critics(torch.cat([b["obs"], a_pi], -1)).min(-1).values).mean()
    optims[0].zero_grad()
    actor_loss.backward()
    optims[0].step()
    alpha_opt.zero_grad()
    alpha_loss.backward()
    alpha_opt.step()
    with torch.no_grad():
        for p_t, p in zip(target.parameters(), critics.parameters()):
            p_t.mul_(1 - tau).add_(p, alpha=tau)
    return critic_loss.item(), actor_loss.item()


def test_one_update_equals_a_plain_single_run_sac_for_every_run():
    agent = small().agent
    R, B, O, A = 3, 8, 3, 1
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.randn(R, B, O, generator=g), "action": torch.rand(R, B, A, generator=g) * 2 - 1,
             "reward": torch.randn(R, B, generator=g), "next_obs": torch.randn(R, B, O, generator=g),
             "terminated": (torch.rand(R, B, generator=g) < 0.3).float(), "discount": torch.full((R, B), 0.99)}
    agent.critic_p.add_(0.1 * torch.randn(agent.critic_p.shape, generator=g))  # targets apart from the critics
    before = {k: [copy.deepcopy(net.run_module(p, k)) for k in range(R)] for k, net, p in
              (("actor", agent.actor, agent.actor_p), ("critic", agent.critics, agent.critic_p),
               ("target", agent.critics, agent.target_p))}
    log_alpha = agent.log_alpha.clone()
    z = torch.as_tensor(copy.deepcopy(agent._update_z).next(), dtype=torch.float32).reshape(R, 2, B, A)  # the update's noise
    metrics = agent.update(batch, np.ones(R, dtype=bool))
    cfg = agent.config
    for k in range(R):
        actor, critics, target = before["actor"][k], before["critic"][k], before["target"][k]
        la = log_alpha[k].clone().requires_grad_(True)
        b = {name: v[k] for name, v in batch.items()}
        critic_loss, actor_loss = plain_sac_step(actor, critics, target, la, b, z[k], gamma=cfg.gamma, tau=cfg.tau,
                                                 lr=cfg.lr, target_entropy=-1.0)
        assert metrics["critic_loss"][k].item() == pytest.approx(critic_loss, rel=1e-5)
        assert metrics["actor_loss"][k].item() == pytest.approx(actor_loss, rel=1e-5, abs=1e-6)
        for name, module, flat, net in (("actor", actor, agent.actor_p, agent.actor),
                                        ("critic", critics, agent.critic_p, agent.critics),
                                        ("target", target, agent.target_p, agent.critics)):
            got = net.run_state_dict(flat, k)
            for key, want in module.state_dict().items():
                np.testing.assert_allclose(got[key].numpy(), want.numpy(), rtol=1e-5, atol=1e-6, err_msg=f"{name} {key}")
        assert agent.log_alpha[k].item() == pytest.approx(la.item(), abs=1e-7)


def test_a_run_that_does_not_learn_keeps_every_tensor():
    agent = small().agent
    before = [t.clone() for t in (agent.actor_p, agent.critic_p, agent.target_p, agent.log_alpha)]
    g = torch.Generator().manual_seed(1)
    batch = {"obs": torch.randn(3, 8, 3, generator=g), "action": torch.zeros(3, 8, 1), "reward": torch.ones(3, 8),
             "next_obs": torch.randn(3, 8, 3, generator=g), "terminated": torch.zeros(3, 8), "discount": torch.full((3, 8), 0.99)}
    agent.update(batch, np.array([True, False, True]))
    for old, new in zip(before, (agent.actor_p, agent.critic_p, agent.target_p, agent.log_alpha)):
        assert torch.equal(old[1], new[1])
        assert not torch.equal(old[0], new[0])


def test_replay_takes_any_action_shape_and_samples_each_runs_own():
    buf = ReplayBuffer(num_runs=2, capacity=5, obs_shape=(2, 2), action_shape=(3, 2), action_dtype=np.float64)
    for t in range(7):
        obs = np.full((2, 2, 2), t, np.float32) + np.arange(2)[:, None, None] * 100
        buf.add(np.array([True, t < 3]), obs, np.full((2, 3, 2), t), np.full(2, t), obs + 1, np.array([t == 6, False]))
    assert buf.size_R.tolist() == [5, 3] and buf.pos_R.tolist() == [2, 3]
    assert sorted(buf.obs[0, :, 0, 0].tolist()) == [2, 3, 4, 5, 6]  # the ring kept the last five
    batch = buf.sample(np.array([[0.0, 0.999], [0.0, 0.999]]))
    assert batch["action"].shape == (2, 2, 3, 2) and batch["action"].dtype == np.float64
    assert batch["obs"][1, :, 0, 0].tolist() == [100.0, 102.0]  # run 1 draws from its own three
    assert batch["obs"][0, :, 0, 0].tolist() == [5.0, 4.0]  # slots 0 and 4 of run 0's overwritten ring
    again = ReplayBuffer(num_runs=2, capacity=5, obs_shape=(2, 2), action_shape=(3, 2), action_dtype=np.float64)
    again.load_state_dict(buf.state_dict())
    for name in ("obs", "action", "reward", "terminated"):
        np.testing.assert_array_equal(getattr(again, name), getattr(buf, name))


def test_sac_is_batch_invariant_and_reproducible():
    """Run 2 of seeds 0-2 is run 1 of seeds 1-2, warm-up, updates and all."""
    three = small()
    res3 = runner_of(three, 120).run()
    two = small("runner.seed=1", runs=2)
    res2 = runner_of(two, 120).run()
    assert three.agent.gradient_steps > 50
    np.testing.assert_array_equal(three.agent.actor_p[2].numpy(), two.agent.actor_p[1].numpy())
    np.testing.assert_array_equal(three.agent.log_alpha[2].numpy(), two.agent.log_alpha[1].numpy())
    n = res2.episodes_R[1]
    np.testing.assert_array_equal(res3.returns_RE[2, :n], res2.returns_RE[1, :n])
    again = small()
    runner_of(again, 120).run()
    assert torch.equal(again.agent.critic_p, three.agent.critic_p)


def test_sac_resumes_bit_for_bit(tmp_path):
    reference = small(runs=2, steps=150)
    ref = runner_of(reference, 150).run()
    first = small(runs=2, steps=150)
    checkpoints = RecordedCheckpoints(tmp_path, every=1)
    runner_of(first, 150, [checkpoints]).run()
    state = checkpoints.saved[1]
    assert 0 < state["agent"]["vector_steps"] < 150 and state["agent"]["gradient_steps"] > 0
    again = small(runs=2, steps=150)
    resumed = runner_of(again, 150)
    resumed.restore(state)
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, ref.returns_RE)
    for name in ("actor_p", "critic_p", "target_p", "log_alpha"):
        assert torch.equal(getattr(again.agent, name), getattr(reference.agent, name)), name


def test_n_step_returns_by_hand_stop_at_episode_ends_and_the_newest_transition():
    """One run's ring of 6: rewards 1..6 at slots 0..5, written 8 times (slots 0 and 1 hold the
    7th and 8th); an episode truncated after the 3rd transition and terminated after the 5th."""
    buf = ReplayBuffer(num_runs=1, capacity=6, obs_shape=(1,))
    term = {5: True}
    trunc = {3: True}
    for t in range(1, 9):  # transition t: reward t, next_obs t
        o = np.array([[float(t)]], np.float32)
        buf.add(np.array([True]), o - 1, np.zeros(1), np.array([float(t)]), o, np.array([term.get(t, False)]),
                np.array([term.get(t, False) or trunc.get(t, False)]))
    g = 0.9
    # the slots of transitions 3, 4, 5, 6, 7, 8 are 2, 3, 4, 5, 0, 1
    got = buf.gather(np.array([[2, 3, 4, 5, 0, 1]]), n_step=3, gamma=g)
    want_reward = [3.0, 4 + g * 5, 5.0, 6 + g * 7 + g * g * 8, 7 + g * 8, 8.0]
    np.testing.assert_allclose(got["reward"][0], want_reward, rtol=1e-6)
    # 3: truncated, bootstraps from its own next state; 4: stops at the termination of 5; 6: three
    # steps to 8; 7 and 8: cut at the newest transition
    assert got["next_obs"][0, :, 0].tolist() == [3.0, 5.0, 5.0, 8.0, 8.0, 8.0]
    assert got["terminated"][0].tolist() == [False, True, True, False, False, False]
    np.testing.assert_allclose(got["discount"][0], [g, g**2, g, g**3, g**2, g], rtol=1e-6)
    one = buf.gather(np.array([[2, 3]]), n_step=1, gamma=g)
    assert one["reward"][0].tolist() == [3.0, 4.0] and np.allclose(one["discount"], g)


def test_sac_trains_on_n_step_targets():
    """agent.n_step reaches the critics' targets: the same seeds learn other weights than one-step."""
    three, one = small("agent.n_step=3", runs=2, steps=100), small(runs=2, steps=100)
    for built in (three, one):
        assert runner_of(built, 100).run().env_steps == 200
    assert three.agent.gradient_steps > 50 and np.isfinite(three.agent.metrics["critic_loss"]).all()
    assert not torch.equal(three.agent.critic_p, one.agent.critic_p)


def test_dpoac_sac_preset_pushes_with_a_continuous_force_in_newtons(tmp_path):
    """experiment=dpoac_sac: SAC on the DPOAC double pendulum with a force in [-30, 30] N; the policy's
    [-1, 1] actions reach the env on that scale, and a shrunk run trains and is evaluated."""
    cfg = make_cfg("experiment=dpoac_sac")
    assert (cfg.env.name, cfg.env.force_levels, cfg.agent.name, cfg.runner.runs, cfg.runner.steps) == (
        "dpoac", None, "sac", 20, 100_000)
    assert cfg.agent.buffer_size >= cfg.runner.steps and cfg.agent.learning_starts == 1000
    assert list(cfg.agent.network["hidden"]) == [64, 64] and cfg.agent.critic_network is None  # dpoac_ppo's size
    from rl_lab.experiment import run_experiment

    agent = build(make_cfg("experiment=dpoac_sac", "runner.runs=2", "agent.network.hidden=[8]")).agent
    np.testing.assert_allclose(agent.to_env(np.array([[-1.0], [0.0], [1.0]])).ravel(), [-30.0, 0.0, 30.0])
    small = make_cfg("experiment=dpoac_sac", "runner.runs=2", "runner.steps=80", "agent.learning_starts=40",
                     "agent.batch_size=8", "agent.network.hidden=[8]", "runner.eval_episodes=2", "env.max_steps=40",
                     "tracking.enabled=false", "runner.progress=none")
    report = run_experiment(small, output_dir=tmp_path, resolved={})
    assert report.result.env_steps == 160 and report.eval_result.returns_RE.shape == (2, 2)
