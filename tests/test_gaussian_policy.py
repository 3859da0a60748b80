"""Box actions for the policy agents: the diagonal Gaussian's log-probability and entropy
against ``torch.distributions.Normal``, the clipping (the env gets the clipped action, the
loss the log-probability of the unclipped sample), the learned state-independent log-std,
greedy = mean, reproducibility, neighbour independence, bit-identical resume, and the
runner's group-by-group path with float actions. Gymnasium's Pendulum-v1 (one Box
dimension, bounds +-2) is the env."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.vector import SyncVectorEnv

from rl_lab.agents.a2c import A2C
from rl_lab.agents.base import Agent, NormalStreams, Transitions, require_discrete
from rl_lab.kit.actor_critic import ActorCritic, policy_output
from rl_lab.kit.on_policy import OnPolicyAgent, evaluate_actions
from rl_lab.agents.ppo import PPO
from rl_lab.agents.reinforce import REINFORCE
from rl_lab.config import A2CConfig, PPOConfig, ReinforceConfig
from rl_lab.kit.distributions import entropy, gaussian_split, log_prob
from rl_lab.runner import Runner
from rl_lab.seeding import run_seeds, run_streams, sub_env_seeds
from tests.conftest import RecordedCheckpoints

AGENTS = {
    "ppo": (PPO, lambda **kw: PPOConfig(**{"n_steps": 16, "batch_size": 32, "n_epochs": 2, "ent_coef": 0.01, **kw})),
    "a2c": (A2C, lambda **kw: A2CConfig(**{"ent_coef": 0.01, **kw})),
    "reinforce": (REINFORCE, lambda **kw: ReinforceConfig(**{"n_steps": 64, "ent_coef": 0.01, **kw})),
}
BOX = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
OBS = gymnasium.spaces.Box(-np.inf, np.inf, (3,), np.float32)


class PendulumVector(SyncVectorEnv):
    """Pendulum-v1 sub-envs, each seeded by ``reset(seed=[...])``, with rl-lab's optional
    ``get_state``/``set_state`` (checkpoints): each pendulum's state, its RNG, its time-limit
    count, and the pending autoresets. ``actions`` records every batch the env was stepped with."""

    def __init__(self, n: int):
        super().__init__([lambda: gymnasium.make("Pendulum-v1")] * n)
        self.actions: list[np.ndarray] = []

    def step(self, actions):
        self.actions.append(np.array(actions))
        return super().step(actions)

    def get_state(self) -> dict:
        return {"state": [np.array(e.unwrapped.state, dtype=np.float64) for e in self.envs],
                "rng": [e.unwrapped.np_random.bit_generator.state for e in self.envs],
                "elapsed": [int(e._elapsed_steps) for e in self.envs], "autoreset": self._autoreset_envs.copy()}

    def set_state(self, saved: dict) -> None:
        for e, state, rng, elapsed in zip(self.envs, saved["state"], saved["rng"], saved["elapsed"], strict=True):
            e.unwrapped.state = np.array(state, dtype=np.float64)
            e.unwrapped.np_random.bit_generator.state = rng
            e._elapsed_steps = int(elapsed)
        self._autoreset_envs = np.array(saved["autoreset"], dtype=bool)


def pendulum(name="ppo", *, runs=2, envs=2, seed=0, **cfg):
    """A policy agent built as rl_lab.experiment.make_agent builds one, its Pendulum vector
    env, and the runs' seeds (rl_lab.seeding's streams)."""
    cls, config = AGENTS[name]
    seeds = run_seeds(seed, runs)
    _, rngs = run_streams(seeds)
    env = PendulumVector(runs * envs)
    agent = cls(config=config(**cfg), observation_space=env.single_observation_space,
                action_space=env.single_action_space, num_runs=runs, rngs=rngs, env_config=None, envs_per_run=envs)
    return agent, env, seeds, sub_env_seeds(seeds, envs)


def train(agent, env, seeds, env_seeds, steps, callbacks=()):
    runner = Runner(env=env, agent=agent, schedule=None, episodes=None, steps=steps, seeds=seeds, env_seeds=env_seeds,
                    callbacks=callbacks)
    return runner, runner.run()


def box_agent(*, runs=2, envs=1, seed=0, space=BOX, **cfg):
    """A PPO on a 2-d Box, no env (acting and losses only)."""
    seeds = run_seeds(seed, runs)
    return PPO(config=PPOConfig(**cfg), observation_space=OBS, action_space=space, num_runs=runs,
               rngs=run_streams(seeds)[1], env_config=None, envs_per_run=envs)


def set_log_std(agent, value):
    agent.net.views(agent.params)["dist.log_std"].copy_(torch.as_tensor(value, dtype=torch.float32))


# ------------------------------------------------------------------ the distribution
def test_log_prob_and_entropy_equal_torch_normal_with_the_run_axis():
    g = torch.Generator().manual_seed(0)
    R, B, A = 3, 7, 2
    mean, log_std = torch.randn(R, B, A, generator=g), 0.5 * torch.randn(R, A, generator=g)
    action = mean + 3.0 * torch.randn(R, B, A, generator=g)
    out = policy_output(mean, log_std)  # (R, B, 2A): the log-stds broadcast over the batch
    assert out.shape == (R, B, 2 * A)
    normal = torch.distributions.Normal(mean, log_std.exp().unsqueeze(1).expand(R, B, A))
    torch.testing.assert_close(log_prob(out, action), normal.log_prob(action).sum(-1))
    torch.testing.assert_close(entropy(out, gaussian=True), normal.entropy().sum(-1))
    # evaluate_actions picks the Gaussian for a float action, and passes the value through
    value = torch.randn(R, B, generator=g)
    logp, ent, v = evaluate_actions(lambda x: (out, value), torch.zeros(R, B, 3), action)
    torch.testing.assert_close(logp, normal.log_prob(action).sum(-1))
    torch.testing.assert_close(ent, normal.entropy().sum(-1))
    assert v is value
    # and the categorical for an integer one (logits as they are, no log-std)
    logits = torch.randn(R, B, 4, generator=g)
    index = torch.randint(0, 4, (R, B), generator=g)
    cat = torch.distributions.Categorical(logits=logits)
    logp, ent, _ = evaluate_actions(lambda x: (policy_output(logits, None), value), torch.zeros(R, B, 3), index)
    torch.testing.assert_close(logp, cat.log_prob(index))
    torch.testing.assert_close(ent, cat.entropy())
    torch.testing.assert_close(log_prob(logits, index), cat.log_prob(index))


def test_every_runs_gaussian_is_its_plain_actor_critics_mean_and_log_std():
    """The stacked forward's policy terms and gradients against Normal on each run's plain module."""
    agent = box_agent(runs=3)
    set_log_std(agent, [[0.3, -0.2], [0.0, 0.5], [-1.0, 0.1]])
    g = torch.Generator().manual_seed(1)
    obs, action = torch.randn(3, 9, 3, generator=g), 2.0 * torch.randn(3, 9, 2, generator=g)

    def loss(net, obs, action):
        logp, ent, _ = evaluate_actions(net, obs, action)
        return -(logp.mean(-1) + 0.1 * ent.mean(-1))

    loss_R, grad_RP, _ = agent.net.batched_value_and_grad(agent.params, loss, obs, action)
    grads = agent.net.module_views(grad_RP)
    for k in range(3):
        module = agent.net.run_module(agent.params, k)
        assert isinstance(module, ActorCritic) and module.dist.log_std.shape == (2,)
        normal = torch.distributions.Normal(module.actor(obs[k]), module.dist.log_std.exp())
        want = -(normal.log_prob(action[k]).sum(-1).mean() + 0.1 * normal.entropy().sum(-1).mean())
        want.backward()
        assert loss_R[k].item() == pytest.approx(want.item(), rel=1e-5)
        for name, p in module.named_parameters():
            if p.grad is not None:  # the critic takes no part in this loss
                np.testing.assert_allclose(grads[name][k].numpy(), p.grad.numpy(), rtol=1e-4, atol=1e-6, err_msg=name)
        assert grads["dist.log_std"][k].abs().min() > 0


# ------------------------------------------------------------------ clipping
def test_the_env_steps_clipped_actions_and_the_loss_sees_the_unclipped_sample():
    agent, env, seeds, env_seeds = pendulum("ppo", n_steps=8, batch_size=16)
    set_log_std(agent, np.log(3.0))  # std 3 on bounds of +-2: many samples fall outside
    seen = []
    update, loss_fn = agent.update, agent.learner.loss_fn

    def recording_update():
        rollout = {k: v.copy() for k, v in agent.rollout.data.items()}
        seen.append({"buf": rollout, "ro": agent.rollout_tensors(), "params": agent.params.clone(), "args": []})
        update()

    def recording_loss(net, *args):
        seen[-1]["args"].append(args[1].detach().clone())  # the minibatch's actions, as the loss gets them
        return loss_fn(net, *args)

    agent.update, agent.learner.loss_fn = recording_update, recording_loss
    train(agent, env, seeds, env_seeds, steps=16)  # one rollout of 8 vector steps x 2 envs
    first = seen[0]
    stored = first["buf"]["action"]  # (R, T, E, A), what act returned
    assert stored.dtype == np.float32 and stored.shape == (2, 8, 2, 1)
    outside = np.abs(stored) > 2.0
    assert outside.sum() >= 4
    # the env got every sample clipped to [-2, 2], the rollout kept it unclipped
    stepped = np.stack(env.actions[:8])  # (T, N, A), sub-env n = run n // E, env n % E
    np.testing.assert_array_equal(stepped, np.clip(stored.transpose(1, 0, 2, 3).reshape(8, 4, 1), -2.0, 2.0))
    # the rollout's log-probabilities are Normal's of the unclipped samples, not of the clipped ones
    ro = first["ro"]
    for k in range(2):
        module = agent.net.run_module(first["params"], k)
        obs = torch.as_tensor(first["buf"]["obs"][k].reshape(16, 3))
        normal = torch.distributions.Normal(module.actor(obs).detach(), module.dist.log_std.detach().exp())
        a = torch.as_tensor(stored[k].reshape(16, 1))
        unclipped = normal.log_prob(a).sum(-1)
        clipped = normal.log_prob(a.clamp(-2.0, 2.0)).sum(-1)
        torch.testing.assert_close(ro["logp"][k], unclipped)
        cut = torch.as_tensor(outside[k].reshape(16))
        assert (ro["logp"][k][cut] - clipped[cut]).abs().min() > 1e-3
    # and the loss's minibatches carry the unclipped samples
    minibatches = torch.cat([a.reshape(-1) for a in first["args"]])
    assert minibatches.abs().max() > 2.0
    assert set(minibatches.tolist()) <= set(stored.reshape(-1).tolist())


def test_the_group_by_group_path_clips_r_by_a_float_actions():
    """A value-style agent (no steps_all_envs) returning (R, A) floats, E = 2: each group steps
    clipped and learns unclipped."""
    class Wild(Agent):
        action_spaces = ("discrete", "box")

        def __init__(self, **kw):
            super().__init__(**kw)
            self.rows, self.calls = [], 0

        def act(self, obs_RO, epsilon_R):
            self.calls += 1
            return np.full((self.num_runs, 1), 5.0 * (-1) ** self.calls)  # +-5, outside [-2, 2]

        def learn(self, batch):
            self.rows.append(np.array(batch.action_R))

    seeds = run_seeds(0, 2)
    env = PendulumVector(4)
    agent = Wild(config=None, observation_space=env.single_observation_space, action_space=env.single_action_space,
                 num_runs=2, rngs=run_streams(seeds)[1])
    Runner(env=env, agent=agent, schedule=lambda n: np.zeros(len(n)), episodes=None, steps=6, seeds=seeds,
           env_seeds=sub_env_seeds(seeds, 2)).run()
    assert all(row.shape == (2, 1) and np.abs(row).max() == 5.0 for row in agent.rows)
    np.testing.assert_array_equal(np.stack(env.actions), np.tile([[-2.0], [2.0]], (len(env.actions), 2, 1)))


# ------------------------------------------------------------------ parameters and acting
@pytest.mark.parametrize("cfg", [{}, {"ortho_init": False}, {"share_trunk": True}])
def test_log_std_starts_at_zero_and_is_learned(cfg):
    agent, env, seeds, env_seeds = pendulum("ppo", runs=2, **cfg)
    log_std = agent.net.views(agent.params)["dist.log_std"]
    assert log_std.shape == (2, 1)
    assert (log_std == 0.0).all()
    train(agent, env, seeds, env_seeds, steps=64)
    assert agent.updates >= 1
    assert (log_std != 0.0).all()  # every run's moved
    assert "dist.log_std" in agent.torch_state_dict(0)


def test_greedy_plays_the_mean_and_act_samples_mean_plus_std_z():
    agent = box_agent(runs=2, envs=3)
    set_log_std(agent, [[0.4, -0.3], [-0.1, 0.2]])
    obs = np.random.default_rng(0).normal(size=(2, 3, 3)).astype(np.float32)
    # the acting stream is the second of three children of each run's generator
    mirror = NormalStreams([rng.spawn(3)[1] for rng in run_streams(run_seeds(0, 2))[1]], per_step=3 * 2,
                           block=4096 // 6)
    for _ in range(3):
        greedy, action = agent.greedy(obs), agent.act(obs, np.zeros(2))
        assert greedy.dtype == np.float32 and action.dtype == np.float32
        assert greedy.shape == action.shape == (2, 3, 2)
        z = mirror.next().reshape(2, 3, 2)
        for k in range(2):
            module = agent.net.run_module(agent.params, k)
            mean = module.actor(torch.as_tensor(obs[k])).detach().numpy()
            std = module.dist.log_std.detach().exp().numpy()
            np.testing.assert_allclose(greedy[k], mean, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(action[k], mean + std * z[k], rtol=1e-5, atol=1e-6)
    # (R, ...) observations: one env per run, (R, A) actions
    one = box_agent(runs=2, envs=1)
    assert one.act(obs[:, 0], np.zeros(2)).shape == one.greedy(obs[:, 0]).shape == (2, 2)


def test_same_seed_same_actions_different_seed_differs():
    obs = np.random.default_rng(1).normal(size=(2, 2, 3)).astype(np.float32)
    a, b, c = box_agent(envs=2), box_agent(envs=2), box_agent(envs=2, seed=5)
    acts = [np.stack([x.act(obs, np.zeros(2)) for _ in range(5)]) for x in (a, b, c)]
    np.testing.assert_array_equal(acts[0], acts[1])
    assert not np.array_equal(acts[0], acts[2])
    assert not np.array_equal(acts[0][:, 0], acts[0][:, 1])  # the runs of a batch differ too


# ------------------------------------------------------------------ runs
@pytest.mark.parametrize("name", sorted(AGENTS))
def test_a_runs_numbers_do_not_depend_on_its_neighbours(name, one_torch_thread):
    """Run 2 of seeds 0-2 is run 1 of seeds 1-2, actions (returns) and parameters bit for bit, as
    tests/test_ppo.py checks the Discrete case (a batch of one run can take other kernels, so
    the comparison is between batches of two and more)."""
    steps = 800 if name == "reinforce" else 400  # REINFORCE learns from whole episodes (200 steps)
    three, *rest3 = pendulum(name, runs=3)
    _, res3 = train(three, *rest3, steps=steps)
    two, *rest2 = pendulum(name, runs=2, seed=1)
    _, res2 = train(two, *rest2, steps=steps)
    assert three.updates >= 2
    np.testing.assert_array_equal(res3.returns_RE[2], res2.returns_RE[1])
    np.testing.assert_array_equal(three.params[2].numpy(), two.params[1].numpy())
    assert not np.array_equal(three.params[1].numpy(), three.params[2].numpy())


@pytest.mark.parametrize("name", sorted(AGENTS))
def test_resume_mid_rollout_is_bit_identical(name, tmp_path, one_torch_thread):
    steps, cfg = 800, {"n_steps": 6} if name == "a2c" else {}  # A2C's 5 divides 200
    ref, *rest = pendulum(name, **cfg)
    _, reference = train(ref, *rest, steps=steps)
    first, *rest = pendulum(name, **cfg)
    checkpoints = RecordedCheckpoints(tmp_path, every=2)  # at vector step 200 (and 400): mid-rollout
    train(first, *rest, steps=steps, callbacks=[checkpoints])
    state = checkpoints.saved[0]
    assert state["agent"]["updates"] >= 1 and state["agent"]["rollout_pos"] != 0
    assert state["agent"]["rollout"]["action"].dtype == np.float32
    again, env, seeds, env_seeds = pendulum(name, **cfg)
    resumed = Runner(env=env, agent=again, schedule=None, episodes=None, steps=steps, seeds=seeds, env_seeds=env_seeds)
    resumed.restore(state)
    result = resumed.run()
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    np.testing.assert_array_equal(again.params.numpy(), ref.params.numpy())


@pytest.mark.parametrize("name,cfg", [("ppo", {}), ("a2c", {}), ("reinforce", {}), ("a2c", {"share_trunk": True}),
                                      ("reinforce", {"baseline": False})])
def test_each_agent_runs_on_pendulum_with_finite_numbers(name, cfg, one_torch_thread):
    agent, env, seeds, env_seeds = pendulum(name, **cfg)
    before = agent.params.clone()
    _, result = train(agent, env, seeds, env_seeds, steps=600)  # REINFORCE: its update at vector step 256
    assert agent.updates >= 1 and (result.episodes_R >= 2).all()
    assert np.isfinite(result.returns_RE).all() and torch.isfinite(agent.params).all()
    assert not torch.equal(before, agent.params)
    for k in range(2):  # every run learned
        assert not torch.equal(before[k], agent.params[k])


# ------------------------------------------------------------------ spaces
def test_the_spaces_a_policy_agent_accepts():
    assert Agent.action_spaces == ("discrete",)
    assert OnPolicyAgent.action_spaces == PPO.action_spaces == ("discrete", "box")
    with pytest.raises(ValueError, match=r"acts in Discrete and 1-D Box action spaces; env's action space is Box"):
        box_agent(space=gymnasium.spaces.Box(-1.0, 1.0, (2, 2), np.float32))
    with pytest.raises(ValueError, match="infinite bounds"):
        box_agent(space=gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float32))
    with pytest.raises(ValueError, match="env's action space is MultiBinary"):
        box_agent(space=gymnasium.spaces.MultiBinary(3))
    with pytest.raises(ValueError, match=r"^agent 'dqn' acts in Discrete action spaces; env's action space is Box"):
        require_discrete(BOX, "dqn")
    assert box_agent(space=gymnasium.spaces.Discrete(3)).action_shape == ()
    mean, log_std = gaussian_split(torch.arange(4.0))
    assert mean.tolist() == [0.0, 1.0] and log_std.tolist() == [2.0, 3.0]


def test_a_box_rollout_stores_what_learn_got():
    agent = box_agent(runs=2, envs=2, n_steps=4, batch_size=8)
    obs = np.zeros((2, 2, 3), np.float32)
    action = np.array([[[3.0, -4.0], [0.5, 0.25]], [[-1.5, 9.0], [0.0, 1.0]]], np.float32)
    one = np.ones((2, 2), bool)
    agent.learn(Transitions(obs, action, np.zeros((2, 2)), obs, ~one, ~one, one))
    np.testing.assert_array_equal(agent.rollout.data["action"][:, 0], action)


def test_scale_actions_maps_the_policys_unit_box_onto_the_envs_bounds():
    """agent.scale_actions: the same seed's policy, in [-1, 1] units, times the half-range (DPOAC's
    continuous force: [-30, 30] N, center 0); the rollout stores the policy's own units."""
    from rl_lab.agents.base import Transitions
    from rl_lab.experiment import build
    from tests.conftest import make_cfg

    base = ["env=dpoac", "env.force_levels=null", "agent=ppo", "runner.runs=2", "agent.n_steps=4"]
    plain, scaled = (build(make_cfg(*base, f"agent.scale_actions={flag}")).agent for flag in ("false", "true"))
    obs = np.random.default_rng(0).uniform(-0.1, 0.1, size=(2, 6)).astype(np.float32)
    a_plain, a_scaled = plain.act(obs, np.ones(2)), scaled.act(obs, np.ones(2))
    np.testing.assert_allclose(a_scaled, 30.0 * a_plain, rtol=1e-6)
    np.testing.assert_allclose(scaled.greedy(obs), 30.0 * plain.greedy(obs), rtol=1e-6)
    scaled.learn(Transitions(obs, a_scaled, np.ones(2), obs, np.zeros(2, bool), np.zeros(2, bool), np.ones(2, bool)))
    np.testing.assert_allclose(scaled.rollout.data["action"][:, 0, 0], a_plain, rtol=1e-6)
