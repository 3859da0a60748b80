"""The on-policy base: an actor-critic stacked over the runs, acting by sampling its policy,
a rollout buffer of every run's envs, and one gradient step of an algorithm's loss.

An algorithm (:mod:`rl_lab.agents.ppo`, :mod:`~rl_lab.agents.a2c`, :mod:`~rl_lab.agents.reinforce`)
derives from :class:`OnPolicyAgent` and writes :meth:`OnPolicyAgent.update`: its returns
(:mod:`rl_lab.kit.returns`) and its loss, stepped by :meth:`OnPolicyAgent.gradient_step` (or,
over shuffled minibatches and shared by processes, :class:`MinibatchStep`). The actor-critic
is :mod:`rl_lab.kit.actor_critic`.

**Acting.** Run k samples its action from its own stream, so a run's actions
depend only on its seed. Discrete: one uniform ``u`` per call, and the action
is the first index whose cumulative probability exceeds ``u`` (inverse-CDF
sampling); ``greedy`` plays the most probable action. Box: ``a = mu + std z``
with A standard normals ``z`` per call (:class:`~rl_lab.agents.base.NormalStreams`),
and ``greedy`` plays the mean. The sample is returned *unclipped*: the runner
clips it to the Box's bounds when it steps the env, and the rollout keeps the
unclipped one, so the loss's log-probability is that of the action the policy
drew (Stable-Baselines3's ``collect_rollouts`` stores ``actions`` and steps
``clipped_actions``; the log-probability of a clipped value would be that of
an action the policy mostly did not draw). The epsilon schedule does not
apply: these agents explore through their policy (``uses_epsilon = False``;
the runner records no epsilon for them).

**One output for both policies.** A Gaussian module's policy output is
``[mean, log_std]`` (2A, the log-stds broadcast over the batch) where a
categorical one's is its logits, so the forward passes, the flat parameters,
the rollout and the losses are one code path; :func:`log_prob` and
:func:`entropy` pick the distribution (an action of float dtype is a
Gaussian's sample, an integer one a categorical's index).

**All envs at once** (``steps_all_envs``). The runner hands over every env of
every run in one ``act`` and one ``learn`` call per vector step, ``(R, E, ...)``
arrays (:mod:`rl_lab.runner`); run k's uniforms (a Box: normals, A per env) are
read E per step, in env order, so its actions are those of E calls of one. The forward pass and the
loss run over the run axis without ``vmap`` where the networks allow it
(:meth:`~rl_lab.batched.stacked.StackedModule.batched_value_and_grad`).

**The rollout.** The buffer (:class:`rl_lab.kit.rollout.RolloutBuffer`) is a ``(R, T, E)`` grid of those calls, filled for
``n_steps`` vector steps, then the subclass's :meth:`OnPolicyAgent.update` runs on
the whole grid and the buffer starts again. A cell that is not a transition (an autoreset step, a run
past its budget or stopped learning) is kept with weight 0 and cuts the return
recursions (:mod:`rl_lab.kit.returns`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from rl_lab.agents.base import Agent, NormalStreams, Transitions, UniformStreams, mlp_parameters
from rl_lab.agents.networks import MLP, QNetwork, build_network
from rl_lab.batched.compiled import bias_corrections
from rl_lab.batched.graph_step import GraphGradientStep, gather_cells
from rl_lab.batched.stacked import StackedModule, clip_grad_norm_, resolve_device
from rl_lab.batched.workers import job_cores, share_for_workers
from rl_lab.kit.actor_critic import ActorCritic, SharedActorCritic, action_layout, orthogonal
from rl_lab.kit.distributions import entropy, gaussian_split, log_prob
from rl_lab.kit.normalize import Normalizer
from rl_lab.kit.optim import Adam, Optimizer
from rl_lab.kit.rollout import RolloutBuffer
from rl_lab.schedules import make_schedule


def evaluate_actions(net, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Log-probabilities of ``action``, the policy's entropies and the values at ``obs``
    (SB3's ``evaluate_actions``), for the policy of ``net(obs) -> (out, value)``: a diagonal
    Gaussian for a float ``action`` (:func:`log_prob`), else categorical; the run axis, if
    any, leads and passes through."""
    out, value = net(obs)
    if action.is_floating_point():
        return log_prob(out, action), entropy(out, gaussian=True), value
    # one log-softmax for both terms: the categorical's gradients as they always were
    logp_all = torch.log_softmax(out, dim=-1)
    logp = logp_all.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    return logp, -(logp_all.exp() * logp_all).sum(-1), value


