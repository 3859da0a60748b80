"""REINFORCE: its loss and gradients against a plain single-run Monte-Carlo policy gradient for
every run in the stack, hand-computed returns of episodes that cross rollouts (the carry-over),
reproducibility, bit-identical resume mid-episode mid-rollout, and both baselines."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_lab.agents.base import Transitions
from rl_lab.agents.reinforce import episode_cells, reinforce_loss
from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

SMALL = ["agent=reinforce", "agent.n_steps=16", "runner.envs_per_run=2", "runner.episodes=null", "agent.ent_coef=0.01"]


def small(*overrides, runs=2, steps=300):
    return build(make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", *overrides))


def runner_of(built, steps, callbacks=()):
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=None, steps=steps,
                  seeds=built.seeds, env_seeds=built.env_seeds, callbacks=callbacks)


def feed(agent, obs_RTO, action_RT, reward_RT, term_RT, trunc_RT, mask_RT):
    """Hands the agent R runs' steps (one env per run) as the runner does, recording every
    update's packed batch."""
    batches = []
    batch = agent.batch
    agent.batch = lambda: batches.append(batch()) or batches[-1]
    for t in range(reward_RT.shape[1]):
        agent.learn(Transitions(obs_RTO[:, t], action_RT[:, t], reward_RT[:, t], obs_RTO[:, t], term_RT[:, t],
                                trunc_RT[:, t], mask_RT[:, t]))
    return batches


def episodes_fixture(R=2, T=8, seed=0):
    """Two runs, 8 steps, rollouts of 4. Run 0: an episode over steps 0-5 (terminated at 5, so
    it spans both rollouts), the autoreset step 6, a new episode from step 7 (still open).
    Run 1: an episode over 0-2 truncated by the time limit, autoreset at 3, an episode over
    4-7 truncated at 7. Rewards: run 0 1, 2, ..., 8; run 1 1 then 2."""
    g = np.random.default_rng(seed)
    obs = g.normal(size=(R, T, 4)).astype(np.float32)
    action = g.integers(0, 2, size=(R, T))
    reward = np.array([np.arange(1.0, 9.0), [1.0, 1, 1, 0, 2, 2, 2, 2]])
    term, trunc, mask = np.zeros((R, T), bool), np.zeros((R, T), bool), np.ones((R, T), bool)
    term[0, 5] = True
    mask[0, 6] = False
    trunc[1, 2] = trunc[1, 7] = True
    mask[1, 3] = False
    return obs, action, reward, term, trunc, mask


def test_returns_of_episodes_across_rollouts_are_whole_monte_carlo_returns():
    agent = small("agent.n_steps=4", "runner.envs_per_run=1", "agent.gamma=0.5").agent
    fx = episodes_fixture()
    obs, action = fx[:2]
    batches = feed(agent, *fx)
    assert len(batches) == 2
    (first, carry1), (second, carry2) = batches
    # rollout 1: run 0's episode is open (all 4 cells carried, nothing learned), run 1's truncated
    # episode is learned: G = 1 + 0.5 G' with the sum stopped at the truncation (no bootstrap)
    np.testing.assert_array_equal(first["w"][:, :3].numpy(), [[0, 0, 0], [1, 1, 1]])
    assert not first["w"][:, 3:].any()  # the packed batch is padded with weight 0
    np.testing.assert_allclose(first["ret"][1, :3].numpy(), [1.75, 1.5, 1.0])
    np.testing.assert_array_equal(carry1["valid"][:, :, 0], [[True] * 4, [False] * 4])
    np.testing.assert_array_equal(carry1["obs"][0, :, 0], obs[0, :4])
    # rollout 2: run 0's episode, steps 0-5 with rewards 1..6: G_t = sum_k 0.5^(k-t) r_k
    want0 = [sum(0.5 ** (k - t) * (k + 1) for k in range(t, 6)) for t in range(6)]
    assert want0 == [3.75, 5.5, 7.0, 8.0, 8.0, 6.0]
    np.testing.assert_allclose(second["ret"][0, :6].numpy(), want0)
    np.testing.assert_array_equal(second["w"][:, :6].numpy(), [[1] * 6, [1] * 4 + [0] * 2])
    assert not second["w"][:, 6:].any()
    np.testing.assert_allclose(second["ret"][1, :4].numpy(), [3.75, 3.5, 3.0, 2.0])
    np.testing.assert_array_equal(second["obs"][0, :6].numpy(), obs[0, :6])  # the carried cells came back intact
    np.testing.assert_array_equal(second["action"][0, :6].numpy(), action[0, :6])
    np.testing.assert_array_equal(second["obs"][1, :4].numpy(), obs[1, 4:])
    # run 0's new episode (step 7) is carried on; run 1 has nothing open
    np.testing.assert_array_equal(carry2["valid"][:, :, 0], [[True], [False]])
    np.testing.assert_array_equal(carry2["obs"][0, 0, 0], obs[0, 7])
    assert carry2["reward"][0, 0, 0] == 8.0


