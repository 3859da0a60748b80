"""DQN for all R runs at once: R networks, R replay buffers, one batched update.

The CartPole article (Takashi Hasegawa, "Introduction to Reinforcement
Learning for Robot Developers", its section "Practical Implementation of
Learning Using the DQN Algorithm"; DQN itself is Mnih et al. 2013,
https://arxiv.org/abs/1312.5602) trains a Q-network Q(s, a; theta) with

    L(theta) = E[(y - Q(s, a; theta))^2],   y = r + gamma max_a' Q(s', a'; theta^-)

one gradient step per environment step on a minibatch of 32 from a replay
buffer of 10,000, Adam with lr 5e-4, gamma 0.98, a 2 x 128 ReLU MLP, and the
target network theta^- synced after every 20th episode. Its update is fed
``terminated`` only, so a time-limit truncation bootstraps. The overview
"Reinforcement Learning: An Evolution from Games to Real-World Impact"
(sec. 16) adds the options implemented here:

* Double DQN (van Hasselt, Guez and Silver 2016, https://arxiv.org/abs/1509.06461):
  y = r + gamma Q(s', argmax_a' Q(s', a'; theta); theta^-)
* dueling (Wang et al. 2016, https://arxiv.org/abs/1511.06581):
  Q(s, a) = V(s) + A(s, a) - (1/|A|) sum_a' A(s, a')

plus a Huber loss, soft (Polyak) target updates and a linear step-size decay.

**Batching.** The network is an ordinary module for one run, chosen in config
(``agent.network``, a Hydra ``_target_``; the default is the article's 2 x 128
ReLU :class:`~rl_lab.agents.networks.MLP`). The agent keeps R copies of its
parameters in one flat ``(R, P)`` tensor on the batched layer of
:mod:`rl_lab.batched.stacked`, so a step costs a handful of kernels whatever R
is. A plain ReLU MLP runs the layer's hand-written batched forward and
backward (``ReluMLPStack``, one ``baddbmm`` per layer); any other network runs
``torch.func`` (vmap over the runs + grad) with the same numbers up to float
rounding (``agent.backprop=autograd`` forces that path). The stacked loss is
the *sum* of the per-run mean losses, so run k's gradient is exactly its own
loss's gradient (no 1/R, no cross terms). Adam is the kit's (:class:`rl_lab.kit.optim.Adam`):
R independent Adams with per-run step counts and step sizes, so a run that does
not update at a step (masked, or its buffer not yet holding a batch) keeps its
parameters, moments and step count bit for bit. ``agent.max_grad_norm`` clips
each run's gradient norm on its own.

**Processes.** :class:`Learner` (DQN's targets and loss on
:class:`rl_lab.batched.regression.TDStep`) is the gradient step for a range of runs (the
``step`` that :class:`rl_lab.batched.workers.RunRangeStep` asks for). With
``agent.workers`` > 1 its tensors live in shared memory and the forked helper
processes of :class:`rl_lab.batched.workers.UpdatePool` run it on their share
of the runs at the same time as this one; the numbers do not change. A run
whose loss is not finite takes no step and is reported (``DivergenceError``);
the other runs step as usual, so no run's trajectory depends on another's
divergence.

**Randomness.** Each run's generator is split (``Generator.spawn``) into an
init stream (``StackedModule.init_flat``: ``nn.Linear``/``nn.ConvNd`` weights drawn
in numpy as torch's default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), other
modules by their ``reset_parameters()`` under a seeded ``torch.random.fork_rng``),
an exploration stream and a replay
sampling stream, each read in per-run blocks (:class:`UniformStreams`), so run
k's numbers never depend on the other runs, nor on the device.

**Replay.** One preallocated ``(R, capacity, 2 O + 3)`` tensor per agent: each
row packs (s, a, r, s', terminated), so a step writes one row per run and a
minibatch is one ``index_select``. Sampling is uniform with replacement over
the filled slots (the article's ``random.sample`` draws without replacement;
at 32 of up to 10,000 the difference is a duplicate in ~5% of batches).

**Prioritized replay** (``agent.prioritized``; Schaul et al. 2016, https://arxiv.org/abs/1511.05952,
proportional): each run's priorities are a row of one batched sum tree
(:class:`rl_lab.kit.prioritized.PrioritizedReplay`, numpy float64, vectorised over
runs and minibatch, a loop over the tree's levels only). A minibatch is Schaul's
stratified draw, from a fourth child stream per run (the other three are as without
it); each sample's loss is weighted by w_i = (N P(i))^-beta / max_batch w, beta
the schedule ``agent.per_beta`` over the run's env steps (Schaul et al.: 0.4 -> 1); the step's TD errors (computed with the loss, before the Adam step) set
the samples' new priorities (|delta| + eps)^alpha, and a stored transition gets the
run's largest priority so far. The weights and TD errors pass through two ``(R, B)``
tensors of the learner, so ``agent.workers`` computes the same numbers. Without it
DQN's numbers are the same as before it existed, bit for bit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from torch import nn

from rl_lab.agents.base import DivergenceError, Transitions, UniformStreams, mlp_parameters, require_discrete
from rl_lab.agents.networks import MLP, QNetwork, NetworkError, build_network, network_target
from rl_lab.agents.value_based import ValueBasedAgent
from rl_lab.batched.numerics import flush_denormals
from rl_lab.batched.regression import TDStep
from rl_lab.batched.stacked import StackedModule, resolve_device, stack_module
from rl_lab.batched.workers import UpdatePool, update_workers
from rl_lab.config import DQNConfig
from rl_lab.kit.optim import Adam
from rl_lab.kit.prioritized import PrioritizedReplay
from rl_lab.kit.target import hard_copy_, polyak_
from rl_lab.schedules import make_schedule

SAMPLE_BLOCK = 512  # replay-index uniforms drawn per run at a time (R x 512 x batch doubles)


def q_module(cfg: DQNConfig, n_obs: int, n_actions: int) -> nn.Module:
    """Run 0's Q-network as a plain module: ``agent.network`` built with ``n_inputs=n_obs``,
    ``n_outputs=n_actions`` (:func:`rl_lab.agents.networks.build_network`). With
    ``agent.dueling`` the network must be rl-lab's MLP; its trunk then gets the dueling
    heads (:class:`QNetwork`). A user's own module that wants a dueling head has it in its
    own forward (its output is Q)."""
    spec = cfg.network_spec()
    if not cfg.dueling:
        return build_network(spec, n_inputs=n_obs, n_outputs=n_actions)
    target = network_target(spec)
    if target not in (f"{MLP.__module__}.MLP", f"{QNetwork.__module__}.QNetwork"):
        raise NetworkError(f"agent.dueling=true puts the dueling head on rl_lab.agents.networks.MLP; "
                           f"agent.network._target_={target}: give that module its own dueling head (forward returns Q)")
    args = {k: v for k, v in spec.items() if not k.startswith("_")}
    return build_network({**args, "_target_": f"{__name__}.dueling_mlp"}, n_inputs=n_obs, n_outputs=n_actions)


def dueling_mlp(*, n_inputs: int, n_outputs: int, **mlp_args: Any) -> QNetwork:
    """The dueling :class:`QNetwork` on the trunk ``MLP(n_inputs, n_outputs, **mlp_args)`` would have."""
    return QNetwork(n_inputs, n_outputs, dueling=True, **mlp_args)


class Learner(TDStep):
    """DQN's loss, on :class:`rl_lab.batched.regression.TDStep`'s gradient step for a range of
    runs (the replay rows, the active runs, the per-run gradient and Adam, ``agent.workers``'
    share): its targets and its per-sample loss of the TD errors."""

    def __init__(self, cfg: DQNConfig, net: StackedModule, tensors: dict[str, torch.Tensor], optimizer: Adam):
        super().__init__(net, tensors, optimizer, max_grad_norm=cfg.max_grad_norm)
        self.cfg = cfg

    def targets(self, r, s2, term, online: torch.Tensor | None = None, target: torch.Tensor | None = None) -> torch.Tensor:
        """y = r + gamma (1 - terminated) max_a' Q(s', a'; theta^-)  (Double: the online argmax)."""
        online = self.online if online is None else online
        target = self.target if target is None else target
        q_next_RBA = self.net.forward(self.net.views(target), s2)
        if self.cfg.double:
            a_star = self.net.forward(self.net.views(online), s2).argmax(dim=-1, keepdim=True)
            q_next = q_next_RBA.gather(-1, a_star).squeeze(-1)
        else:
            q_next = q_next_RBA.max(dim=-1).values
        return r + self.cfg.gamma * (1.0 - term) * q_next

    def loss_of_td(self, td: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample losses of the TD errors ``td``, and their slope in Q(s, a)."""
        if self.cfg.loss == "huber":  # 0.5 td^2 within delta, delta (|td| - delta/2) beyond; slope clip(td)
            delta = self.cfg.huber_delta
            abs_td = td.abs()
            return torch.where(abs_td < delta, 0.5 * td.square(), delta * (abs_td - 0.5 * delta)), td.clamp(-delta, delta)
        return td.square(), 2.0 * td  # the article's MSE, (y - Q(s, a))^2


class DQN(ValueBasedAgent):
    """DQN (article defaults), R runs trained together; see the module docstring."""

    max_threads = None  # every core of the job: its batched products are large enough, and its workers set their own

    @classmethod
    def memory_bytes(cls, *, config: DQNConfig, observation_space: Any, action_space: Any, num_runs: int,
                     **kwargs: Any) -> int:
        n_obs, n_actions = int(np.prod(observation_space.shape)), int(getattr(action_space, "n", 1))
        replay = config.buffer_size * (2 * n_obs + 3) * 4  # float32 rows [s, a, r, s', terminated]
        sampling = SAMPLE_BLOCK * config.batch_size * 8  # the replay-index uniforms
        # online, target, Adam's two moments and the gradient, float32
        weights = 5 * 4 * mlp_parameters(config.network_spec(), n_obs, n_actions)
        return super().memory_bytes(num_runs=num_runs) + num_runs * (replay + sampling + weights)

    def __init__(self, *, config: DQNConfig, observation_space, action_space, num_runs, rngs, env_config=None):
        # three independent child streams per run: weights, exploration, replay sampling, and with
        # agent.prioritized a fourth, its stratified draws (the first three are the same either way;
        # spawning draws nothing from the generators, so the order against super() is free)
        rngs = list(rngs)
        children = [rng.spawn(4 if config.prioritized else 3) for rng in rngs]
        super().__init__(config=config, observation_space=observation_space, action_space=action_space,
                         num_runs=num_runs, rngs=rngs, env_config=env_config,
                         explore_rngs=[ch[1] for ch in children])
        self.device = resolve_device(config.device)
        self.n_actions = require_discrete(action_space, "dqn")
        self.n_obs = int(np.prod(observation_space.shape))
        self.cfg = config
        self._lr_schedule = make_schedule(config.lr, "agent.lr")
        self._beta_schedule = make_schedule(config.per_beta, "agent.per_beta")
        R, C, O = num_runs, config.buffer_size, self.n_obs  # memory: checked before (memory_bytes)
        module = q_module(config, O, self.n_actions)
        try:
            self.net = stack_module(module, num_runs=R, device=self.device, backprop=config.backprop)
            self.online = self.net.init_flat([ch[0] for ch in children])
        except ValueError as exc:  # a module the stack cannot hold or initialise per run
            raise NetworkError(f"agent.network: {exc}") from exc
        self.target = self.online.clone()  # theta^- starts as theta
        # per-run Adam (rl_lab.kit.optim): moments, step counts t and the gradient buffer, d(sum of
        # per-run losses)/d(online), filled each update
        self.adam = Adam(self.online, lr=config.lr, net=self.net, eps=config.adam_eps)
        self.adam_m, self.adam_v, self.adam_t, self.grad = (self.adam.exp_avg, self.adam.exp_avg_sq, self.adam.steps,
                                                            self.adam.grads)
        self._sample = UniformStreams([ch[2] for ch in children], per_step=config.batch_size, block=SAMPLE_BLOCK)
        # replay rows: [s (O), a, r, s' (O), terminated]
        self.width = 2 * O + 3
        self.replay = torch.zeros(R * C, self.width, device=self.device)
        tensors = {name: getattr(self, name) for name in Learner.TENSORS}
        self.per, self._per_sample = None, None
        if config.prioritized:  # the priorities (rl_lab/kit/prioritized.py), their stream, the step's weights and TD errors
            self.per = PrioritizedReplay(R, C, alpha=config.per_alpha, eps=config.per_eps)
            self._per_sample = UniformStreams([ch[3] for ch in children], per_step=config.batch_size, block=SAMPLE_BLOCK)
            tensors |= {name: torch.zeros(R, config.batch_size, device=self.device) for name in Learner.PER_TENSORS}
        self.workers = update_workers(config.workers, R, self.device, tensors)
        if self.workers > 1:
            for t in tensors.values():  # before any view of them is taken
                t.share_memory_()
        self.net.keep_views(self.online, self.target, self.grad)  # after share_memory_: views of the final storage
        self.learner = Learner(config, self.net, tensors, self.adam)
        self._pool = None  # the helper processes, started at the first update (rl_lab.batched.workers)
        self._loss_R = np.full(R, np.nan)
        self.pos_R = np.zeros(R, dtype=np.int64)  # next slot to write
        self.size_R = np.zeros(R, dtype=np.int64)  # filled slots
        self.updates_R = np.zeros(R, dtype=np.int64)  # gradient steps taken (Adam's t)
        self.env_steps_R = np.zeros(R, dtype=np.int64)  # transitions stored
        self.episodes_R = np.zeros(R, dtype=np.int64)  # finished episodes
        self._row0_R = np.arange(R, dtype=np.int64) * C
        self.last_loss_R = np.full(R, np.nan)  # the latest loss of each run (diagnostics)

    # ---------------------------------------------------------------- acting
    def _q(self, flat: torch.Tensor, obs: np.ndarray) -> torch.Tensor:
        # a copy: the env's observation buffer may be read-only (torch warns on those)
        x = torch.as_tensor(np.array(obs, dtype=np.float32), device=self.device)
        with torch.no_grad():
            return self.net.forward(self.net.views(flat), x)

    def action_values(self, obs_RO: np.ndarray) -> torch.Tensor:
        # a float32 tensor on the agent's device: greedy is then torch's argmax there
        # (the article's), and act copies the (R, A) values to numpy for epsilon_greedy
        return self._q(self.online, obs_RO.reshape(self.num_runs, 1, self.n_obs))[:, 0]

    @property
    def greedy_rows_exact(self) -> bool:
        # the hand-written ReLU MLP computes single rows bit for bit (ReluMLPStack.forward_rows)
        return self.net.hand

    def greedy_of_run(self, k: int, obs_NO: np.ndarray) -> np.ndarray:
        """Run k's greedy actions at N observations, each row's Q values computed as for that
        observation alone (:meth:`ReluMLPStack.forward_rows`)."""
        if not self.net.hand:
            raise NotImplementedError("greedy_rows needs the hand-written ReLU MLP path (agent.backprop=auto)")
        x = torch.as_tensor(np.asarray(obs_NO, dtype=np.float32).reshape(-1, self.n_obs), device=self.device)
        with torch.no_grad():
            return self.net.forward_rows(self.net.views(self.online), k, x).argmax(dim=-1).cpu().numpy()

    def q_values(self, obs_RNO: np.ndarray) -> np.ndarray:
        return self._q(self.online, obs_RNO).cpu().numpy().astype(np.float64)

    # -------------------------------------------------------------- learning
    def _store(self, batch: Transitions, rows: np.ndarray) -> None:
        O = self.n_obs
        packed = np.empty((rows.size, self.width), dtype=np.float32)
        packed[:, :O] = batch.obs_RO[rows].reshape(rows.size, O)
        packed[:, O] = batch.action_R[rows]
        packed[:, O + 1] = batch.reward_R[rows]
        packed[:, O + 2 : 2 * O + 2] = batch.next_obs_RO[rows].reshape(rows.size, O)
        packed[:, 2 * O + 2] = batch.terminated_R[rows]
        slot = torch.as_tensor(self._row0_R[rows] + self.pos_R[rows], device=self.device)
        self.replay.index_copy_(0, slot, torch.as_tensor(packed, device=self.device))
        if self.per is not None:  # a new transition gets the run's largest priority so far
            self.per.add(rows, self.pos_R[rows])
        self.pos_R[rows] = (self.pos_R[rows] + 1) % self.cfg.buffer_size
        self.size_R[rows] = np.minimum(self.size_R[rows] + 1, self.cfg.buffer_size)

    def _targets(self, r, s2, term) -> torch.Tensor:
        return self.learner.targets(r, s2, term)

    def losses(self, s, a, r, s2, term, runs: torch.Tensor | None = None) -> torch.Tensor:
        """Per-run mean losses on minibatches ``(R, B, ...)`` (or ``(n, B, ...)`` of the
        runs ``runs``); fills ``self.grad`` (see :meth:`Learner.losses`)."""
        return self.learner.losses(s, a, r, s2, term, runs=runs)

    def _lr(self, t_R: np.ndarray) -> np.ndarray:
        """Step size at each run's update number t (0-based), or at its env steps (``agent.lr.unit``)."""
        return self._lr_schedule(t_R if self._lr_schedule.unit == "updates" else self.env_steps_R)

    def _count_step(self, active_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """This update's step sizes and Adam step counts; advances the active runs' counts
        (the Adam step writes them into ``adam_t`` for the runs that step)."""
        lr_R = self._lr(self.updates_R)
        self.updates_R = self.updates_R + active_R
        return lr_R, self.updates_R

    def _settle(self, active_R: np.ndarray, loss_R: np.ndarray) -> np.ndarray:
        """Records the losses; a run whose loss is not finite took no step (its counts go
        back) and is reported as diverged."""
        bad = active_R & ~np.isfinite(loss_R)
        self.last_loss_R = np.where(active_R & ~bad, loss_R, self.last_loss_R)
        if bad.any():
            self.updates_R = self.updates_R - bad  # adam_t: never advanced for them
            raise DivergenceError(runs=np.flatnonzero(bad), quantity="dqn loss")
        return loss_R

    def _sync_target(self, runs_R: np.ndarray) -> None:
        if not runs_R.any():
            return
        mask = torch.as_tensor(runs_R, device=self.device)
        if self.cfg.tau == 1.0:
            hard_copy_(self.target, self.online, mask)
        else:  # Polyak: theta^- <- tau theta + (1 - tau) theta^-
            polyak_(self.target, self.online, self.cfg.tau, mask)

    def learn(self, batch: Transitions) -> None:
        # drawn every call, whatever the masks: run k's stream position depends on its own steps only
        u_RB = self._sample.next()
        if self.per is not None:  # prioritized: the stratified draws come from their own stream
            u_RB = self._per_sample.next()
        mask_R = np.asarray(batch.mask_R, dtype=bool)
        rows = np.flatnonzero(mask_R)
        if rows.size == 0:
            return
        self._store(batch, rows)
        self.env_steps_R[rows] += 1
        # the article: one gradient step per env step once the buffer holds a batch
        active_R = mask_R & (self.size_R >= self.cfg.batch_size)
        if active_R.any():
            with flush_denormals():  # dead ReLU units' Adam moments would slow every update (rl_lab.batched.numerics)
                self._update(u_RB, active_R)
        if self.cfg.target_update == "steps":
            self._sync_target(mask_R & (self.env_steps_R % self.cfg.target_every == 0))

    def per_beta(self, env_steps_R: np.ndarray) -> np.ndarray:
        """Prioritized replay's beta after ``env_steps_R`` transitions of each run (``agent.per_beta``)."""
        return self._beta_schedule(env_steps_R)

    def _update(self, u_RB: np.ndarray, active_R: np.ndarray) -> None:
        if self.per is None:
            # uniform indices over each run's filled slots, from that run's own stream
            idx_RB = np.minimum((u_RB * self.size_R[:, None]).astype(np.int64), np.maximum(self.size_R - 1, 0)[:, None])
        else:  # proportional to the priorities, each sample's loss weighted (rl_lab/kit/prioritized.py)
            idx_RB, w_RB = self.per.sample(u_RB, self.size_R, self.per_beta(self.env_steps_R))
            self.learner.per_w.copy_(torch.as_tensor(w_RB.astype(np.float32), device=self.device))
        rows_RB = idx_RB + self._row0_R[:, None]
        lr_R, t_R = self._count_step(active_R)
        if self.workers > 1:
            if self._pool is None:
                self._pool = UpdatePool(self.learner, num_runs=self.num_runs, workers=self.workers,
                                        batch_size=self.cfg.batch_size)
            # the helpers take their runs' share while this process computes its own
            self._pool.step(rows_RB, active_R, lr_R, t_R, self._loss_R)
        else:
            self.learner.step(0, self.num_runs, rows_RB, active_R, lr_R, t_R, self._loss_R)
        if self.per is not None:  # the runs that stepped: their samples' priorities from the new |TD errors|
            runs = np.flatnonzero(active_R & np.isfinite(self._loss_R))
            td = self.learner.per_td.cpu().numpy()
            self.per.update(runs, idx_RB[runs], np.abs(td[runs]))
        self._settle(active_R, self._loss_R)

    def update_minibatch(self, s, a, r, s2, term, active_R: np.ndarray, runs: np.ndarray | None = None) -> np.ndarray:
        """One gradient step of every active run on its minibatch ``(R, B, ...)``
        (``a`` int64, ``term`` 1.0 where the episode terminated). Inactive runs (buffer
        short of a batch, masked) are computed too, for fixed shapes, and then left out
        of the Adam step, so nothing reaches their parameters. With ``runs`` (the active
        runs' indices), the minibatches hold those runs only and nothing else is computed.
        Returns the losses ``(R,)`` (NaN for runs not computed)."""
        lr_R, t_R = self._count_step(active_R)
        loss_np = np.full(self.num_runs, np.nan)
        if runs is None:
            loss_np[:] = self.losses(s, a, r, s2, term).cpu().numpy()
        else:
            sel = torch.as_tensor(runs, device=self.device)
            loss_np[runs] = self.losses(s, a, r, s2, term, runs=sel).cpu().numpy()
        self.learner.adam(0, self.num_runs, active_R & np.isfinite(loss_np), lr_R, t_R)
        return self._settle(active_R, loss_np)

    def close(self) -> None:
        """Stops the update helpers (``agent.workers``); the agent still acts afterwards."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def end_episodes(self, done_R: np.ndarray) -> None:
        done_R = np.asarray(done_R, dtype=bool)
        self.episodes_R += done_R
        if self.cfg.target_update == "episodes":
            # the article syncs after every 20th episode of the run
            self._sync_target(done_R & (self.episodes_R % self.cfg.target_every == 0))
        runs = np.flatnonzero(done_R)
        bad = ~torch.isfinite(self.online.index_select(0, torch.as_tensor(runs, device=self.device))).all(dim=1)
        if bad.any():
            raise DivergenceError(runs=runs[bad.cpu().numpy()], quantity="dqn weights")

    # ---------------------------------------------------------------- state
    PREFIXES = ("", "target.", "adam_m.", "adam_v.")  # online weights keep the module's own names

    def state_dict(self) -> dict[str, Any]:
        """CPU torch tensors with the run axis first, in the module's layout: the online
        weights under the network's own parameter names (the default MLP's
        ``trunk.0.weight``: ``(R, 128, 4)``), the target's as ``target.<name>``, Adam's
        moments as ``adam_m.<name>``/``adam_v.<name>``; numpy per-run counters
        (``updates_R`` is Adam's t); and the exploration and replay-sampling stream
        positions (full batch only). Run k's rows are the network's state_dict plus
        extras, so a saved run loads with ``net.load_state_dict(torch.load(path,
        weights_only=True), strict=False)``. The replay buffer is not included."""
        out: dict[str, Any] = {}
        for prefix, flat in zip(self.PREFIXES, (self.online, self.target, self.adam_m, self.adam_v)):
            out |= self.net.batch_state_dict(flat, prefix)
        out |= {"updates_R": self.updates_R.copy(), "env_steps_R": self.env_steps_R.copy(),
                "episodes_R": self.episodes_R.copy(), **super().state_dict(), "sample": self._sample.state_dict()}
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Loads a full-batch state (R rows; torch tensors or numpy arrays). The online
        weights are required; missing ``target.*`` is taken from them, and missing Adam
        state, counters or streams are left as they are (so weights alone load)."""
        online = self.net.flat_from_state(state)
        if online is None:
            raise ValueError(f"not a dqn state: needs the entries {', '.join(self.net.names)}")
        self.online.copy_(online)
        target = self.net.flat_from_state(state, "target.")
        self.target.copy_(online if target is None else target)
        for prefix, buf in (("adam_m.", self.adam_m), ("adam_v.", self.adam_v)):
            loaded = self.net.flat_from_state(state, prefix)
            if loaded is not None:
                buf.copy_(loaded)
        for key in ("updates_R", "env_steps_R", "episodes_R"):
            if key in state:
                getattr(self, key)[...] = np.asarray(state[key])
        self.adam_t.copy_(torch.as_tensor(self.updates_R, dtype=self.adam_t.dtype))
        super().load_state_dict(state)  # the exploration stream
        if "sample" in state:
            self._sample.load_state_dict(state["sample"])

    def checkpoint_state(self) -> dict[str, Any]:
        """:meth:`state_dict` plus the replay buffer and its write positions (and with
        ``agent.prioritized`` the priorities, max priorities and their stream, under
        ``per``): everything a resumed run needs to continue exactly (rl_lab.checkpoint)."""
        state = {**self.state_dict(), "replay": self.replay.detach().to("cpu", copy=True),
                 "pos_R": self.pos_R.copy(), "size_R": self.size_R.copy(), "last_loss_R": self.last_loss_R.copy()}
        if self.per is not None:  # the priorities, each run's max priority and the stratified-draw stream
            state["per"] = {**self.per.state_dict(), "stream": self._per_sample.state_dict()}
        return state

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state)
        self.replay.copy_(torch.as_tensor(state["replay"]).to(self.device))
        self.pos_R[...] = np.asarray(state["pos_R"])
        self.size_R[...] = np.asarray(state["size_R"])
        self.last_loss_R[...] = np.asarray(state["last_loss_R"])
        if self.per is not None:
            if "per" not in state:
                raise ValueError("agent.prioritized=true, but the checkpoint holds no priorities (saved without it)")
            self.per.load_state_dict(state["per"])
            self._per_sample.load_state_dict(state["per"]["stream"])

    # ------------------------------------------------------------ per run
    def module(self, k: int, target: bool = False) -> nn.Module:
        """Run k's network as a plain module (a CPU copy of ``agent.network``'s), e.g. to deploy or export."""
        return self.net.run_module(self.target if target else self.online, k)

    def torch_state_dict(self, k: int, target: bool = False) -> dict[str, torch.Tensor]:
        """Run k's weights as the network's own state_dict (``torch.save`` it; it loads
        back with ``torch.load(path, weights_only=True)`` into ``agent.network``'s module)."""
        return self.net.run_state_dict(self.target if target else self.online, k)