def weighted_mean(x: torch.Tensor, w: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """The mean over the last (batch) axis of the cells with weight ``w``; ``n = sum w``."""
    return (x * w).sum(-1) / n


def normalized(x: torch.Tensor, w: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """SB3's ``(x - mean) / (std + 1e-8)`` over the weighted cells of the last axis, std with
    Bessel's correction."""
    mean = weighted_mean(x, w, n).unsqueeze(-1)
    std = torch.sqrt(((x - mean) ** 2 * w).sum(-1) / (n - 1.0).clamp(min=1.0)).unsqueeze(-1)
    return (x - mean) / (std + 1e-8)


class MinibatchStep:
    """One gradient step of a policy agent on minibatches of its rollout, for a range of runs:
    a :class:`rl_lab.batched.workers.RunRangeStep`, so that helper processes
    (``agent.workers``) compute their share of the runs on the same shared tensors.

    ``sources`` are the rollout's ``(R, M, ...)`` tensors that ``loss_fn(net, *minibatch,
    *per_run)`` takes, in its order, each gathered at a minibatch's cells ``rows_RB``; then
    the ``(R,)`` tensors ``per_run`` (PPO's clip range). The agent sets both before the
    steps of an update (with helpers: copies into shared tensors made at the first update,
    :meth:`share`). A run steps where ``active_R`` and its loss is finite, unless ``veto``
    (a ``(n,)`` bool tensor of its terms, PPO's target-KL stop) stops it, which ``stopped_R``
    reports. Everything per run (gradient, clipping, Adam) is that run's own, so a range's
    numbers are those of the whole stack's rows (tested with helpers and without).
    ``compiled``: the same step as one ``torch.compile`` graph
    (:class:`rl_lab.batched.graph_step.GraphGradientStep`), equal to this one within float tolerance."""

    flush_denormal = False  # a helper computes as this process does (rl_lab.batched.workers)

    def __init__(self, *, net: StackedModule, params: torch.Tensor, grads: torch.Tensor, adam: Optimizer,
                 loss_fn, max_grad_norm: float | None, veto=None, compiled: bool = False):
        self.net, self.params, self.grads, self.adam = net, params, grads, adam
        self.loss_fn, self.max_grad_norm, self.veto = loss_fn, max_grad_norm, veto
        # agent.compile: the whole step as one graph, Adam included (rl_lab/batched/graph_step.py)
        self.graph = GraphGradientStep(net, loss_fn, max_grad_norm=max_grad_norm, veto=veto, betas=adam.betas,
                                       eps=adam.eps) if compiled else None
        self.sources: dict[str, torch.Tensor] = {}
        self.per_run: dict[str, torch.Tensor] = {}
        self.stopped_R = torch.zeros(params.shape[0], dtype=torch.bool)  # vetoed on the last step
        self._ranges: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor]] = {}

    def share(self, sources: dict[str, torch.Tensor], per_run: dict[str, torch.Tensor]) -> None:
        """Shared-memory copies of the first update's tensors, which later updates copy into
        (helpers forked afterwards see them), and ``stopped_R`` in shared memory."""
        self.sources = {k: v.clone().share_memory_() for k, v in sources.items()}
        self.per_run = {k: v.clone().share_memory_() for k, v in per_run.items()}
        self.stopped_R.share_memory_()

    def load(self, sources: dict[str, torch.Tensor], per_run: dict[str, torch.Tensor]) -> None:
        """This update's tensors: copied into the shared ones if :meth:`share` made them, else taken."""
        if self.stopped_R.is_shared():
            for mine, new in ((self.sources, sources), (self.per_run, per_run)):
                for k, v in new.items():
                    mine[k].copy_(v)
        else:
            self.sources, self.per_run = dict(sources), dict(per_run)

    def _rows(self, lo: int, hi: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The parameter and gradient rows ``[lo, hi)``, the same tensors for the same range
        (their views are built once: :meth:`StackedModule.keep_views`)."""
        if (lo, hi) not in self._ranges:
            rows = (self.params[lo:hi], self.grads[lo:hi])
            self.net.keep_views(*rows)
            self._ranges[(lo, hi)] = rows
        return self._ranges[(lo, hi)]

    def step(self, lo: int, hi: int, rows_RB, active_R, lr_R, t_R, loss_R) -> None:
        """The step of runs ``[lo, hi)`` on the cells ``rows_RB`` of each run's rollout; writes
        their losses into ``loss_R[lo:hi]`` and their vetoes into ``stopped_R``. ``t_R`` is not
        used: a run's Adam step count goes up by one where it steps."""
        active = np.asarray(active_R, dtype=bool)
        loss_R[lo:hi] = np.nan
        self.stopped_R[lo:hi] = False
        if not active[lo:hi].any():
            return
        device, n = self.params.device, hi - lo
        # a batch of one run takes other kernels than a batch of two or more, which round the
        # last bit differently (tested): a range of one run (the helpers' share can be one) is
        # computed as a pair of copies of it, and the first kept
        pair = n == 1 and self.params.shape[0] > 1
        if pair:
            sel = torch.tensor([lo, lo], device=device)
            rows = lambda x: x.index_select(0, sel)  # noqa: E731
        else:
            rows = lambda x: x[lo:hi]  # noqa: E731
        idx = rows(torch.as_tensor(np.asarray(rows_RB), device=device))
        if self.graph is not None:
            return self._graph_step(lo, hi, rows, idx, active, lr_R, loss_R, pair)
        if pair:
            params = rows(self.params)
            grads = torch.empty_like(params)
        else:
            params, grads = self._rows(lo, hi)
        args = [gather_cells(rows(x), idx) for x in self.sources.values()] + [rows(x) for x in self.per_run.values()]
        loss, _, terms = self.net.batched_value_and_grad(params, self.loss_fn, *args, grad_RP=grads)
        loss, terms = loss[:n], {k: v[:n] for k, v in terms.items()}
        step = np.zeros(active.shape, dtype=bool)
        step[lo:hi] = active[lo:hi]
        if self.veto is not None:
            stop = active[lo:hi] & self.veto(terms).cpu().numpy()
            self.stopped_R[lo:hi] = torch.as_tensor(stop)
            step[lo:hi] &= ~stop
        if self.max_grad_norm is not None:
            clip_grad_norm_(self.net, grads, self.max_grad_norm)
        if pair:
            self.grads[lo].copy_(grads[0])
        loss_np = loss.cpu().numpy()
        step[lo:hi] &= np.isfinite(loss_np)
        self.adam.step(step, np.asarray(lr_R, dtype=np.float64), lo, hi)
        loss_R[lo:hi] = np.where(active[lo:hi], loss_np, np.nan)

    def _graph_step(self, lo: int, hi: int, rows, idx: torch.Tensor, active: np.ndarray, lr_R, loss_R,
                    pair: bool) -> None:
        """:meth:`step` as one graph on the rows ``rows`` selects (a pair of copies of a lone run's,
        written back after), with Adam's bias corrections at each run's next step count."""
        a = self.adam
        state = (self.params, self.grads, a.exp_avg, a.exp_avg_sq)
        mine = tuple(rows(t) for t in state)  # slices are views, written in place; a pair is copies
        # every run's Adam factors at its next step count, and the rows' picked as the state's are
        factors = bias_corrections(lr_R, a.steps.cpu().numpy() + 1.0, a.betas) + (torch.as_tensor(active),)
        step_size, bias2_sqrt, live = (rows(x.to(self.params.device)) for x in factors)
        loss, stepped, stopped = self.graph(mine, idx, live, step_size, bias2_sqrt,
                                            [rows(x) for x in self.sources.values()],
                                            [rows(x) for x in self.per_run.values()])
        n = hi - lo
        if pair:
            for t, copy in zip(state, mine):
                t[lo].copy_(copy[0])
        a.steps[lo:hi] += stepped[:n].to(a.steps.dtype)
        self.stopped_R[lo:hi] = stopped[:n].cpu()
        loss_R[lo:hi] = np.where(active[lo:hi], loss[:n].detach().cpu().numpy(), np.nan)


class OnPolicyAgent(Agent):
    """Base of ``reinforce``, ``a2c`` and ``ppo`` (see the module docstring); subclasses
    implement :meth:`update` on the filled rollout."""

    action_spaces = ("discrete", "box")  # a categorical policy, or a diagonal Gaussian over a 1-D Box
    uses_epsilon = False  # the runner passes no schedule's epsilon: the policy explores
    wants_envs_per_run = True  # the rollout grid has one column per env of a run
    steps_all_envs = True  # act, greedy and learn take every env of a run at once: (R, E, ...) arrays
    # one torch thread unless runner.threads says otherwise: these ops are too small for a second
    # OpenMP thread to pay, and with the other core busy one step took 35x longer on 2 threads
    max_threads = 1

    @classmethod
    def memory_bytes(cls, *, config: Any, observation_space: Any, action_space: Any, num_runs: int,
                     envs_per_run: int, **kwargs: Any) -> int:
        n_obs = int(np.prod(observation_space.shape))
        n_out = int(getattr(action_space, "n", 0) or np.prod(action_space.shape))
        cells = config.n_steps * envs_per_run
        rollout = cells * (2 * n_obs * 4 + 8 * n_out + 8 + 3)  # obs, next_obs, action, reward, three flags
        streams = 4096 * 8 * n_out + 64 * cells * 8  # the action draws and the epochs' shuffling uniforms
        params = mlp_parameters(config.network, n_obs, n_out) + mlp_parameters(config.network, n_obs, 1)
        return num_runs * (rollout + streams + 4 * 4 * params)  # params, gradients, Adam's moments: float32

    def __init__(self, *, envs_per_run: int = 1, **kwargs: Any):
        super().__init__(**kwargs)
        cfg = self.config
        # the actor's outputs (Discrete: the actions, Box: the dimensions) and one action's shape
        self.n_actions, self.action_shape = action_layout(self.action_space, cfg.name)
        self.continuous = bool(self.action_shape)  # a Gaussian policy over a Box
        self.action_dtype = np.float32 if self.continuous else np.int64
        # agent.scale_actions: the Gaussian lives in [-1, 1] units, a = center + half u in the env's
        self._center = self._half = None
        if self.continuous and getattr(cfg, "scale_actions", False):
            low, high = (np.asarray(b, dtype=np.float64) for b in (self.action_space.low, self.action_space.high))
            self._center, self._half = (high + low) / 2, (high - low) / 2
        self.n_obs = int(np.prod(self.observation_space.shape))
        self.envs_per_run = envs_per_run
        self.device = resolve_device(cfg.device)
        template = self._template()
        self.net = StackedModule(module=template, num_runs=self.num_runs, device=self.device)
        # independent child streams per run: weights, actions, minibatch shuffling
        children = [rng.spawn(3) for rng in self.rngs]
        self.params = self._init_params([ch[0] for ch in children])
        # per-run Adam (rl_lab.kit.optim): the gradient buffer, moments and step counts it owns
        self.adam = Adam(self.params, lr=cfg.lr, net=self.net, eps=cfg.adam_eps, clock=lambda: self.env_steps_R)
        self.grads, self.exp_avg, self.exp_avg_sq, self.adam_steps = (
            self.adam.grads, self.adam.exp_avg, self.adam.exp_avg_sq, self.adam.steps)
        # agent.workers (PPO): processes sharing each minibatch step; their tensors in shared memory
        # before any view of them is taken
        state = {"params": self.params, "grads": self.grads, "adam_m": self.exp_avg, "adam_v": self.exp_avg_sq,
                 "adam_t": self.adam_steps}
        requested = getattr(cfg, "workers", 1)
        self.workers = share_for_workers(requested, self.num_runs, self.device, state, cores=job_cores())
        self.param_views = self.net.views(self.params)  # the params change in place only: views stay valid
        # one uniform per env per vector step, env-major within a step: E calls of one read each
        # (a Box: A standard normals per env)
        if self.continuous:
            per_step = envs_per_run * self.n_actions
            self._act_u = NormalStreams([ch[1] for ch in children], per_step=per_step, block=max(1, 4096 // per_step))
        else:
            self._act_u = UniformStreams([ch[1] for ch in children], per_step=envs_per_run,
                                         block=max(1, 4096 // envs_per_run))
        # one uniform per rollout cell per epoch; their argsort is the epoch's order
        self._shuffle_u = UniformStreams([ch[2] for ch in children], per_step=cfg.n_steps * envs_per_run, block=64)
        self.env_steps_R = np.zeros(self.num_runs, dtype=np.int64)  # transitions learned from (the schedules' n)
        self._schedules: dict[str, Any] = {}  # agent.<key> -> its Schedule (:meth:`scheduled`)
        self.updates = 0
        self.rollout = RolloutBuffer(num_runs=self.num_runs, n_steps=cfg.n_steps, envs_per_run=envs_per_run,
                                     obs_size=self.n_obs, action_shape=self.action_shape,
                                     action_dtype=self.action_dtype)
        self.normalizer = None  # agent.normalize_obs / normalize_reward: VecNormalize's statistics per run
        if cfg.normalize_obs or cfg.normalize_reward:
            self.normalizer = Normalizer(self.num_runs, envs_per_run, self.n_obs, obs=cfg.normalize_obs,
                                         reward=cfg.normalize_reward, gamma=cfg.gamma, clip_obs=cfg.clip_obs,
                                         clip_reward=cfg.clip_reward, epsilon=cfg.norm_eps)

    # ------------------------------------------------------------ set-up
    def _template(self) -> nn.Module:
        """One run's :class:`ActorCritic` (or :class:`SharedActorCritic` with ``agent.share_trunk``)."""
        cfg = self.config
        dims = self.n_actions if self.continuous else 0  # a Gaussian's log-stds, one per dimension
        if getattr(cfg, "share_trunk", False):
            return SharedActorCritic(build_network(cfg.network, n_inputs=self.n_obs, n_outputs=self.n_actions + 1),
                                     log_std_dims=dims, log_std_init=cfg.log_std_init)
        return ActorCritic(build_network(cfg.network, n_inputs=self.n_obs, n_outputs=self.n_actions),
                           build_network(cfg.network, n_inputs=self.n_obs, n_outputs=1), log_std_dims=dims,
                           log_std_init=cfg.log_std_init)

    def _init_params(self, rngs: list[np.random.Generator]) -> torch.Tensor:
        flat = self.net.init_flat(rngs)
        if not self.config.ortho_init:
            return flat
        out = flat.detach().cpu().numpy().astype(np.float64)
        linears = {name: m for name, m in self.net.module.named_modules() if isinstance(m, nn.Linear)}
        parts = ("body",) if isinstance(self.net.module, SharedActorCritic) else ("actor", "critic")
        last = {part: [n for n in linears if n.startswith(part + ".")][-1] for part in parts}
        # (name, rows, gain) blocks: the trunks sqrt(2), the actor's output 0.01, the critic's 1 (a shared
        # output layer: its first A rows are the actor's, its last row the critic's)
        blocks = []
        for name, layer in linears.items():
            rows = layer.weight.shape[0]
            if name == last.get("body"):
                blocks += [(name, slice(0, rows - 1), 0.01), (name, slice(rows - 1, rows), 1.0)]
            else:
                gain = 0.01 if name == last.get("actor") else 1.0 if name == last.get("critic") else np.sqrt(2)
                blocks.append((name, slice(0, rows), gain))
        cols = {n: (a, b) for n, a, b in zip(self.net.names, self.net.offsets[:-1], self.net.offsets[1:])}
        for k, rng in enumerate(rngs):
            rng = np.random.default_rng(rng.integers(2**63))  # a child of the init stream: init_flat's draws stay
            for name, rows, gain in blocks:
                w = linears[name].weight
                a, b = cols[f"{name}.weight"]
                stored = out[k, a:b].reshape(w.shape[1], w.shape[0])  # (in, out): a view into the row
                stored[:, rows] = orthogonal(rng, (rows.stop - rows.start, w.shape[1]), gain).T
                a, b = cols[f"{name}.bias"]
                out[k, a:b] = 0.0
        return torch.as_tensor(out, dtype=flat.dtype, device=self.device)

    # ------------------------------------------------------------ acting
    def _logits(self, obs: np.ndarray) -> torch.Tensor:
        """``(R, B, A)`` logits (a Box: ``(R, B, 2A)``, ``[mean, log_std]``) of ``(R, B, ...)``
        or ``(R, ...)`` observations (B = 1)."""
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(self.num_runs, -1, self.n_obs), device=self.device)
        with torch.no_grad():
            return self.net.device_module.policy(self.param_views, x)

    def _shaped(self, action_RB: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Actions ``(R, E)`` for ``(R, E, ...)`` observations, ``(R,)`` for ``(R, ...)`` (a Box:
        ``(R, E, A)`` and ``(R, A)``)."""
        per_env = np.ndim(obs) > 1 + len(self.observation_space.shape)
        return action_RB if per_env else action_RB[:, 0]

    def _normalized(self, obs: np.ndarray, *, update: bool) -> np.ndarray:
        """``agent.normalize_obs``: the observations in the runs' statistics (``update``: a
        training step's, which first updates them); else as they are."""
        if self.normalizer is None or not self.normalizer.obs:
            return obs
        rows = np.reshape(obs, (self.num_runs, -1, self.n_obs))
        out = self.normalizer.observe(rows) if update else self.normalizer.normalize_obs(rows)
        return out.reshape(np.shape(obs))

    def act(self, obs_REO: np.ndarray, epsilon_R: np.ndarray) -> np.ndarray:
        """Samples every env's action (``(R, E, ...)`` observations, or ``(R, ...)`` with
        one env per run) from its policy, by inverse CDF from the run's own stream (a Box:
        :meth:`_gaussian`)."""
        obs_REO = self._normalized(obs_REO, update=True)
        if self.continuous:
            return self._shaped(self._to_env(self._gaussian(obs_REO)), obs_REO)
        probs_REA = torch.softmax(self._logits(obs_REO).double(), dim=-1).cpu().numpy()
        u_RE = self._act_u.next()
        if probs_REA.shape[1] != u_RE.shape[1]:
            raise ValueError(f"{self.config.name} acts on all {self.envs_per_run} envs of each run at once, "
                             f"got {probs_REA.shape[1]}")
        action_RE = np.minimum((probs_REA.cumsum(axis=2) <= u_RE[:, :, None]).sum(axis=2), self.n_actions - 1)
        return self._shaped(action_RE, obs_REO)

    def _gaussian(self, obs_REO: np.ndarray) -> np.ndarray:
        """``(R, E, A)`` float32 samples ``mu + std z``, ``z`` the run's standard normals (E A
        per call, env-major), unclipped: the runner clips what it steps the env with."""
        mean_REA, log_std_REA = (t.double().cpu().numpy() for t in gaussian_split(self._logits(obs_REO)))
        z = self._act_u.next()
        R, E, A = mean_REA.shape
        if E * A != z.shape[1]:
            raise ValueError(f"{self.config.name} acts on all {self.envs_per_run} envs of each run at once, got {E}")
        return mean_REA + np.exp(log_std_REA) * z.reshape(R, E, A)

    def _to_env(self, u: np.ndarray) -> np.ndarray:
        """The policy's actions in the env's units, float32 (``agent.scale_actions``: center + half u)."""
        return np.asarray(u if self._half is None else self._center + self._half * u, dtype=np.float32)

    def _from_env(self, a: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`_to_env`: what the rollout stores and the loss sees."""
        return a if self._half is None else ((np.asarray(a, dtype=np.float64) - self._center) / self._half)

    def greedy(self, obs_REO: np.ndarray) -> np.ndarray:
        """The most probable action; a Box: the Gaussian's mean (unclipped, as :meth:`act`)."""
        obs_REO = self._normalized(obs_REO, update=False)
        if self.continuous:
            mean = gaussian_split(self._logits(obs_REO))[0].contiguous().cpu().numpy()
            return self._shaped(mean if self._half is None else self._to_env(mean), obs_REO)
        return self._shaped(self._logits(obs_REO).argmax(dim=-1).cpu().numpy(), obs_REO)

    @property
    def greedy_rows_exact(self) -> bool:
        """A categorical policy whose network is rl-lab's own MLP: its forward is ``baddbmm``
        per layer, and one row per batch element (:meth:`greedy_rows`) rounds as acting does."""
        if self.continuous:
            return False
        module = self.net.module
        policy_net = module.body if isinstance(module, SharedActorCritic) else module.actor
        return type(policy_net) in (MLP, QNetwork)

    def greedy_of_run(self, k: int, obs_NO: np.ndarray) -> np.ndarray:
        """Run k's most probable actions at N observations, each row's logits computed as for
        that observation alone (:meth:`StackedModule.run_rows`: every ``baddbmm`` is N
        matrix-vector products, as in :meth:`greedy`)."""
        if not self.greedy_rows_exact:
            raise NotImplementedError("greedy_rows needs a categorical policy on rl-lab's MLP")
        if self.normalizer is not None:
            obs_NO = self.normalizer.normalize_run(k, np.reshape(obs_NO, (-1, self.n_obs)))
        x = torch.as_tensor(np.asarray(obs_NO, dtype=np.float32).reshape(-1, 1, self.n_obs), device=self.device)
        with torch.no_grad():
            logits = self.net.device_module.policy(self.net.run_rows(self.param_views, k, x.shape[0]), x)
        return logits[:, 0].argmax(dim=-1).cpu().numpy()

    # ------------------------------------------------------------ learning
    def learn(self, batch: Transitions) -> None:
        """One vector step of every env of every run (``(R, E, ...)`` arrays, or ``(R, ...)``
        with one env per run) into the rollout's next column; the update when it is full."""
        R, E = self.num_runs, self.envs_per_run
        valid = np.asarray(batch.mask_R, dtype=bool).reshape(R, E)
        term, trunc = (np.asarray(x, dtype=bool).reshape(R, E) for x in (batch.terminated_R, batch.truncated_R))
        obs, next_obs, reward = batch.obs_RO, batch.next_obs_RO, batch.reward_R
        if self.normalizer is not None:  # obs as act saw them; next_obs (and a final one) in the same statistics
            obs, next_obs = self._normalized(obs, update=False), self._normalized(next_obs, update=False)
            reward = self.normalizer.scale_reward(np.reshape(reward, (R, E)), valid, term | trunc).reshape(np.shape(reward))
        # a Box's unclipped sample, in the policy's units
        self.rollout.add(obs=obs, next_obs=next_obs, action=self._from_env(np.asarray(batch.action_R)),
                         reward=reward, terminated=term, truncated=trunc, valid=valid)
        self.env_steps_R += valid.sum(axis=1)
        if self.rollout.full:
            if self.rollout.data["valid"].any():
                self.update()
                self.updates += 1
            self.rollout.reset()

    def update(self) -> None:
        raise NotImplementedError

    def rollout_tensors(self) -> dict[str, torch.Tensor]:
        """The buffer as ``(R, T E, ...)`` tensors (time-major within a run), plus the
        values, next values and log-probabilities of the taken actions under the
        current (acting) parameters (a Box: of the unclipped samples the rollout stores)."""
        flat = self.rollout.flat(self.device)
        with torch.no_grad():
            p = self.param_views
            logits, value = self.net.run_forward(p, flat["obs"])
            _, next_value = self.net.run_forward(p, flat["next_obs"])
            logp = log_prob(logits, flat["action"])
        valid = flat["valid"]
        flat.update(value=value * valid, next_value=next_value * valid, logp=logp)
        return flat

    def scheduled(self, key: str) -> np.ndarray:
        """Each run's value of the scheduled setting ``agent.<key>`` (a number or a schedule,
        rl_lab/schedules.py) at its env steps so far."""
        if key not in self._schedules:
            self._schedules[key] = make_schedule(getattr(self.config, key), f"agent.{key}")
        return self._schedules[key](self.env_steps_R)

    def per_run(self, key: str) -> torch.Tensor:
        """:meth:`scheduled` as a ``(R,)`` float32 tensor on the agent's device: a loss argument
        that is one value per run (each run's own entropy weight, clip range)."""
        return torch.as_tensor(self.scheduled(key), dtype=torch.float32, device=self.device)

    def gradient_step(self, loss_fn, args_R: tuple[torch.Tensor, ...], step_R: np.ndarray, lr_R: np.ndarray,
                      optimizer: Any = None) -> dict[str, torch.Tensor]:
        """Every run's loss, its own gradient, clipping, and its own optimizer step (Adam, or
        ``optimizer``) where ``step_R``; a run whose loss is not finite takes no step.
        ``loss_fn(net, *args_R)`` sees every run at once (``(R, B, ...)`` arguments, ``net``
        the stacked forward) and returns the ``(R,)`` losses, or a dict of ``(R,)`` terms
        with them under ``"loss"``, reducing over the batch axis only
        (:meth:`StackedModule.batched_value_and_grad`). Returns the terms. (PPO steps through
        :class:`MinibatchStep`, which adds run ranges and the target-KL veto.)"""
        loss_R, _, terms = self.net.batched_value_and_grad(self.params, loss_fn, *args_R, grad_RP=self.grads)
        if self.config.max_grad_norm is not None:
            clip_grad_norm_(self.net, self.grads, self.config.max_grad_norm)
        (optimizer or self.adam).step(step_R & np.isfinite(loss_R.cpu().numpy()), lr_R)
        return terms

    def shuffled(self) -> np.ndarray:
        """(R, T E): a permutation of the rollout's cells per run (the argsort of that run's
        uniforms), for one epoch over shuffled minibatches."""
        return np.argsort(self._shuffle_u.next(), axis=1, kind="stable")

    # ------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The actor-critic of every run in its module layout (``actor.*``, ``critic.*``, run axis
        first; run k is an :class:`ActorCritic` state_dict), Adam's moments and steps, the
        counters, and the stream positions."""
        return {**self.net.batch_state_dict(self.params), **self.net.batch_state_dict(self.exp_avg, "adam_m."),
                **self.net.batch_state_dict(self.exp_avg_sq, "adam_v."),
                "adam_steps_R": self.adam_steps.detach().cpu().clone(), "env_steps_R": self.env_steps_R.copy(),
                "act_stream": self._act_u.state_dict(), "shuffle_stream": self._shuffle_u.state_dict(),
                **({} if self.normalizer is None else self.normalizer.state_dict())}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        params = self.net.flat_from_state(state)
        if params is None:
            raise ValueError(f"not a {self.config.name} state: needs the entries {', '.join(self.net.names)}")
        self.params.copy_(params)
        for prefix, buf in (("adam_m.", self.exp_avg), ("adam_v.", self.exp_avg_sq)):
            loaded = self.net.flat_from_state(state, prefix)
            if loaded is not None:
                buf.copy_(loaded)
        if "adam_steps_R" in state:
            self.adam_steps.copy_(torch.as_tensor(state["adam_steps_R"], dtype=self.adam_steps.dtype))
        if "env_steps_R" in state:
            self.env_steps_R[...] = np.asarray(state["env_steps_R"])
        if "act_stream" in state:
            self._act_u.load_state_dict(state["act_stream"])
        if "shuffle_stream" in state:
            self._shuffle_u.load_state_dict(state["shuffle_stream"])
        if self.normalizer is not None:
            self.normalizer.load_state_dict(state)

    def checkpoint_state(self) -> dict[str, Any]:
        """:meth:`state_dict` plus the rollout in progress: a resumed run continues exactly."""
        return {**self.state_dict(), **self.rollout.state_dict(), "updates": self.updates}

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state)
        self.rollout.load_state_dict(state)
        self.updates = int(state["updates"])

    def torch_state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Run k as a plain :class:`ActorCritic` state_dict (``torch.load(weights_only=True)``)."""
        return self.net.run_state_dict(self.params, k)
