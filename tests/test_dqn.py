"""DQN: the batched update against a hand-written single-network update, run
independence, target syncs, bootstrapping, options, masks, device, learning."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rl_lab.agents.base import DivergenceError, Transitions
from rl_lab.agents.dqn import DQN
from rl_lab.agents.networks import QNetwork
from rl_lab.config import ConfigError, DQNConfig
from rl_lab.experiment import build, train
from tests.conftest import make_cfg

OBS = 3


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """These are tiny ops: on the shared 2-core CI machine a second intra-op thread
    mostly waits for a busy core (a 10x slowdown measured under load). The CLI sets
    threads per job; the tests pick one, and restore the setting afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_agent(runs=2, seeds=None, n_actions=2, **overrides):
    cfg = DQNConfig(**{"hidden": [16, 16], "batch_size": 4, "buffer_size": 50, **overrides})
    seeds = range(runs) if seeds is None else seeds
    return DQN(config=cfg, observation_space=gymnasium.spaces.Box(-1.0, 1.0, shape=(OBS,)),
               action_space=gymnasium.spaces.Discrete(n_actions), num_runs=len(seeds),
               rngs=[np.random.default_rng(s) for s in seeds])


def minibatch(R, B, seed=0, n_actions=2):
    g = torch.Generator().manual_seed(seed)
    return dict(s=torch.randn(R, B, OBS, generator=g), a=torch.randint(0, n_actions, (R, B), generator=g),
                r=torch.randn(R, B, generator=g), s2=torch.randn(R, B, OBS, generator=g),
                term=(torch.rand(R, B, generator=g) < 0.3).float())


def update_minibatch(agent, s, a, r, s2, term, active_R, runs=None):
    """One gradient step of the active runs on given minibatches ``(R, B, ...)`` (with ``runs``: of those
    runs only), through the agent's own step-size, TD-step and Adam pieces; the losses (NaN where not computed)."""
    lr_R, t_R = agent._count_step(active_R)
    loss = np.full(agent.num_runs, np.nan)
    sel = None if runs is None else torch.as_tensor(runs)
    loss[slice(None) if runs is None else runs] = agent.learner.losses(s, a, r, s2, term, runs=sel).cpu().numpy()
    agent.learner.adam(0, agent.num_runs, active_R & np.isfinite(loss), lr_R, t_R)
    return agent._settle(active_R, loss)


def perturb_target(agent, seed=1, scale=0.2):
    g = torch.Generator().manual_seed(seed)
    agent.target.add_(scale * torch.randn(agent.target.shape, generator=g))


def transitions(rng, R, mask=None, terminated=None, truncated=None):
    return Transitions(
        rng.normal(size=(R, OBS)).astype(np.float32), rng.integers(2, size=R), rng.normal(size=R),
        rng.normal(size=(R, OBS)).astype(np.float32),
        rng.random(R) < 0.2 if terminated is None else np.asarray(terminated),
        np.zeros(R, bool) if truncated is None else np.asarray(truncated),
        np.ones(R, bool) if mask is None else np.asarray(mask),
    )


