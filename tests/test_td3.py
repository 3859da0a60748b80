"""TD3 (and DDPG by flags): updates against a plain single-run TD3 from the paper's equations
for every run in the stack, the delayed actor, batch invariance, and bit-identical resume."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

SMALL = ["agent=td3", "env=gym", "env.id=Pendulum-v1", "env.max_episode_steps=50", "agent.network.hidden=[16,16]",
         "agent.batch_size=8", "agent.learning_starts=20", "agent.action_noise=0.1", "runner.episodes=null"]


def small(*overrides, runs=3, steps=120):
    return build(make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", *overrides))


def runner_of(built, steps, callbacks=()):
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                  seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)


def plain_td3_steps(nets, batches, noises, *, gamma, tau, lr, delay, sigma, clip):
    """One run's SB3 TD3 gradient steps from the equations: ``nets`` = actor, critics and their targets."""
    actor, critics, actor_t, critics_t = nets
    opt_a, opt_q = torch.optim.Adam(actor.parameters(), lr=lr), torch.optim.Adam(critics.parameters(), lr=lr)
    for n, (b, z) in enumerate(zip(batches, noises), start=1):
        with torch.no_grad():
            next_a = (torch.tanh(actor_t(b["next_obs"])) + (z * sigma).clamp(-clip, clip)).clamp(-1, 1)
            y = b["reward"] + (1 - b["terminated"]) * gamma * critics_t(torch.cat([b["next_obs"], next_a], -1)).min(-1).values
        q = critics(torch.cat([b["obs"], b["action"]], -1))
        loss = sum(((q[:, i] - y) ** 2).mean() for i in range(q.shape[1]))
        opt_q.zero_grad()
        loss.backward()
        opt_q.step()
        if n % delay == 0:
            actor_loss = -critics(torch.cat([b["obs"], torch.tanh(actor(b["obs"]))], -1))[:, 0].mean()
            opt_a.zero_grad()
            actor_loss.backward()
            opt_a.step()
            with torch.no_grad():
                for target, online in ((critics_t, critics), (actor_t, actor)):
                    for p_t, p in zip(target.parameters(), online.parameters()):
                        p_t.mul_(1 - tau).add_(p, alpha=tau)


@pytest.mark.parametrize("flags", [(), ("agent.policy_delay=1", "agent.target_policy_noise=0", "agent.n_critics=1")],
                         ids=["td3", "ddpg"])
def test_updates_equal_a_plain_single_run_td3_for_every_run(flags):
    agent = small(*flags).agent
    cfg, R, B, O, A = agent.config, 3, 8, 3, 1
    g = torch.Generator().manual_seed(0)
    batches = [{"obs": torch.randn(R, B, O, generator=g), "action": torch.rand(R, B, A, generator=g) * 2 - 1,
                "reward": torch.randn(R, B, generator=g), "next_obs": torch.randn(R, B, O, generator=g),
                "terminated": (torch.rand(R, B, generator=g) < 0.3).float(), "discount": torch.full((R, B), cfg.gamma)}
               for _ in range(4)]
    nets = [(agent.actor, agent.actor_p), (agent.critics, agent.critic_p), (agent.actor, agent.actor_target_p),
            (agent.critics, agent.critic_target_p)]
    plain = [[copy.deepcopy(net.run_module(p, k)) for net, p in nets] for k in range(R)]
    stream = copy.deepcopy(agent._smooth_z)
    noises = [torch.as_tensor(stream.next(), dtype=torch.float32).reshape(R, B, A) for _ in batches]
    for b in batches:  # four steps: with policy_delay 2, the actor and targets move twice
        agent.update(b, np.ones(R, dtype=bool))
        agent.gradient_steps += 1
    for k in range(R):
        plain_td3_steps(plain[k], [{n: v[k] for n, v in b.items() if n != "discount"} for b in batches],
                        [z[k] for z in noises],
                        gamma=cfg.gamma, tau=cfg.tau, lr=cfg.lr, delay=cfg.policy_delay,
                        sigma=cfg.target_policy_noise, clip=cfg.target_noise_clip)
        for (net, flat), module in zip(nets, plain[k]):
            got = net.run_state_dict(flat, k)
            for key, want in module.state_dict().items():
                np.testing.assert_allclose(got[key].numpy(), want.numpy(), rtol=1e-5, atol=1e-6, err_msg=key)
    assert not torch.equal(agent.actor_target_p, agent.actor_p)  # the targets lag


def test_td3_is_batch_invariant_and_resumes_bit_for_bit(tmp_path):
    three = small()
    res3 = runner_of(three, 120).run()
    two = small("runner.seed=1", runs=2)
    res2 = runner_of(two, 120).run()
    np.testing.assert_array_equal(three.agent.actor_p[2].numpy(), two.agent.actor_p[1].numpy())
    np.testing.assert_array_equal(res3.returns_RE[2, : res2.episodes_R[1]], res2.returns_RE[1, : res2.episodes_R[1]])
    first = small(runs=2, steps=150)
    checkpoints = RecordedCheckpoints(tmp_path, every=1)
    reference = runner_of(first, 150, [checkpoints]).run()
    state = checkpoints.saved[1]
    assert 0 < state["agent"]["vector_steps"] < 150 and state["agent"]["gradient_steps"] > 0
    again = small(runs=2, steps=150)
    resumed = runner_of(again, 150)
    resumed.restore(state)
    np.testing.assert_array_equal(resumed.run().returns_RE, reference.returns_RE)
    for name in ("actor_p", "critic_p", "actor_target_p", "critic_target_p"):
        assert torch.equal(getattr(again.agent, name), getattr(first.agent, name)), name
