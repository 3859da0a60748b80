"""Prioritized experience replay (agent.prioritized; rl_lab/kit/prioritized.py): probabilities,
importance weights, priority updates, max priority, beta annealing, sampling frequencies,
reproducibility and resume, per-run independence, agent.workers."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from scipy import stats

from rl_lab.agents.base import Transitions
from rl_lab.agents.dqn import DQN
from rl_lab.kit.prioritized import PrioritizedReplay
from rl_lab.config import ConfigError, DQNConfig
from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

OBS = 3

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def make_agent(seeds=(0, 1), **overrides):
    cfg = DQNConfig(**{"hidden": [16, 16], "batch_size": 4, "buffer_size": 20, "prioritized": True, **overrides})
    return DQN(config=cfg, observation_space=gymnasium.spaces.Box(-1.0, 1.0, shape=(OBS,)),
               action_space=gymnasium.spaces.Discrete(2), num_runs=len(seeds),
               rngs=[np.random.default_rng(s) for s in seeds])


def transitions(rng, R, mask=None):
    return Transitions(rng.normal(size=(R, OBS)).astype(np.float32), rng.integers(2, size=R), rng.normal(size=R),
                       rng.normal(size=(R, OBS)).astype(np.float32), rng.random(R) < 0.2, np.zeros(R, bool),
                       np.ones(R, bool) if mask is None else np.asarray(mask))


def run_slice(batch, k):
    return Transitions(*(None if f is None else np.asarray(f)[k : k + 1] for f in batch.__dict__.values()))


def record_rows(agent):
    """Wraps the learner's step to keep each step's sampled replay slots ``(R, B)`` and which
    runs were active."""
    rows, step = [], agent.learner.step

    def recording(lo, hi, slots_RB, active_R, *args):
        rows.append((np.array(slots_RB), np.array(active_R)))
        return step(lo, hi, slots_RB, active_R, *args)

    agent.learner.step = recording
    return rows


def four_slot_tree():
    """Two runs, capacity 5 (padded to 8 leaves). Run 0 holds 4 transitions of priorities
    1, 2, 3, 4 (alpha 0.5, eps 0: p = sqrt|delta| of |delta| 1, 4, 9, 16); run 1 holds 2 of
    priority 1 (as stored)."""
    per = PrioritizedReplay(2, 5, alpha=0.5, eps=0.0)
    for slot in range(4):
        per.add(np.array([0]), np.array([slot]))
    for slot in range(2):
        per.add(np.array([1]), np.array([slot]))
    per.update(np.array([0]), np.array([[0, 1, 2, 3]]), np.array([[1.0, -4.0, 9.0, 16.0]]))
    return per


# ------------------------------------------------------------------ (1) probabilities and weights
def test_probabilities_and_importance_weights_by_hand():
    per = four_slot_tree()
    assert per.leaves == 8 and per.tree[0, 1] == 10.0 and per.tree[1, 1] == 2.0
    # P(i) = p_i / sum p = [1, 2, 3, 4] / 10; the fifth slot is empty
    np.testing.assert_allclose(per.probabilities(), [[0.1, 0.2, 0.3, 0.4, 0.0], [0.5, 0.5, 0.0, 0.0, 0.0]])
    size, beta = np.array([4, 2]), np.array([0.5, 1.0])
    # stratified: run 0's total 10 in 4 segments of 2.5; the cumulative masses are slot 0 [0, 1),
    # 1 [1, 3), 2 [3, 6), 3 [6, 10). u = 0.1: masses 0.25, 2.75, 5.25, 7.75 -> slots 0, 1, 2, 3.
    # w_i = (N P(i))^-beta / max w: N P = 0.4, 0.8, 1.2, 1.6; beta 0.5: 1.58114, 1.11803, 0.91287,
    # 0.79057, over the largest (slot 0's): 1, 1/sqrt 2, 1/sqrt 3, 1/2.
    # Run 1 (total 2, segments of 0.5, beta 1): masses 0.05, 0.55, 1.05, 1.55 -> slots 0, 0, 1, 1, all w 1.
    slots, w = per.sample(np.full((2, 4), 0.1), size, beta)
    assert slots.tolist() == [[0, 1, 2, 3], [0, 0, 1, 1]]
    np.testing.assert_allclose(w, [[1.0, 0.7071067811865476, 0.5773502691896258, 0.5], [1.0, 1.0, 1.0, 1.0]])
    # u = 0.9: masses 2.25, 4.75, 7.25, 9.75 -> slots 1, 2, 3, 3; the batch's largest weight is
    # slot 1's, so w = (p_i / p_1)^-0.5 = 1, sqrt(2/3), sqrt(1/2), sqrt(1/2)
    slots, w = per.sample(np.full((2, 4), 0.9), size, beta)
    assert slots[0].tolist() == [1, 2, 3, 3]
    np.testing.assert_allclose(w[0], [1.0, 0.816496580927726, 0.7071067811865476, 0.7071067811865476])
    # beta 0: no correction
    np.testing.assert_array_equal(per.sample(np.full((2, 4), 0.9), size, np.zeros(2))[1], np.ones((2, 4)))


def test_every_parent_is_the_sum_of_its_children_after_batched_updates_with_duplicates():
    rng = np.random.default_rng(0)
    per = PrioritizedReplay(3, 13, alpha=0.7, eps=1e-6)
    for slot in range(13):
        per.add(np.arange(3), np.full(3, slot))
    for _ in range(20):
        slots = rng.integers(13, size=(2, 5))
        slots[:, 1] = slots[:, 0]  # a slot drawn twice in a batch (same TD error, as in a real step)
        td = rng.normal(size=(2, 5))
        td[:, 1] = td[:, 0]
        per.update(np.array([2, 0]), slots, td)
    t = per.tree
    for node in range(1, per.leaves):
        np.testing.assert_array_equal(t[:, node], t[:, 2 * node] + t[:, 2 * node + 1])
    assert (t[1, per.leaves : per.leaves + 13] == 1.0).all() and (t[:, per.leaves + 13 :] == 0).all()  # run 1 untouched


# ------------------------------------------------------------------ (2) priorities after a step
def test_update_sets_priority_from_abs_td_by_hand():
    per = four_slot_tree()
    per.update(np.array([0]), np.array([[2, 0]]), np.array([[0.25, -4.0]]))  # sqrt: 0.5 and 2
    np.testing.assert_array_equal(per.tree[0, 8:13], [2.0, 2.0, 0.5, 4.0, 0.0])
    assert per.tree[0, 1] == 8.5 and per.max_R[0] == 4.0
    per.update(np.array([1]), np.array([[0]]), np.array([[36.0]]))  # run 1: 6, its max now 6; run 0 unchanged
    assert per.max_R.tolist() == [4.0, 6.0]


@pytest.mark.parametrize("backprop,loss", [("auto", "mse"), ("autograd", "huber")])
def test_a_learning_step_sets_its_samples_priorities_to_their_new_td_errors(backprop, loss):
    """After learn(): each sampled slot's priority is (|delta| + eps)^alpha of its TD error under
    the parameters the step started from (computed here with plain modules), and the loss is
    the importance-weighted mean."""
    agent = make_agent(backprop=backprop, loss=loss, per_alpha=0.7, per_eps=1e-3, gamma=0.9)
    rows = record_rows(agent)
    rng = np.random.default_rng(3)
    for _ in range(9):
        agent.learn(transitions(rng, 2))
    nets = [(agent.module(k), agent.module(k, target=True)) for k in range(2)]
    agent.learn(transitions(rng, 2))
    w_RB = agent.learner.per_w.numpy().astype(np.float64)
    for k, (net, tgt) in enumerate(nets):
        slots = rows[-1][0][k]
        buf = agent.replay
        s, a, r, s2 = (torch.from_numpy(x[k, slots]) for x in (buf.obs, buf.action, buf.reward, buf.next_obs))
        term = torch.from_numpy(buf.terminated[k, slots]).float()
        with torch.no_grad():
            td = (net(s).gather(1, a[:, None]).squeeze(1) - (r + 0.9 * (1 - term) * tgt(s2).max(1).values)).double()
        p = (td.abs() + 1e-3) ** 0.7
        np.testing.assert_allclose(agent.replay.per.tree[k, agent.replay.per.leaves + slots], p.numpy(), rtol=1e-5)
        per_sample = td.square() if loss == "mse" else torch.where(td.abs() < 1, 0.5 * td.square(), td.abs() - 0.5)
        assert agent.last_loss_R[k] == pytest.approx(float((w_RB[k] * per_sample.numpy()).mean()), rel=1e-5)
        assert w_RB[k].max() == 1.0 and (w_RB[k] > 0).all()


@pytest.mark.parametrize("backprop", ["auto", "autograd"])
def test_weighted_gradient_equals_a_single_networks_autograd(backprop):
    """The hand-written backward and the torch.func path of the weighted loss: per run,
    d mean(w * huber(Q(s, a) - y)) / d theta as torch.autograd computes it on one module."""
    agent = make_agent(seeds=(4, 5, 6), backprop=backprop, loss="huber", huber_delta=0.5, double=True)
    R, B = 3, 6
    g = torch.Generator().manual_seed(0)
    s, s2 = torch.randn(R, B, OBS, generator=g), torch.randn(R, B, OBS, generator=g)
    a, r = torch.randint(0, 2, (R, B), generator=g), torch.randn(R, B, generator=g)
    term, w = (torch.rand(R, B, generator=g) < 0.3).float(), torch.rand(R, B, generator=g)
    agent.learner.per_td = torch.zeros(R, B)
    loss_R = agent.learner.losses(s, a, r, s2, term, weights=w)
    grads = agent.net.module_views(agent.grad)
    for k in range(R):
        net, tgt = agent.module(k), agent.module(k, target=True)
        with torch.no_grad():
            y = r[k] + agent.cfg.gamma * (1 - term[k]) * tgt(s2[k]).gather(1, net(s2[k]).argmax(1, keepdim=True)).squeeze(1)
        td = net(s[k]).gather(1, a[k][:, None]).squeeze(1) - y
        ref = (w[k] * torch.nn.functional.huber_loss(td, torch.zeros(B), delta=0.5, reduction="none")).mean()
        ref.backward()
        assert loss_R[k].item() == pytest.approx(ref.item(), rel=1e-5)
        torch.testing.assert_close(agent.learner.per_td[k], td.detach(), rtol=1e-5, atol=1e-6)
        for name, p in net.named_parameters():
            torch.testing.assert_close(grads[name][k], p.grad, rtol=1e-5, atol=1e-7)


# ------------------------------------------------------------------ (3) max priority
def test_new_transitions_get_the_largest_priority_so_far():
    per = four_slot_tree()  # run 0's max: 4 (|delta| 16)
    per.add(np.array([0, 1]), np.array([4, 2]))
    assert per.tree[0, 12] == 4.0 and per.tree[1, 10] == 1.0  # run 1 never learned: 1, Schaul's p_1
    per.update(np.array([0]), np.array([[4]]), np.array([[0.01]]))  # a small error: the max stays 4
    per.add(np.array([0]), np.array([0]))  # overwrites slot 0 (a full buffer wrapping)
    assert per.tree[0, 8] == 4.0 and per.max_R[0] == 4.0
    # through the agent: a stored transition's slot holds the max priority from before its step
    # (unless that step sampled it and gave it its TD error)
    agent = make_agent()
    rows = record_rows(agent)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(30):
        per = agent.replay.per
        before, pos, steps = per.max_R.copy(), agent.replay.pos_R.copy(), len(rows)
        agent.learn(transitions(rng, 2))
        for k in range(2):
            if len(rows) > steps and (rows[-1][0][k] == pos[k]).any():
                continue  # sampled in its own step: it has its TD error's priority
            assert per.tree[k, per.leaves + pos[k]] == before[k]
            checked += 1
    assert checked > 20
    assert (per.max_R > 1.0).all()
    leaves = per.tree[:, per.leaves : per.leaves + agent.cfg.buffer_size]
    assert (per.max_R >= leaves.max(axis=1)).all()


# ------------------------------------------------------------------ (4) beta
def test_beta_anneals_linearly_to_one_over_the_runs_env_steps():
    assert make_agent()._beta(np.array([0, 25_000, 50_000, 100_000, 500_000])).tolist() == pytest.approx(
        [0.4, 0.55, 0.7, 1.0, 1.0])  # the default: Schaul et al.'s 0.4 -> 1, over 100k env steps
    agent = make_agent(per_beta={"name": "linear", "start": 0.5, "end": 1.0, "horizon": 40})
    np.testing.assert_allclose(agent._beta(np.array([0, 10, 20, 39, 40, 400])),
                               [0.5, 0.625, 0.75, 0.9875, 1.0, 1.0])
    # each step samples at its runs' own beta (run 1 is masked every other step) and learns with those weights
    calls, sample = [], agent.replay.per.sample

    def recording(u_RB, size_R, beta_R):
        calls.append((np.array(beta_R), *sample(u_RB, size_R, beta_R)))
        return calls[-1][1:]

    agent.replay.per.sample = recording
    rng = np.random.default_rng(2)
    for t in range(24):
        agent.learn(transitions(rng, 2, mask=[True, t % 2 == 0]))
    assert agent.env_steps_R.tolist() == [24, 12]
    beta, _, w = calls[-1]
    np.testing.assert_allclose(beta, [0.8, 0.65])  # 0.5 + 0.5 * 24/40, 0.5 + 0.5 * 12/40
    np.testing.assert_array_equal(agent.learner.per_w.numpy(), w.astype(np.float32))


# ------------------------------------------------------------------ (5) frequencies
def test_sampling_frequencies_match_the_probabilities():
    """200,000 draws (50,000 stratified batches of 4) from two runs' trees: each slot's
    frequency is its P(i) (chi-square, fixed seed), and empty slots are never drawn."""
    per = PrioritizedReplay(2, 7, alpha=1.0, eps=0.0)
    per.add(np.array([0] * 6 + [1] * 3), np.array([0, 1, 2, 3, 4, 5, 0, 1, 2]))
    per.update(np.array([0, 1]), np.array([[0, 1, 2, 3, 4, 5], [0, 1, 2, 2, 2, 2]]),
               np.array([[0.5, 1.0, 2.0, 0.25, 3.0, 1.25], [1.0, 0.1, 8.0, 8.0, 8.0, 8.0]]))
    prob = per.probabilities()
    np.testing.assert_allclose(prob[0], np.array([0.5, 1.0, 2.0, 0.25, 3.0, 1.25, 0.0]) / 8.0)
    n, B = 50_000, 4
    u = np.random.default_rng(0).random((n, 2, B))
    counts = np.zeros((2, 7))
    for i in range(n):
        slots, _ = per.sample(u[i], np.array([6, 3]), np.ones(2))
        for k in range(2):
            counts[k] += np.bincount(slots[k], minlength=7)
    for k, filled in ((0, 6), (1, 3)):
        assert counts[k, filled:].sum() == 0
        expected = prob[k, :filled] * n * B
        assert stats.chisquare(counts[k, :filled], expected).pvalue > 0.01
        np.testing.assert_allclose(counts[k, :filled] / (n * B), prob[k, :filled], atol=0.003)


# ------------------------------------------------------------------ (6) reproducible, resumable
def test_same_seed_same_numbers_and_agent_checkpoint_resumes_bit_for_bit():
    a, b = make_agent(), make_agent()
    for agent in (a, b):
        rng = np.random.default_rng(0)
        for _ in range(30):
            agent.learn(transitions(rng, 2))
    assert torch.equal(a.online, b.online) and np.array_equal(a.replay.per.tree, b.replay.per.tree)
    c = make_agent(seeds=(7, 8))
    c.load_checkpoint_state(a.checkpoint_state())
    for agent in (a, c):
        rng = np.random.default_rng(1)
        for _ in range(25):
            agent.learn(transitions(rng, 2))
    for name in ("online", "target", "adam_m", "adam_v", "adam_t"):
        assert torch.equal(getattr(a, name), getattr(c, name)), name
    for name, value in a.replay.state_dict().items():
        if name != "per":
            np.testing.assert_array_equal(value, c.replay.state_dict()[name], err_msg=name)
    np.testing.assert_array_equal(a.replay.per.tree, c.replay.per.tree)
    np.testing.assert_array_equal(a.replay.per.max_R, c.replay.per.max_R)
    with pytest.raises(ValueError, match="no priorities"):
        c.load_checkpoint_state(make_agent(prioritized=False).checkpoint_state())


def runner_for(cfg, **kw):
    built = build(cfg)
    return Runner(env=built.env, agent=built.agent, schedule=built.schedule, episodes=cfg.runner.episodes,
                  seeds=built.seeds, env_seeds=built.env_seeds, **kw)


def test_a_prioritized_run_is_reproducible_and_resumes_bit_for_bit(tmp_path):
    """Through the runner, as tests/test_checkpoint.py does for DQN: same seed, same numbers;
    restored from a checkpoint, the same numbers again (no tolerance)."""
    cfg = make_cfg("agent=dqn", "agent.prioritized=true", "agent.hidden=[16,16]", "agent.buffer_size=300",
                   "agent.per_beta.horizon=500", "runner.runs=3", "runner.episodes=24", "schedule.horizon=400")
    reference = runner_for(cfg).run()
    again = runner_for(cfg).run()
    np.testing.assert_array_equal(again.returns_RE, reference.returns_RE)
    checkpoints = RecordedCheckpoints(tmp_path, every=8)
    runner_for(cfg, callbacks=[checkpoints]).run()
    assert "per" in checkpoints.saved[0]["agent"]["replay"]
    resumed = runner_for(cfg)
    resumed.restore(checkpoints.saved[0])
    assert resumed.episodes_R.min() == 8
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(result.lengths_RE, reference.lengths_RE)
    assert result.env_steps == reference.env_steps
    uniform = runner_for(make_cfg("agent=dqn", "agent.hidden=[16,16]", "agent.buffer_size=300", "runner.runs=3",
                                  "runner.episodes=24", "schedule.horizon=400")).run()
    assert not np.array_equal(uniform.returns_RE, reference.returns_RE)  # the switch matters


# ------------------------------------------------------------------ (7) per-run independence
def test_run_k_samples_the_same_slots_alone_and_in_a_stack():
    """Run 1 of a stack of 3 and the same seed alone: the same slots at each of its learning
    steps (masks, episode ends and priorities included), so its numbers do not depend on R."""
    stacked, alone = make_agent(seeds=(5, 6, 7)), make_agent(seeds=(6,))
    steps_3, steps_1 = record_rows(stacked), record_rows(alone)
    rng = np.random.default_rng(0)
    for t in range(120):
        batch = transitions(rng, 3, mask=rng.random(3) < 0.8)
        stacked.learn(batch)
        alone.learn(run_slice(batch, 1))
        done = batch.mask_R & (rng.random(3) < 0.15)
        stacked.end_episodes(done)
        alone.end_episodes(done[1:2])
    # the stack steps whenever any run does; run 1's own steps are those where it was active
    mine = np.array([rows[1] for rows, active in steps_3 if active[1]])
    assert len(mine) == len(steps_1) == stacked.updates_R[1] == alone.updates_R[0] > 80
    np.testing.assert_array_equal(mine, np.array([rows[0] for rows, _ in steps_1]))
    np.testing.assert_array_equal(stacked.replay.per.tree[1], alone.replay.per.tree[0])
    assert torch.equal(stacked.online[1], alone.online[0])


# ------------------------------------------------------------------ agent.workers, config
def test_two_processes_compute_exactly_what_one_does():
    one, two = make_agent(seeds=range(4), workers=1), make_agent(seeds=range(4), workers=2)
    for agent in (one, two):
        rng = np.random.default_rng(0)
        for t in range(60):
            live = np.ones(4, bool) if t < 30 else np.arange(4) == 2  # late: compacted shares
            agent.learn(transitions(rng, 4, mask=live & (rng.random(4) < 0.95)))
        agent.close()
    assert two.workers == 2
    for name in ("online", "adam_v"):
        assert torch.equal(getattr(one, name), getattr(two, name)), name
    np.testing.assert_array_equal(one.replay.obs, two.replay.obs)
    np.testing.assert_array_equal(one.replay.per.tree, two.replay.per.tree)


def test_out_of_range_settings_are_refused_by_key():
    for override, key in (("agent.per_alpha=-0.1", "agent.per_alpha"), ("agent.per_beta=1.5", "agent.per_beta"),
                          ("agent.per_eps=0", "agent.per_eps"), ("agent.per_beta.horizon=0", "agent.per_beta.horizon")):
        with pytest.raises(ConfigError, match=key):
            make_cfg("agent=dqn", "agent.prioritized=true", override)