# ------------------------------------------------------------------ the update
@pytest.mark.parametrize("loss,double,dueling", [("mse", False, False), ("huber", True, True), ("mse", True, False)])
def test_one_update_equals_hand_written_single_network_update(loss, double, dueling):
    """Loss, gradients and parameters after one Adam step, for every run in the stack."""
    R, B, gamma = 3, 5, 0.9
    agent = make_agent(runs=R, gamma=gamma, loss=loss, double=double, dueling=dueling, huber_delta=0.5)
    perturb_target(agent)
    mb = minibatch(R, B)
    nets = [agent.module(k) for k in range(R)]
    targets = [agent.module(k, target=True) for k in range(R)]
    losses = update_minibatch(agent, **mb, active_R=np.ones(R, bool))
    grads = {n: v.detach().clone() for n, v in agent.net.module_views(agent.grad).items()}
    for k in range(R):
        net, tgt = nets[k], targets[k]
        opt = torch.optim.Adam(net.parameters(), lr=agent.cfg.lr)
        s, a, r, s2, term = (mb[x][k] for x in ("s", "a", "r", "s2", "term"))
        with torch.no_grad():
            if double:  # y = r + gamma Q(s', argmax_a' Q(s', a'; theta); theta^-)
                q_next = tgt(s2).gather(1, net(s2).argmax(1, keepdim=True)).squeeze(1)
            else:  # y = r + gamma max_a' Q(s', a'; theta^-)
                q_next = tgt(s2).max(1).values
            y = r + gamma * (1 - term) * q_next
        q = net(s).gather(1, a[:, None]).squeeze(1)
        ref = F.huber_loss(q, y, delta=0.5) if loss == "huber" else F.mse_loss(q, y)
        opt.zero_grad()
        ref.backward()
        assert losses[k] == pytest.approx(ref.item(), rel=1e-5)
        for name, p in net.named_parameters():
            torch.testing.assert_close(grads[name][k], p.grad, rtol=1e-5, atol=1e-7)
        opt.step()
        after = agent.torch_state_dict(k)
        for name, p in net.named_parameters():
            torch.testing.assert_close(after[name], p.detach(), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("lr_schedule", ["constant", "linear"])
def test_fused_adam_and_fallback_agree_and_skip_inactive_runs(lr_schedule):
    """torch's fused kernel (one call per step size) and the per-run-coefficient fallback."""
    lr = 5e-4 if lr_schedule == "constant" else {"name": "linear", "start": 5e-4, "end": 1e-4, "horizon": 3,
                                                  "unit": "updates"}
    agents = [make_agent(runs=3, lr=lr) for _ in range(2)]
    agents[1].adam.fused = False
    for step in range(4):
        active = np.array([True, step % 2 == 0, True])
        for agent in agents:
            update_minibatch(agent, **minibatch(3, 4, seed=step), active_R=active)
    torch.testing.assert_close(agents[0].online, agents[1].online, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(agents[0].adam_v, agents[1].adam_v, rtol=1e-5, atol=1e-12)
    assert agents[0].updates_R.tolist() == agents[1].updates_R.tolist() == [4, 2, 4]


@pytest.mark.parametrize("fused", [True, False])
def test_compacted_update_of_the_active_runs_equals_the_full_stack(fused):
    """Late in an experiment only the runs still playing are computed (under 3/4 active):
    their parameters move exactly as in the full-stack update, the others not at all."""
    full, compact = make_agent(runs=4, double=True), make_agent(runs=4, double=True)
    for agent in (full, compact):
        agent.adam.fused = fused
        perturb_target(agent)
    active = np.array([False, True, False, False])  # 1 of 4 active: the compact path
    for step in range(3):
        mb = minibatch(4, 4, seed=step)
        update_minibatch(full, **mb, active_R=active)
        runs = np.flatnonzero(active)
        lost = update_minibatch(compact, **{k: v[runs] for k, v in mb.items()}, active_R=active, runs=runs)
        assert np.isnan(lost[~active]).all() and np.isfinite(lost[active]).all()
    torch.testing.assert_close(compact.online, full.online, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(compact.adam_m, full.adam_m, rtol=1e-6, atol=1e-9)
    untouched = make_agent(runs=4, double=True).online
    assert torch.equal(compact.online[~torch.as_tensor(active)], untouched[~torch.as_tensor(active)])
    assert not torch.equal(compact.online[1], untouched[1])
    # through learn(): with one live run of four, compacted (a) and full-stack (b) agree
    import rl_lab.batched.regression as dqn_module  # where the compaction rule lives

    a, b = make_agent(runs=4), make_agent(runs=4)
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    mask = np.ones(4, bool)
    for step in range(14):
        if step == 6:
            mask = np.array([False, False, True, False])
        a.learn(transitions(rng_a, 4, mask=mask))
        saved = dqn_module.COMPACT_NUM
        dqn_module.COMPACT_NUM = 0  # never compact
        try:
            b.learn(transitions(rng_b, 4, mask=mask))
        finally:
            dqn_module.COMPACT_NUM = saved
    assert a.updates_R.tolist() == b.updates_R.tolist() == [3, 3, 11, 3]
    torch.testing.assert_close(a.online, b.online, rtol=1e-6, atol=1e-7)


def test_stacked_runs_equal_separately_trained_runs_for_100_updates():
    """R runs in one agent == R one-run agents with the same generators (masks,
    episode ends and target syncs included), within float tolerance."""
    seeds = [10, 11, 12]
    kw = dict(batch_size=4, buffer_size=30, target_every=3)
    stacked = make_agent(seeds=seeds, **kw)
    singles = [make_agent(seeds=[s], **kw) for s in seeds]
    rng = np.random.default_rng(0)
    while stacked.updates_R.min() < 100:
        batch = transitions(rng, 3, mask=rng.random(3) < 0.9)
        obs = rng.normal(size=(3, OBS)).astype(np.float32)
        acts = stacked.act(obs, np.full(3, 0.3))
        stacked.learn(batch)
        done = batch.mask_R & (rng.random(3) < 0.15)
        stacked.end_episodes(done)
        for k, single in enumerate(singles):
            assert single.act(obs[k : k + 1], np.full(1, 0.3))[0] == acts[k]
            single.learn(Transitions(*(None if f is None else np.asarray(f)[k : k + 1] for f in batch.__dict__.values())))
            single.end_episodes(done[k : k + 1])
    for k, single in enumerate(singles):
        assert single.updates_R[0] == stacked.updates_R[k] >= 100
        torch.testing.assert_close(stacked.online[k], single.online[0], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(stacked.target[k], single.target[0], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(stacked.adam_v[k], single.adam_v[0], rtol=1e-4, atol=1e-10)
        np.testing.assert_allclose(stacked.last_loss_R[k], single.last_loss_R[0], rtol=1e-4)


def test_runner_batch_invariance_run_alone_equals_run_in_batch():
    """Through the runner: run k of a batch of 4 is run k alone (same seed)."""
    k, common = 2, ["agent=dqn", "agent.hidden=[32,32]", "schedule=constant", "runner.episodes=20"]
    batch = build(make_cfg(*common, "runner.runs=4", "runner.seed=0"))
    res4 = train(batch, 20)
    alone = build(make_cfg(*common, "runner.runs=1", f"runner.seed={k}"))
    res1 = train(alone, 20)
    assert batch.agent.updates_R[k] > 100
    np.testing.assert_array_equal(res4.returns_RE[k], res1.returns_RE[0])
    torch.testing.assert_close(batch.agent.online[k], alone.agent.online[0], rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------ targets
def test_target_syncs_exactly_at_each_runs_20th_and_40th_episode():
    agent = make_agent(runs=2)
    synced = {0: [], 1: []}
    for i in range(50):
        agent.online.add_(1.0)  # the online net moves between episode ends
        done = np.array([True, i % 2 == 0])  # run 1 finishes half as often
        before = agent.target.clone()
        agent.end_episodes(done)
        for k in range(2):
            if torch.equal(agent.target[k], agent.online[k]):
                synced[k].append(int(agent.episodes_R[k]))
            else:
                assert torch.equal(agent.target[k], before[k])
    assert synced == {0: [20, 40], 1: [20]}


def test_step_interval_and_soft_polyak_updates():
    # batch larger than the buffer: no gradient steps, so only the target rule moves anything
    agent = make_agent(runs=2, target_update="steps", target_every=3, tau=0.25, batch_size=100, buffer_size=50)
    rng = np.random.default_rng(0)
    for step in range(1, 10):
        agent.online.add_(1.0)
        before = agent.target.clone()
        agent.learn(transitions(rng, 2, mask=[True, step != 3]))  # run 1 skips a step
        for k in range(2):
            n = agent.env_steps_R[k]
            if n % 3 == 0 and (k == 0 or step != 3):
                torch.testing.assert_close(agent.target[k], 0.25 * agent.online[k] + 0.75 * before[k])
            else:
                assert torch.equal(agent.target[k], before[k])
    assert agent.env_steps_R.tolist() == [9, 8]


def test_terminal_transitions_do_not_bootstrap_truncated_ones_do():
    agent = make_agent(runs=2, gamma=0.5)
    perturb_target(agent)
    mb = minibatch(2, 4)
    term = torch.tensor([[1.0, 1.0, 0.0, 0.0]] * 2)
    y = agent.learner.targets(mb["r"], mb["s2"], term)
    q_next = agent.net.forward(agent.net.views(agent.target), mb["s2"]).max(-1).values
    torch.testing.assert_close(y[:, :2], mb["r"][:, :2])
    torch.testing.assert_close(y[:, 2:], mb["r"][:, 2:] + 0.5 * q_next[:, 2:])
    # the runner's flags reach the replay rows: terminated -> no bootstrap, truncated -> bootstrap
    rng = np.random.default_rng(0)
    agent.learn(transitions(rng, 2, terminated=[True, False], truncated=[False, True]))
    assert agent.replay.terminated[0, 0]  # run 0, slot 0: terminated
    assert not agent.replay.terminated[1, 0]  # run 1, slot 0: truncated only


# ------------------------------------------------------------------ options
def test_n_step_targets_discount_by_the_replays_gamma_to_the_m():
    """agent.n_step (the off-policy base's): y = R_m + gamma^m (1 - d) max_a' Q'(s_m, a'), with the
    replay's m-step return and its gamma^m, m <= n cut at episode ends (rl_lab/kit/replay.py)."""
    agent = make_agent(runs=2, gamma=0.5, n_step=3)
    perturb_target(agent)
    mb = minibatch(2, 4)
    d = torch.tensor([[0.125, 0.25, 0.5, 0.125]] * 2)
    y = agent.learner.targets(mb["r"], mb["s2"], mb["term"], discount=d)
    q_next = agent.net.forward(agent.net.views(agent.target), mb["s2"]).max(-1).values
    torch.testing.assert_close(y, mb["r"] + d * (1 - mb["term"]) * q_next)
    seen, losses = [], agent.learner.losses

    def recording(*args, discount=None, **kwargs):
        seen.append(discount)
        return losses(*args, discount=discount, **kwargs)

    agent.learner.losses = recording
    rng = np.random.default_rng(0)
    for _ in range(30):
        agent.learn(transitions(rng, 2))
    assert len(seen) == 30 - 3 and all(x is not None for x in seen)  # from the 4th step: the buffer holds a batch
    assert set(torch.cat(seen).flatten().tolist()) == {0.5, 0.25, 0.125}  # ends cut some returns short
    assert make_agent(n_step=1).learner.n_step == 1


def test_learning_starts_defaults_to_the_batch_and_delays_the_first_update():
    assert make_agent(batch_size=4).learning_starts == 4
    agent = make_agent(learning_starts=10)
    rng = np.random.default_rng(0)
    for t in range(12):
        agent.learn(transitions(rng, 2))
        assert agent.updates_R.tolist() == [max(0, t - 8)] * 2  # 10 stored, then one update per step


def test_double_dqn_uses_online_argmax_evaluated_by_target():
    vanilla = make_agent(runs=2, gamma=0.9)
    double = make_agent(runs=2, gamma=0.9, double=True)
    for agent in (vanilla, double):
        perturb_target(agent, scale=1.0)
    mb = minibatch(2, 64)
    term = torch.zeros(2, 64)
    q_t = double.net.forward(double.net.views(double.target), mb["s2"])
    q_o = double.net.forward(double.net.views(double.online), mb["s2"])
    expected = mb["r"] + 0.9 * q_t.gather(-1, q_o.argmax(-1, keepdim=True)).squeeze(-1)
    y_double = double.learner.targets(mb["r"], mb["s2"], term)
    torch.testing.assert_close(y_double, expected)
    y_vanilla = vanilla.learner.targets(mb["r"], mb["s2"], term)
    torch.testing.assert_close(y_vanilla, mb["r"] + 0.9 * q_t.max(-1).values)
    assert (y_double < y_vanilla - 1e-6).any()  # the argmaxes disagree somewhere: the switch matters


def test_dueling_head_is_value_plus_centred_advantage():
    agent = make_agent(runs=2, n_actions=3, dueling=True)
    obs = np.random.default_rng(0).normal(size=(2, 7, OBS)).astype(np.float32)
    q = agent.q_values(obs)
    assert "value.weight" in agent.state_dict() and "head.weight" not in agent.state_dict()
    for k in range(2):
        net = agent.module(k)
        x = torch.as_tensor(obs[k])
        for layer in net.trunk:
            x = torch.relu(layer(x))
        v = net.value(x).detach().numpy()[:, 0]
        adv = net.advantage(x).detach().numpy()
        np.testing.assert_allclose(q[k].mean(axis=1), v, rtol=1e-5, atol=1e-6)  # mean_a Q = V
        np.testing.assert_allclose(q[k], v[:, None] + adv - adv.mean(1, keepdims=True), rtol=1e-5, atol=1e-6)


def test_huber_loss_differs_from_mse_on_large_errors():
    mb = minibatch(2, 8)
    mb["r"] = mb["r"] * 50  # TD errors far beyond delta
    mse = update_minibatch(make_agent(runs=2), **mb, active_R=np.ones(2, bool))
    huber = update_minibatch(make_agent(runs=2, loss="huber"), **mb, active_R=np.ones(2, bool))
    assert (huber < 0.2 * mse).all()


def lr_decay(end: float, horizon: int) -> dict:
    return {"name": "linear", "start": 5e-4, "end": end, "horizon": horizon, "unit": "updates"}


def test_linear_learning_rate_schedule_decays_to_its_end():
    mb = minibatch(2, 4)
    active = np.ones(2, bool)
    const, decay = make_agent(runs=2), make_agent(runs=2, lr=lr_decay(0.0, 1))
    for agent in (const, decay):
        start = agent.online.clone()
        update_minibatch(agent, **mb, active_R=active)  # update 0: lr = 5e-4 for both
        assert not torch.equal(agent.online, start)
    np.testing.assert_allclose(decay._lr_schedule(np.array([0, 1, 5])), [5e-4, 0.0, 0.0])
    np.testing.assert_allclose(make_agent(lr=lr_decay(1e-4, 4))._lr_schedule(np.array([2])), [3e-4])
    before_c, before_d = const.online.clone(), decay.online.clone()
    for agent in (const, decay):
        update_minibatch(agent, **mb, active_R=active)  # update 1: lr = 0 for the decayed one
    assert not torch.equal(const.online, before_c)
    assert torch.equal(decay.online, before_d)


# ------------------------------------------------------------------ masks, errors
def test_masked_rows_neither_store_nor_learn():
    agent = make_agent(runs=2, batch_size=2)
    rng = np.random.default_rng(0)
    for _ in range(3):
        agent.learn(transitions(rng, 2))
    state = {k: v.clone() if hasattr(v, "clone") else v.copy() for k, v in agent.state_dict().items() if hasattr(v, "shape")}
    size = agent.replay.size_R.copy()
    agent.learn(transitions(rng, 2, mask=[True, False]))
    after = agent.state_dict()
    assert agent.replay.size_R.tolist() == [size[0] + 1, size[1]]
    assert agent.updates_R.tolist() == [state["updates_R"][0] + 1, state["updates_R"][1]]
    for key in ("trunk.0.weight", "head.bias", "adam_m.trunk.1.weight", "adam_v.head.weight"):
        np.testing.assert_array_equal(after[key][1], state[key][1])
        assert not np.array_equal(after[key][0], state[key][0])


def test_non_finite_loss_raises_divergence_naming_the_run():
    agent = make_agent(runs=3, batch_size=2)
    rng = np.random.default_rng(0)
    agent.learn(transitions(rng, 3))
    with torch.no_grad():
        agent.online[1] = float("inf")
    with pytest.raises(DivergenceError, match="dqn loss") as info:
        agent.learn(transitions(rng, 3))
    assert info.value.runs == [1]


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device exists here")
def test_cuda_without_a_device_is_a_config_error_at_build():
    with pytest.raises(ConfigError, match="agent.device=cuda"):
        build(make_cfg("agent=dqn", "agent.device=cuda"))


def test_out_of_range_settings_are_refused():
    with pytest.raises(ConfigError, match="agent.tau"):
        make_cfg("agent=dqn", "agent.tau=0")
    with pytest.raises(ConfigError, match="agent.device"):
        make_cfg("agent=dqn", "agent.device=tpu")


# ------------------------------------------------------------------ state
def test_state_round_trips_and_saved_runs_load_weights_only(tmp_path):
    from rl_lab.saving import load_agents, save_agents

    agent = make_agent(runs=3, batch_size=2)
    rng = np.random.default_rng(0)
    for _ in range(10):
        agent.learn(transitions(rng, 3))
    obs = rng.normal(size=(3, 5, OBS)).astype(np.float32)
    state = agent.state_dict()
    assert state["trunk.0.weight"].shape == (3, 16, OBS)  # the module's layout, run axis first
    fresh = make_agent(runs=3, seeds=[7, 8, 9], batch_size=2)
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.q_values(obs), agent.q_values(obs))
    torch.testing.assert_close(fresh.adam_t, agent.adam_t)
    torch.testing.assert_close(fresh.target, agent.target)
    # weights only (e.g. numpy rows): the target follows the online weights
    only = make_agent(runs=3, seeds=[7, 8, 9], batch_size=2)
    only.load_state_dict({n: state[n].numpy() for n in agent.net.names})
    torch.testing.assert_close(only.online, agent.online)
    torch.testing.assert_close(only.target, agent.online)
    # saved per run (.pt, torch state), chosen runs stacked back: a full-batch state of 2 runs
    paths = save_agents(agent, tmp_path, agent_name="dqn", seeds=[0, 1, 2])
    assert paths[0].suffix == ".pt"
    two = make_agent(runs=2, batch_size=2)
    two.load_state_dict(load_agents([paths[2], paths[0]], agent_name="dqn"))
    np.testing.assert_array_equal(two.q_values(obs[[2, 0]]), agent.q_values(obs)[[2, 0]])
    # one saved run is a QNetwork state_dict plus extras: torch.load(weights_only=True)
    net = QNetwork(OBS, 2, [16, 16])
    net.load_state_dict(torch.load(paths[1], weights_only=True), strict=False)
    np.testing.assert_allclose(net(torch.as_tensor(obs[1])).detach().numpy(), agent.q_values(obs)[1], rtol=1e-6)
    torch.save(agent.torch_state_dict(1), tmp_path / "plain.pt")
    net.load_state_dict(torch.load(tmp_path / "plain.pt", weights_only=True))  # strict
    assert agent.greedy(obs[:, 0]).tolist() == agent.q_values(obs[:, :1])[:, 0].argmax(1).tolist()


def test_init_is_per_run_and_torch_default_range():
    a = make_agent(seeds=[3, 4])
    b = make_agent(seeds=[4])
    torch.testing.assert_close(a.online[1], b.online[0], rtol=0, atol=0)
    assert not torch.equal(a.online[0], a.online[1])
    w = a.state_dict()["trunk.1.weight"].numpy()
    assert np.abs(w).max() <= 1 / np.sqrt(16) and np.abs(w).max() > 0.9 / np.sqrt(16)
    torch.testing.assert_close(a.target, a.online)


# ------------------------------------------------------------------ learning
@pytest.mark.slow  # a learning run: make e2e
def test_short_cartpole_run_beats_random():
    """A short run clearly above the random policy's ~22 (twice it). The article's own
    settings take ~130 episodes to start (too long for a test), so this uses a faster
    learning configuration; the article preset itself is the benchmark's business."""
    cfg = make_cfg("experiment=cartpole_dqn_article", "runner.runs=2", "runner.episodes=70", "agent.lr=2e-3",
                   "agent.hidden=[64,64]", "agent.gamma=0.99", "agent.target_update=steps", "agent.target_every=100")
    res = train(build(cfg), 70)
    assert res.returns_RE[:, :10].mean() < 22  # the untrained greedy-ish policy is worse than random
    assert res.returns_RE[:, -10:].mean() > 45


def test_dpoac_preset_reports_best_and_final_agents_success_rates(tmp_path):
    """experiment=dpoac_dqn end to end, shrunk: periodic checks keep a best agent per run, and
    the summary gives both agents' fraction of starts lasting the (here 30-step) episode."""
    from rl_lab.experiment import run_experiment

    cfg = make_cfg("experiment=dpoac_dqn", "runner.runs=2", "runner.episodes=12", "runner.eval_every=4",
                   "runner.eval_every_episodes=2", "runner.eval_episodes=5", "agent.buffer_size=500",
                   "env.max_steps=30", "tracking.enabled=false", "runner.progress=none")
    assert cfg.agent.double and cfg.agent.lr["name"] == "linear" and cfg.agent.target_update == "steps"
    report = run_experiment(cfg, output_dir=tmp_path, resolved={})
    s = report.summary
    assert report.eval_result.returns_RE.shape == (2, 5)
    assert s["eval_success_rate"] == pytest.approx((report.eval_result.lengths_RE >= 30).mean())
    assert 0.0 <= s["best_agent_eval_success_rate"] <= 1.0
    assert sorted(p.name for p in (tmp_path / "agents").iterdir()) == ["run-0.pt", "run-1.pt"]
    assert sorted(p.name for p in (tmp_path / "agents_final").iterdir()) == ["run-0.pt", "run-1.pt"]


# ------------------------------------------------------------------ networks (agent.network)
class UserQ(torch.nn.Module):
    """A user's own network, importable by its path: no change to rl-lab needed."""

    def __init__(self, n_inputs: int, n_outputs: int, width: int = 8):
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Linear(n_inputs, width), torch.nn.LayerNorm(width), torch.nn.ELU())
        self.out = torch.nn.Linear(width, n_outputs)

    def forward(self, x):
        return self.out(self.body(x))


TANH = ["agent.network._target_=rl_lab.agents.networks.MLP", "agent.network.hidden=[16,16]",
        "agent.network.activation=tanh"]


def test_a_tanh_network_from_config_trains_reproducibly_on_the_generic_path():
    cfg = make_cfg("agent=dqn", *TANH, "runner.runs=2", "runner.episodes=4", "agent.batch_size=8", "schedule=constant")
    runs = [build(cfg) for _ in range(2)]
    results = [train(b, 4) for b in runs]
    agent = runs[0].agent
    assert not agent.net.hand and isinstance(agent.module(0).act, torch.nn.Tanh)
    assert agent.updates_R.min() > 5 and np.isfinite(agent.last_loss_R).all()
    np.testing.assert_array_equal(results[0].returns_RE, results[1].returns_RE)
    assert torch.equal(runs[0].agent.online, runs[1].agent.online)


def test_a_users_own_module_trains_and_resumes_bit_for_bit():
    net = {"_target_": f"{__name__}.UserQ", "width": 8}
    a, b = make_agent(runs=2, network=net, hidden=None), make_agent(runs=2, network=net, hidden=None)
    assert isinstance(a.module(1), UserQ) and not a.net.hand
    rng = np.random.default_rng(0)
    for _ in range(8):
        a.learn(transitions(rng, 2))
    b.load_checkpoint_state(a.checkpoint_state())
    for agent in (a, b):
        rng = np.random.default_rng(1)
        for _ in range(6):
            agent.learn(transitions(rng, 2))
    assert a.updates_R.tolist() == [11, 11]
    for name in ("online", "target", "adam_m", "adam_v", "adam_t"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("dueling", [False, True])
def test_the_automatic_hand_path_equals_the_generic_path_on_a_fixed_batch(dueling):
    """The preset's ReLU MLP runs the hand-written backward; agent.backprop=autograd runs the
    same network through torch.func. One update on the same batch: losses, gradients and
    parameters agree to float32 rounding (rtol 1e-6; without dueling they are bit-equal
    on this CPU)."""
    hand, generic = make_agent(runs=3, dueling=dueling, double=True), make_agent(runs=3, dueling=dueling, double=True,
                                                                             backprop="autograd")
    assert hand.net.hand and not generic.net.hand and torch.equal(hand.online, generic.online)
    mb = minibatch(3, 8)
    losses = [update_minibatch(agent, **mb, active_R=np.ones(3, bool)) for agent in (hand, generic)]
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-6)
    torch.testing.assert_close(hand.grad, generic.grad, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(hand.online, generic.online, rtol=1e-6, atol=1e-7)
    assert not torch.equal(hand.online, make_agent(runs=3, dueling=dueling).online)


def test_gradient_clipping_is_per_run():
    mb = minibatch(2, 8)
    mb["r"][0] *= 100  # run 0's gradient is large, run 1's is left under the limit
    plain, clipped = make_agent(runs=2), make_agent(runs=2, max_grad_norm=5.0)
    for agent in (plain, clipped):
        update_minibatch(agent, **mb, active_R=np.ones(2, bool))
    norms = plain.grad.norm(dim=1)
    assert norms[0] > 5.0 > norms[1]
    torch.testing.assert_close(clipped.grad[0], plain.grad[0] * 5.0 / (norms[0] + 1e-6), rtol=1e-5, atol=0)
    assert torch.equal(clipped.grad[1], plain.grad[1])


def test_network_keys_and_their_errors():
    cfg = make_cfg("agent=dqn", "agent.hidden=[32]")  # the shorthand for agent.network.hidden
    assert cfg.agent.network_spec()["hidden"] == [32]
    assert make_cfg("experiment=cartpole_dqn").agent.network_spec() == {
        "_target_": "rl_lab.agents.networks.MLP", "hidden": [128, 128], "activation": "relu"}
    user = [f"agent.network._target_={__name__}.UserQ", "~agent.network.hidden", "~agent.network.activation"]
    with pytest.raises(ConfigError, match="agent.hidden: is a shorthand for agent.network.hidden"):
        make_cfg("agent=dqn", *user, "agent.hidden=[8]")
    with pytest.raises(ConfigError, match=r"agent.network: no_such_pkg.Net\(n_inputs=4, n_outputs=2"):
        build(make_cfg("agent=dqn", "agent.network._target_=no_such_pkg.Net"))
    with pytest.raises(ConfigError, match="agent.network: .*UserQ.*unexpected keyword argument 'hidden'"):
        build(make_cfg("agent=dqn", f"agent.network._target_={__name__}.UserQ"))  # the MLP's keys left in
    with pytest.raises(ConfigError, match="agent.dueling=true puts the dueling head on rl_lab.agents.networks.MLP"):
        build(make_cfg("agent=dqn", *user, "agent.dueling=true"))
    with pytest.raises(ConfigError, match="agent.backprop"):
        make_cfg("agent=dqn", "agent.backprop=hand")
    assert isinstance(build(make_cfg("agent=dqn", *user, "+agent.network.width=4")).agent.module(0), UserQ)