def plain_reinforce(module, episodes, gamma, *, baseline, normalize, vf_coef, ent_coef):
    """The overview's REINFORCE for one run, in plain torch: G_t = sum_k gamma^(k-t) R_(k+1)
    over each whole episode, loss -mean (G_t - b(s_t)) log pi(a_t|s_t) (+ the critic's MSE
    to G) - ent_coef mean H."""
    obs = torch.cat([torch.as_tensor(o) for o, _, _ in episodes])
    action = torch.cat([torch.as_tensor(a) for _, a, _ in episodes])
    G = torch.tensor([sum(gamma ** (k - t) * r[k] for k in range(t, len(r))) for _, _, r in episodes
                      for t in range(len(r))], dtype=torch.float32)
    logits, value = module(obs)
    dist = torch.distributions.Categorical(logits=logits)
    psi = G - value.detach() if baseline else G
    if normalize:
        psi = (psi - psi.mean()) / (psi.std() + 1e-8)
    loss = -(psi * dist.log_prob(action)).mean() - ent_coef * dist.entropy().mean()
    return loss + vf_coef * ((value - G) ** 2).mean() if baseline else loss


@pytest.mark.parametrize("baseline,normalize", [(True, True), (False, False), (True, False), (False, True)])
def test_loss_and_gradients_equal_a_plain_reinforce_for_every_run(baseline, normalize):
    agent = small("agent.n_steps=4", "runner.envs_per_run=1", "agent.gamma=0.9", "agent.max_grad_norm=null").agent
    fx = episodes_fixture()
    obs, action, reward = fx[:3]
    (_, _), (b, _) = feed(agent, *fx)  # the second update learns every finished episode of both runs
    kw = dict(baseline=baseline, normalize=normalize, vf_coef=0.5, ent_coef=0.01)

    def loss(net, *args):
        return reinforce_loss(net, *args, **kw)

    # the agent's own gradient path (no step taken, so the weights stay those of the modules below)
    before = agent.params.clone()
    out = agent.gradient_step(loss, (b["obs"], b["action"], b["ret"], b["w"]), np.zeros(2, bool), np.full(2, 1e-3))
    loss_R = out["loss"] if isinstance(out, dict) else out  # the losses, or the terms with them under "loss"
    assert torch.equal(agent.params, before)
    grads = agent.net.module_views(agent.grads)
    # run 0 learns its episode 0-5 here; run 1 its episode 4-7 (episode 0-2 went into the first update)
    episodes = [[(obs[0, :6], action[0, :6], reward[0, :6])], [(obs[1, 4:], action[1, 4:], reward[1, 4:])]]
    for k in range(2):
        module = agent.net.run_module(agent.params, k)
        want = plain_reinforce(module, episodes[k], 0.9, **kw)
        want.backward()
        assert loss_R[k].item() == pytest.approx(want.item(), rel=1e-5, abs=1e-6)
        for name, p in module.named_parameters():
            if not baseline and name.startswith("critic."):
                assert p.grad is None and not grads[name][k].any()  # without a baseline the critic is not trained
                continue
            np.testing.assert_allclose(grads[name][k].numpy(), p.grad.numpy(), rtol=1e-4, atol=1e-6, err_msg=name)


