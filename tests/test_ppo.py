"""PPO: its loss and gradients against a plain single-run implementation for every run in
the stack, batch invariance with several envs per run, and bit-identical resume mid-rollout."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from rl_lab.kit.actor_critic import ActorCritic
from rl_lab.agents.ppo import ppo_loss
from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, copied_store, make_cfg

SMALL = ["agent=ppo", "agent.n_steps=16", "agent.batch_size=32", "agent.n_epochs=2", "runner.envs_per_run=2",
         "runner.episodes=null", "agent.ent_coef=0.01", "agent.clip_range_vf=0.3"]


def small(*overrides, runs=3, steps=400):
    cfg = make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", *overrides)
    return cfg, build(cfg)


def runner_of(built, steps, callbacks=()):
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                  seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)


def plain_ppo_loss(module: ActorCritic, obs, action, logp_old, adv, ret, value_old, clip, vf_clip, ent_coef):
    """CleanRL's / SB3's PPO loss for one run, every cell a transition."""
    logits, value = module(obs)
    dist = torch.distributions.Categorical(logits=logits)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = (dist.log_prob(action) - logp_old).exp()
    policy = torch.max(-adv * ratio, -adv * ratio.clamp(1 - clip, 1 + clip)).mean()
    value = value_old + (value - value_old).clamp(-vf_clip, vf_clip)
    return policy + 0.5 * ((ret - value) ** 2).mean() - ent_coef * dist.entropy().mean()


def test_loss_and_gradients_equal_a_plain_single_run_ppo_for_every_run():
    _, built = small()
    agent, R, B = built.agent, 3, 32
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(R, B, 4, generator=g)
    action = torch.randint(0, 2, (R, B), generator=g)
    logp_old = -torch.rand(R, B, generator=g)
    adv, ret, value_old = torch.randn(R, B, generator=g), torch.randn(R, B, generator=g), torch.randn(R, B, generator=g)
    w, clip = torch.ones(R, B), torch.full((R,), 0.2)

    def loss(net, *args):
        return ppo_loss(net, *args, normalize=True, clip_vf=0.3, vf_coef=0.5, ent_coef=0.01)

    # the path training takes: all runs in one batched computation, autograd of the summed losses
    loss_R, grad_RP, _ = agent.net.batched_value_and_grad(agent.params, loss, obs, action, logp_old, adv, ret,
                                                          value_old, w, clip)
    grads = agent.net.module_views(grad_RP)
    for k in range(R):
        module = agent.net.run_module(agent.params, k)  # a plain ActorCritic holding run k's weights
        want = plain_ppo_loss(module, obs[k], action[k], logp_old[k], adv[k], ret[k], value_old[k], 0.2, 0.3, 0.01)
        want.backward()
        assert loss_R[k].item() == pytest.approx(want.item(), rel=1e-5)
        for name, p in module.named_parameters():
            np.testing.assert_allclose(grads[name][k].numpy(), p.grad.numpy(), rtol=1e-4, atol=1e-6, err_msg=name)


def test_padding_cells_carry_no_weight():
    _, built = small()
    agent = built.agent
    g = torch.Generator().manual_seed(1)
    args = [torch.randn(1, 8, 4, generator=g), torch.randint(0, 2, (1, 8), generator=g), -torch.rand(1, 8, generator=g),
            torch.randn(1, 8, generator=g), torch.randn(1, 8, generator=g), torch.randn(1, 8, generator=g)]
    w = torch.tensor([[1.0] * 5 + [0.0] * 3])
    padded = [torch.cat([a, torch.randn_like(a) if a.is_floating_point() else a], dim=1) for a in args]
    net = lambda x: agent.net.apply(agent.params[:1], x.unsqueeze(0))  # noqa: E731
    one = lambda x: tuple(t[0] for t in net(x))  # noqa: E731
    kw = dict(normalize=True, clip_vf=None, vf_coef=0.5, ent_coef=0.0)
    real = ppo_loss(one, *(a[0, :5] for a in args), torch.ones(5), torch.tensor(0.2), **kw)
    with_padding = ppo_loss(one, *(a[0, :8] for a in args), w[0], torch.tensor(0.2), **kw)
    assert with_padding.item() == pytest.approx(real.item(), rel=1e-6)
    assert padded  # built for the shapes above


def test_ppo_learns_batch_invariant_and_reproducible():
    _, batch = small("runner.seed=0")
    res3 = runner_of(batch, 400).run()
    # run 2 of seeds 0-2 is run 1 of seeds 1-2 (a batch of one run can take other kernels,
    # which round the last bit differently, so the comparison is between batches of two and more)
    _, other = small("runner.seed=1", runs=2)
    res2 = runner_of(other, 400).run()
    n = res2.episodes_R[1]
    np.testing.assert_array_equal(res3.returns_RE[2, :n], res2.returns_RE[1, :n])
    np.testing.assert_array_equal(batch.agent.params[2].numpy(), other.agent.params[1].numpy())
    # one update per full rollout of 16 vector steps (autoreset steps are cells of weight 0)
    assert batch.agent.updates == res3.vector_steps // 16 >= 400 // (16 * 2)
    assert np.isnan(res3.epsilon_RE[:, :3]).all()  # no schedule's epsilon for a policy agent


def test_resume_mid_rollout_is_bit_identical(tmp_path):
    _, ref = small(runs=2, steps=200)
    reference = runner_of(ref, 200).run()
    _, first = small(runs=2, steps=200)
    checkpoints = RecordedCheckpoints(tmp_path, every=5)
    runner_of(first, 200, [checkpoints]).run()
    state = checkpoints.saved[0]
    assert state["agent"]["updates"] >= 1 and state["agent"]["rollout_pos"] != 0  # inside a later rollout
    _, again = small(runs=2, steps=200)
    resumed = runner_of(again, 200)
    resumed.restore(state)
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(again.agent.params.numpy(), ref.agent.params.numpy())


def test_a_run_saved_loads_into_a_plain_actor_critic(tmp_path):
    from rl_lab.saving import save_agents

    _, built = small(runs=2, steps=40)
    runner_of(built, 40).run()  # one update (16 vector steps x 2 envs)
    assert built.agent.updates >= 1
    paths = save_agents(built.agent, tmp_path, agent_name="ppo", seeds=built.seeds)
    loaded = torch.load(paths[1], weights_only=True)
    module = copy.deepcopy(built.agent.net.module)
    names = set(module.state_dict())
    assert names <= set(loaded)  # run k's file is an ActorCritic state_dict plus extras (Adam, counters)
    module.load_state_dict({k: v for k, v in loaded.items() if k in names})
    assert isinstance(module, ActorCritic)
    x = torch.randn(5, 4)
    logits, _ = module(x)
    stacked, _ = built.agent.net.apply(built.agent.params, x.expand(2, 5, 4))
    np.testing.assert_allclose(logits.detach().numpy(), stacked[1].numpy(), rtol=1e-5, atol=1e-7)


@pytest.mark.slow  # a PPO experiment through the CLI: make e2e
def test_the_cli_says_the_schedule_is_not_used_and_runs_one_torch_thread(tmp_path):
    from tests.conftest import rl_lab_cli
    from tests.test_sweeps import parents_and_children

    uri = copied_store(tmp_path / "m.db")
    common = ("agent=ppo", "runner.runs=2", "runner.steps=64", "runner.episodes=null", "agent.n_steps=8",
              "agent.batch_size=8", "runner.eval_episodes=2", f"tracking.uri={uri}", "runner.progress=none")
    proc = rl_lab_cli(*common, f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "schedule=linear: not used (ppo explores through its policy" in proc.stdout
    assert "2 runs x 64 env steps" in proc.stdout
    # the policy agents' max_threads caps the default (all cores); runner.threads overrides it
    proc = rl_lab_cli(*common, "runner.threads=3", f"hydra.run.dir={tmp_path / 'run3'}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    _, parents, _ = parents_and_children(uri)
    assert sorted(p.data.tags["rl_lab.threads"] for p in parents) == ["1", "3"]


def test_target_kl_stops_each_runs_update_on_its_own():
    """A tiny target_kl ends every run's updates early (SB3's rule) and changes the weights; a
    huge one never triggers and changes nothing; a run's stops do not depend on its neighbours."""
    _, base = small(runs=3, steps=200)
    runner_of(base, 200).run()
    _, huge = small("agent.target_kl=1000", runs=3, steps=200)
    runner_of(huge, 200).run()
    np.testing.assert_array_equal(huge.agent.params.numpy(), base.agent.params.numpy())
    assert (huge.agent.kl_stops_R == 0).all()
    _, tiny = small("agent.target_kl=1e-6", runs=3, steps=200)
    runner_of(tiny, 200).run()
    assert (tiny.agent.kl_stops_R >= 1).all() and (tiny.agent.kl_stops_R <= tiny.agent.updates).all()
    assert not np.array_equal(tiny.agent.params.numpy(), base.agent.params.numpy())
    _, pair = small("agent.target_kl=1e-6", "runner.seed=1", runs=2, steps=200)
    runner_of(pair, 200).run()  # run 1 of seeds 1-2 is run 2 of seeds 0-2
    assert pair.agent.kl_stops_R[1] == tiny.agent.kl_stops_R[2]
    np.testing.assert_array_equal(pair.agent.params[1].numpy(), tiny.agent.params[2].numpy())
