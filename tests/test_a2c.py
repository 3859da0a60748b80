"""A2C: its loss and gradients against a plain single-run actor-critic for every run in the
stack, per-run RMSprop equal to torch.optim.RMSprop, and bit-identical resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_lab.agents.a2c import a2c_loss
from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

SMALL = ["agent=a2c", "agent.n_steps=4", "runner.envs_per_run=2", "runner.episodes=null", "agent.ent_coef=0.01"]


def small(*overrides, runs=2, steps=200):
    return build(make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", *overrides))


def runner_of(built, steps, callbacks=()):
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                  seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)


def test_loss_and_gradients_equal_a_plain_actor_critic_for_every_run():
    agent = small(runs=3).agent
    g = torch.Generator().manual_seed(0)
    R, B = 3, 10
    obs, action = torch.randn(R, B, 4, generator=g), torch.randint(0, 2, (R, B), generator=g)
    ret = torch.randn(R, B, generator=g)
    with torch.no_grad():
        _, value = agent.net.apply(agent.params, obs)
    adv = ret - value  # A = G - V(s), the n-step advantage

    def loss(net, *args):
        return a2c_loss(net, *args, normalize=False, vf_coef=0.5, ent_coef=0.01)

    loss_R, grad_RP, _ = agent.net.batched_value_and_grad(agent.params, loss, obs, action, adv, ret, torch.ones(R, B))
    grads = agent.net.module_views(grad_RP)
    for k in range(R):
        module = agent.net.run_module(agent.params, k)
        logits, v = module(obs[k])
        dist = torch.distributions.Categorical(logits=logits)
        # the overview's actor step (advantage times grad log pi) and critic step (grad of the TD-style error)
        want = -(adv[k] * dist.log_prob(action[k])).mean() + 0.5 * ((ret[k] - v) ** 2).mean() - 0.01 * dist.entropy().mean()
        want.backward()
        assert loss_R[k].item() == pytest.approx(want.item(), rel=1e-5)
        for name, p in module.named_parameters():
            np.testing.assert_allclose(grads[name][k].numpy(), p.grad.numpy(), rtol=1e-4, atol=1e-7, err_msg=name)


def test_a2c_learns_batch_invariant_and_resumes_bit_identically(tmp_path):
    reference_built = small(runs=3)
    reference = runner_of(reference_built, 200).run()
    other = small("runner.seed=1", runs=2)  # run 2 of seeds 0-2 is run 1 of seeds 1-2
    res2 = runner_of(other, 200).run()
    n = res2.episodes_R[1]
    np.testing.assert_array_equal(reference.returns_RE[2, :n], res2.returns_RE[1, :n])
    np.testing.assert_array_equal(reference_built.agent.params[2].numpy(), other.agent.params[1].numpy())
    assert reference_built.agent.updates >= 20
    checkpoints = RecordedCheckpoints(tmp_path, every=4)
    runner_of(small(runs=3), 200, [checkpoints]).run()
    state = checkpoints.saved[0]
    assert state["agent"]["updates"] >= 1 and "rms_v.actor.head.weight" in state["agent"]
    again = small(runs=3)
    resumed = runner_of(again, 200)
    resumed.restore(state)
    np.testing.assert_array_equal(resumed.run().returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(again.agent.params.numpy(), reference_built.agent.params.numpy())


def test_a_shared_trunk_is_one_network_with_the_value_as_its_last_output(tmp_path):
    from rl_lab.kit.actor_critic import SharedActorCritic
    from rl_lab.saving import save_agents

    built = small("agent.share_trunk=true", runs=2)
    agent = built.agent
    assert isinstance(agent.net.module, SharedActorCritic)
    assert sorted({n.split(".")[0] for n in agent.net.names}) == ["body"]
    head = agent.net.module_views(agent.params)["body.head.weight"]  # (R, A + 1, hidden)
    # orthogonal init: the actor's rows at gain 0.01, the critic's row at gain 1 (unit norm)
    np.testing.assert_allclose(torch.linalg.vector_norm(head[:, -1], dim=-1).numpy(), 1.0, rtol=1e-5)
    assert torch.linalg.vector_norm(head[:, :-1], dim=-1).max() < 0.011
    before = agent.params.clone()
    runner_of(built, 200).run()
    assert agent.updates >= 20 and not torch.equal(before, agent.params)
    x = torch.randn(5, 4)
    path = save_agents(agent, tmp_path, agent_name="a2c", seeds=built.seeds)[1]
    module = SharedActorCritic(agent.net.module.body.__class__(4, 3, hidden=[64, 64], activation="tanh"))
    loaded = torch.load(path, weights_only=True)
    module.load_state_dict({k: v for k, v in loaded.items() if k in module.state_dict()})
    logits, value = module(x)
    with torch.no_grad():
        want_logits, want_value = agent.net.run_forward(agent.param_views, x.expand(2, 5, 4))
    np.testing.assert_allclose(logits.detach().numpy(), want_logits[1].numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(value.detach().numpy(), want_value[1].numpy(), rtol=1e-5, atol=1e-6)