def test_no_transition_is_lost_or_learned_twice(one_torch_thread):
    """Every transition of an episode that ends is learned exactly once, in the update after its
    episode ends (the episodes each run's step budget cuts off are not logged, nor learned)."""
    built = small(runs=3, steps=400)
    learned = np.zeros(3, dtype=np.int64)
    batch = built.agent.batch

    def counting():
        out = batch()
        learned[:] += out[0]["w"].sum(dim=1).numpy().astype(np.int64)
        return out

    built.agent.batch = counting
    res = runner_of(built, 400).run()
    finished = np.array([res.lengths_RE[k, :n].sum() for k, n in enumerate(res.episodes_R)])
    # the episodes that ended after the last update wait in the carry and the partial rollout
    grid = built.agent.episodes()
    pending = episode_cells(grid["valid"], grid["ended"])[0].sum(axis=(1, 2))
    np.testing.assert_array_equal(learned + pending, finished)
    assert built.agent.updates >= 10 and (learned > 0.5 * finished).all()


def test_a_runs_numbers_do_not_depend_on_its_neighbours(one_torch_thread):
    """Run 2 of seeds 0-2 is run 1 of seeds 1-2, update by update (the packed batch's length
    depends on the neighbours; its zero-weight padding changes no bit)."""
    def params_by_update(built, k):
        seen, update = [], built.agent.update
        built.agent.update = lambda: (update(), seen.append(built.agent.params[k].clone()))
        return seen, runner_of(built, 3000).run()

    p3, r3 = params_by_update(small(runs=3, steps=3000), 2)
    p2, r2 = params_by_update(small("runner.seed=1", steps=3000), 1)
    n = r2.episodes_R[1]
    np.testing.assert_array_equal(r3.returns_RE[2, :n], r2.returns_RE[1, :n])
    common = min(len(p3), len(p2))  # the last update may come only in the batch whose slowest run is slower
    assert common >= 15
    for a, b in zip(p3[:common], p2[:common]):
        assert torch.equal(a, b)


def test_same_seed_same_numbers_different_seed_differs(one_torch_thread):
    a, b, c = small(), small(), small("runner.seed=7")
    ra, rb, rc = (runner_of(x, 300).run() for x in (a, b, c))
    np.testing.assert_array_equal(ra.returns_RE, rb.returns_RE)
    np.testing.assert_array_equal(a.agent.params.numpy(), b.agent.params.numpy())
    assert a.agent.updates >= 5
    assert not np.array_equal(a.agent.params.numpy(), c.agent.params.numpy())
    n = min(ra.returns_RE.shape[1], rc.returns_RE.shape[1])
    assert not np.array_equal(ra.returns_RE[:, :n], rc.returns_RE[:, :n])


def test_resume_mid_episode_mid_rollout_is_bit_identical(tmp_path, one_torch_thread):
    ref = small(steps=300)
    reference = runner_of(ref, 300).run()
    checkpoints = RecordedCheckpoints(tmp_path, every=3)
    runner_of(small(steps=300), 300, [checkpoints]).run()
    # a checkpoint inside a later rollout, with an episode tail carried over (the other env mid-episode)
    state = next(s for s in checkpoints.saved
                 if s["agent"]["updates"] >= 1 and np.any(s["agent"]["rollout_pos"])
                 and s["agent"]["carry"]["valid"].any())
    again = small(steps=300)
    resumed = runner_of(again, 300)
    resumed.restore(state)
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(again.agent.params.numpy(), ref.agent.params.numpy())
    for k in ref.agent.carry:
        np.testing.assert_array_equal(again.agent.carry[k], ref.agent.carry[k])


@pytest.mark.parametrize("baseline", [True, False])
def test_with_and_without_baseline_both_learn(baseline, one_torch_thread):
    built = small(f"agent.baseline={str(baseline).lower()}", runs=2, steps=300)
    critic = {n: v.clone() for n, v in built.agent.net.views(built.agent.params).items() if n.startswith("critic.")}
    res = runner_of(built, 300).run()
    assert built.agent.updates >= 5 and (res.episodes_R > 0).all() and torch.isfinite(built.agent.params).all()
    after = built.agent.net.views(built.agent.params)
    moved = any(not torch.equal(after[n], v) for n, v in critic.items())
    assert moved == baseline  # the critic is trained only as a baseline
    actor = built.agent.torch_state_dict(0)
    assert any(k.startswith("actor.") for k in actor)


def test_a_packed_batch_is_padded_in_whole_blocks():
    from rl_lab.batched.numerics import PACK, padded_length

    assert PACK == 64 and [padded_length(m) for m in (1, 64, 65, 130)] == [64, 64, 128, 192]
