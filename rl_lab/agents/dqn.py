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

**Batching.** The network is an ordinary module (:class:`QNetwork`); the agent
keeps R copies of its parameters in one flat ``(R, P)`` tensor (named views
per parameter) and evaluates all R networks with ``torch.baddbmm`` over the
run axis, so a step costs a handful of kernels whatever R is. The stacked loss
is the *sum* of the per-run mean losses, so run k's gradient is exactly its
own loss's gradient (no 1/R, no cross terms). Adam is applied by hand on the
flat tensors with a per-run step count and per-run coefficients: its state is
elementwise, so this is R independent Adams, and a run that does not update at
a step (masked, or its buffer not yet holding a batch) keeps its parameters,
moments and step count bit for bit.

**Processes.** :class:`Learner` is the gradient step for a range of runs (the
``step`` that :class:`rl_lab.agents.workers.RunRangeStep` asks for). With
``agent.workers`` > 1 its tensors live in shared memory and the forked helper
processes of :class:`rl_lab.agents.workers.UpdatePool` run it on their share
of the runs at the same time as this one; the numbers do not change. A run
whose loss is not finite takes no step and is reported (``DivergenceError``);
the other runs step as usual, so no run's trajectory depends on another's
divergence.

**Randomness.** Each run's generator is split (``Generator.spawn``) into an
init stream (weights drawn in numpy as torch's default ``nn.Linear`` init,
U(-1/sqrt(fan_in), 1/sqrt(fan_in))), an exploration stream and a replay
sampling stream, each read in per-run blocks (:class:`UniformStreams`), so run
k's numbers never depend on the other runs, nor on the device.

**Replay.** One preallocated ``(R, capacity, 2 O + 3)`` tensor per agent: each
row packs (s, a, r, s', terminated), so a step writes one row per run and a
minibatch is one ``index_select``. Sampling is uniform with replacement over
the filled slots (the article's ``random.sample`` draws without replacement;
at 32 of up to 10,000 the difference is a duplicate in ~5% of batches).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from rl_lab.agents.base import DivergenceError, Transitions, UniformStreams, require_discrete
from rl_lab.agents.networks import QNetwork
from rl_lab.agents.value_based import ValueBasedAgent
from rl_lab.agents.workers import UpdatePool, update_workers
from rl_lab.config import ConfigError, DQNConfig

ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults (the article uses the defaults)
COMPACT_NUM, COMPACT_DEN = 3, 4  # an update computes only the active runs when under 3/4 of all are active
SAMPLE_BLOCK = 512  # replay-index uniforms drawn per run at a time (R x 512 x batch doubles)


def resolve_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            "agent.device=cuda but torch finds no CUDA device "
            f"(torch {torch.__version__}, built {'with' if torch.version.cuda else 'without'} CUDA); "
            "use agent.device=cpu"
        )
    return torch.device(name)


class StackedNetwork:
    """R copies of a :class:`QNetwork`'s parameters on a leading run axis.

    ``flat`` is ``(R, P)``; :meth:`views` gives each named parameter as an
    ``(R, ...)`` view of it, and :meth:`forward` is the module's forward for
    all runs at once (one ``baddbmm`` per layer). Weights are stored transposed,
    ``(R, in, out)``: ``x @ W^T`` is then a plain batched matmul on contiguous
    memory (faster than one through a transposed view) and the weight
    gradients come out contiguous. :meth:`module_views` gives them back
    in the module's own ``(out, in)`` layout.
    """

    def __init__(self, module: QNetwork, num_runs: int, device: torch.device, dtype=torch.float32):
        self.module = module
        self.names, self.shapes, self.stored, self.offsets = [], [], [], [0]
        for name, p in module.named_parameters():
            self.names.append(name)
            self.shapes.append(tuple(p.shape))
            self.stored.append(tuple(p.shape[::-1]) if p.ndim == 2 else tuple(p.shape))
            self.offsets.append(self.offsets[-1] + p.numel())
        self.size = self.offsets[-1]
        self.num_runs = num_runs
        self.n_trunk = len(module.trunk)
        self.dueling = module.dueling
        self.device, self.dtype = device, dtype

    def zeros(self) -> torch.Tensor:
        return torch.zeros(self.num_runs, self.size, device=self.device, dtype=self.dtype)

    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Stored layout: weights ``(R, in, out)``, biases ``(R, out)``."""
        R = flat.shape[0]
        return {
            n: flat[:, a:b].view(R, *s)
            for n, s, a, b in zip(self.names, self.stored, self.offsets[:-1], self.offsets[1:])
        }

    def module_views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """The module's layout (``nn.Linear``: weight ``(out, in)``), run axis first."""
        return {n: v.transpose(1, 2) if v.ndim == 3 else v for n, v in self.views(flat).items()}

    def init_flat(self, rngs: list[np.random.Generator]) -> torch.Tensor:
        """Torch's default Linear init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and
        bias, drawn from each run's own generator (device-independent numbers)."""
        out = np.empty((len(rngs), self.size), dtype=np.float64)
        fan_in = {n.rsplit(".", 1)[0]: s[1] for n, s in zip(self.names, self.shapes) if len(s) == 2}
        for k, rng in enumerate(rngs):
            for n, a, b in zip(self.names, self.offsets[:-1], self.offsets[1:]):
                bound = 1.0 / np.sqrt(fan_in[n.rsplit(".", 1)[0]])
                out[k, a:b] = rng.uniform(-bound, bound, size=b - a)
        return torch.as_tensor(out, dtype=self.dtype, device=self.device)

    @staticmethod
    def _linear(x_RBI: torch.Tensor, wt_RIO: torch.Tensor, b_RO: torch.Tensor) -> torch.Tensor:
        # x W^T + b for every run: (R, B, I) @ (R, I, O) + (R, 1, O)
        return torch.baddbmm(b_RO.unsqueeze(1), x_RBI, wt_RIO)

    def forward(self, p: dict[str, torch.Tensor], x_RBI: torch.Tensor) -> torch.Tensor:
        """Q values ``(R, B, A)`` from stored-layout params; mirrors :meth:`QNetwork.forward`."""
        h = x_RBI
        for i in range(self.n_trunk):
            h = torch.relu(self._linear(h, p[f"trunk.{i}.weight"], p[f"trunk.{i}.bias"]))
        if self.dueling:
            v = self._linear(h, p["value.weight"], p["value.bias"])
            adv = self._linear(h, p["advantage.weight"], p["advantage.bias"])
            return v + adv - adv.mean(dim=-1, keepdim=True)
        return self._linear(h, p["head.weight"], p["head.bias"])

    def forward_cached(self, p: dict[str, torch.Tensor], x_RBI: torch.Tensor):
        """:meth:`forward` keeping the trunk activations for :meth:`backward`."""
        hs = [x_RBI]
        for i in range(self.n_trunk):
            hs.append(torch.relu(self._linear(hs[-1], p[f"trunk.{i}.weight"], p[f"trunk.{i}.bias"])))
        h = hs[-1]
        if self.dueling:
            v = self._linear(h, p["value.weight"], p["value.bias"])
            adv = self._linear(h, p["advantage.weight"], p["advantage.bias"])
            return v + adv - adv.mean(dim=-1, keepdim=True), hs
        return self._linear(h, p["head.weight"], p["head.bias"]), hs

    def backward(self, p: dict[str, torch.Tensor], hs: list[torch.Tensor], dq_RBA: torch.Tensor,
                 g: dict[str, torch.Tensor]) -> None:
        """Backpropagation by hand through :meth:`forward_cached`, each run on its own:
        writes dL/dparam into the stored-layout views ``g`` (for z = h W + b:
        dW = h^T dz, db = sum_batch dz, dh = dz W^T; ReLU passes dz where h > 0).
        Written out rather than through autograd: the same batched matmuls, none
        of the graph bookkeeping, and the gradients land in the flat buffer directly."""
        h = hs[-1]
        if self.dueling:
            # Q = V + A - mean_a A: dV = sum_a dQ, dA = dQ - mean_a dQ
            dv = dq_RBA.sum(dim=-1, keepdim=True)
            dadv = dq_RBA - dq_RBA.mean(dim=-1, keepdim=True)
            heads = (("value", dv), ("advantage", dadv))
        else:
            heads = (("head", dq_RBA),)
        dh = None
        for name, d in heads:
            torch.bmm(h.transpose(1, 2), d, out=g[f"{name}.weight"])
            torch.sum(d, dim=1, out=g[f"{name}.bias"])
            part = torch.bmm(d, p[f"{name}.weight"].transpose(1, 2))
            dh = part if dh is None else dh.add_(part)
        for i in reversed(range(self.n_trunk)):
            dz = torch.ops.aten.threshold_backward(dh, hs[i + 1], 0.0)  # dh where h > 0, else 0 (ReLU')
            torch.bmm(hs[i].transpose(1, 2), dz, out=g[f"trunk.{i}.weight"])
            torch.sum(dz, dim=1, out=g[f"trunk.{i}.bias"])
            if i > 0:
                dh = torch.bmm(dz, p[f"trunk.{i}.weight"].transpose(1, 2))


class Learner:
    """DQN's gradient step for a range of runs, on the agent's ``(R, ...)`` tensors:
    parameters, Adam's moments and step counts, and the replay buffer. It holds no
    counters of its own (the agent passes each step's step sizes and Adam's t), so it
    is a :class:`rl_lab.agents.workers.RunRangeStep`: a forked helper process
    (``agent.workers``) runs this same object on the same tensors in shared memory
    for its share of the runs."""

    TENSORS = ("online", "target", "grad", "adam_m", "adam_v", "adam_t", "replay")

    def __init__(self, cfg: DQNConfig, net: StackedNetwork, tensors: dict[str, torch.Tensor]):
        self.cfg, self.net = cfg, net
        for name in self.TENSORS:
            setattr(self, name, tensors[name])
        self.width = self.replay.shape[1]
        self.n_obs = (self.width - 3) // 2
        # per-run (P,) views for torch's fused Adam kernel, which keeps one step count per tensor
        self._adam_lists = [list(t.unbind(0)) for t in (self.online, self.grad, self.adam_m, self.adam_v, self.adam_t)]
        self.fused = hasattr(torch, "_fused_adam_")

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

    def losses(self, s, a, r, s2, term, runs: slice | torch.Tensor | None = None) -> torch.Tensor:
        """Per-run mean losses on minibatches ``(n, B, ...)``; fills the gradient rows of
        those runs with d(sum_k loss_k)/d(online), so row k is run k's own gradient (the
        stacked loss is the sum of the per-run means: no 1/R, no cross terms).

        ``runs``: None for all R; a ``slice`` of rows (views, written in place); or
        indices, whose parameters are gathered and gradient rows scattered back."""
        B = s.shape[1]
        with torch.no_grad():
            gathered = isinstance(runs, torch.Tensor)
            if runs is None:
                online, target, grad = self.online, self.target, self.grad
            elif gathered:
                online, target = self.online.index_select(0, runs), self.target.index_select(0, runs)
                grad = torch.empty_like(online)
            else:
                online, target, grad = self.online[runs], self.target[runs], self.grad[runs]
            y = self.targets(r, s2, term, online, target)
            p = self.net.views(online)
            q_RBA, hs = self.net.forward_cached(p, s)
            td = q_RBA.gather(-1, a.unsqueeze(-1)).squeeze(-1) - y
            if self.cfg.loss == "huber":  # 0.5 td^2 within delta, delta (|td| - delta/2) beyond; slope clip(td)
                delta = self.cfg.huber_delta
                abs_td = td.abs()
                per_sample = torch.where(abs_td < delta, 0.5 * td.square(), delta * (abs_td - 0.5 * delta))
                dtd = td.clamp(-delta, delta)
            else:  # the article's MSE, (y - Q(s, a))^2
                per_sample = td.square()
                dtd = 2.0 * td
            dq = torch.zeros_like(q_RBA).scatter_(-1, a.unsqueeze(-1), (dtd / B).unsqueeze(-1))
            self.net.backward(p, hs, dq, self.net.views(grad))
            if gathered:
                self.grad.index_copy_(0, runs, grad)
            return per_sample.mean(dim=1)

    def adam(self, lo: int, hi: int, step_R: np.ndarray, lr_R: np.ndarray, t_R: np.ndarray) -> None:
        """One Adam step (Kingma and Ba 2015, https://arxiv.org/abs/1412.6980, as
        ``torch.optim.Adam`` implements it) for the runs of
        ``[lo, hi)`` where ``step_R``, at step sizes ``lr_R`` and step counts ``t_R``
        (already advanced: ``adam_t`` holds them too); the others keep their
        parameters and moments bit for bit.

        Adam's state is elementwise, so R runs on one flat tensor are R
        independent optimizers as long as each run has its own step count t
        (bias corrections) and the runs not stepping are left out. Torch's fused
        kernel takes one step count per tensor, so it gets each run's (P,) row;
        with a linear step-size schedule the runs' step sizes differ and each
        group of equal step size is one call.
        """
        b1, b2 = ADAM_BETAS
        idx = lo + np.flatnonzero(step_R[lo:hi])
        if idx.size == 0:
            return
        if self.fused:
            groups = [idx] if self.cfg.lr_schedule == "constant" else [idx[lr_R[idx] == v] for v in np.unique(lr_R[idx])]
            for g in groups:
                p, grad, m, v, t = ([lst[k] for k in g] for lst in self._adam_lists)
                torch._fused_adam_(p, grad, m, v, [], t, amsgrad=False, lr=float(lr_R[g[0]]), beta1=b1, beta2=b2,
                                   weight_decay=0.0, eps=self.cfg.adam_eps, maximize=False)
            return
        # fallback without the fused kernel: the same update with per-run coefficients
        # (coefficient 0 leaves a run that does not step as it is)
        on, t = step_R[lo:hi], np.maximum(t_R[lo:hi], 1)
        coef = np.stack([np.where(on, 1.0 - b1, 0.0), np.where(on, 1.0 - b2, 0.0),
                         1.0 / np.sqrt(1.0 - b2**t), np.where(on, lr_R[lo:hi] / (1.0 - b1**t), 0.0)],
                        axis=1).astype(np.float32)
        w1, w2, inv_sqrt_bc2, step = torch.as_tensor(coef, device=self.online.device).split(1, dim=1)
        m, v, grad = self.adam_m[lo:hi], self.adam_v[lo:hi], self.grad[lo:hi]
        m.lerp_(grad, w1)
        v.lerp_(grad * grad, w2)
        denom = (v.sqrt() * inv_sqrt_bc2).add_(self.cfg.adam_eps)
        self.online[lo:hi].addcdiv_(m * step, denom, value=-1.0)

    def step(self, lo: int, hi: int, rows_RB: np.ndarray, active_R: np.ndarray, lr_R: np.ndarray,
             t_R: np.ndarray, loss_R: np.ndarray) -> None:
        """The gradient step of the active runs in ``[lo, hi)`` on the replay rows
        ``rows_RB`` (global row numbers, one minibatch per run); writes their losses into
        ``loss_R[lo:hi]`` (NaN where not computed). A run whose loss is not finite takes
        no Adam step (the agent then reports it); the others are not held back by it."""
        loss_R[lo:hi] = np.nan
        act = active_R[lo:hi]
        n = int(act.sum())
        if n == 0:
            return
        B, O = rows_RB.shape[1], self.n_obs
        # Runs finish at different times (a run of long episodes reaches E last): once a
        # quarter of them are idle, only the active ones are computed, so the tail of an
        # experiment costs what its live runs cost, not all R.
        if n * COMPACT_DEN < (hi - lo) * COMPACT_NUM:
            idx = lo + np.flatnonzero(act)
            runs: slice | torch.Tensor = torch.as_tensor(idx, device=self.online.device)
        else:
            idx, runs = np.arange(lo, hi), slice(lo, hi)
        rows = torch.as_tensor(rows_RB[idx].reshape(-1), device=self.online.device)
        mb = self.replay.index_select(0, rows).view(-1, B, self.width)
        loss = self.losses(mb[..., :O], mb[..., O].long(), mb[..., O + 1], mb[..., O + 2 : 2 * O + 2],
                           mb[..., 2 * O + 2], runs=runs).cpu().numpy()
        loss_R[idx] = np.where(active_R[idx], loss, np.nan)
        self.adam(lo, hi, active_R & np.isfinite(loss_R), lr_R, t_R)


class DQN(ValueBasedAgent):
    """DQN (article defaults), R runs trained together; see the module docstring."""

    def __init__(self, *, config: DQNConfig, observation_space, action_space, num_runs, rngs, env_config=None):
        # three independent child streams per run: weights, exploration, replay sampling
        # (spawning draws nothing from the generators, so the order against super() is free)
        rngs = list(rngs)
        children = [rng.spawn(3) for rng in rngs]
        super().__init__(config=config, observation_space=observation_space, action_space=action_space,
                         num_runs=num_runs, rngs=rngs, env_config=env_config,
                         explore_rngs=[ch[1] for ch in children])
        self.device = resolve_device(config.device)
        self.n_actions = require_discrete(action_space, "dqn")
        self.n_obs = int(np.prod(observation_space.shape))
        self.cfg = config
        R, C, O = num_runs, config.buffer_size, self.n_obs
        if R * C * (2 * O + 3) > 500_000_000:
            raise ConfigError(f"agent.buffer_size={C} over {R} runs needs {R * C * (2 * O + 3) * 4 / 1e9:.1f} GB "
                              "of replay; lower agent.buffer_size")
        self.net = StackedNetwork(QNetwork(O, self.n_actions, config.hidden, config.dueling), R, self.device)
        self.online = self.net.init_flat([ch[0] for ch in children])
        self.target = self.online.clone()  # theta^- starts as theta
        self.adam_m = self.net.zeros()
        self.adam_v = self.net.zeros()
        self.adam_t = torch.zeros(R, device=self.device)  # Adam's step count t per run (a tensor for the fused kernel)
        self.grad = self.net.zeros()  # d(sum of per-run losses)/d(online), filled each update
        self._sample = UniformStreams([ch[2] for ch in children], per_step=config.batch_size, block=SAMPLE_BLOCK)
        # replay rows: [s (O), a, r, s' (O), terminated]
        self.width = 2 * O + 3
        self.replay = torch.zeros(R * C, self.width, device=self.device)
        tensors = {name: getattr(self, name) for name in Learner.TENSORS}
        self.workers = update_workers(config.workers, R, self.device, tensors)
        if self.workers > 1:
            for t in tensors.values():  # before any view of them is taken
                t.share_memory_()
        self.learner = Learner(config, self.net, tensors)
        self._pool = None  # the helper processes, started at the first update (rl_lab.agents.workers)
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
        self.pos_R[rows] = (self.pos_R[rows] + 1) % self.cfg.buffer_size
        self.size_R[rows] = np.minimum(self.size_R[rows] + 1, self.cfg.buffer_size)

    def _targets(self, r, s2, term) -> torch.Tensor:
        return self.learner.targets(r, s2, term)

    def losses(self, s, a, r, s2, term, runs: torch.Tensor | None = None) -> torch.Tensor:
        """Per-run mean losses on minibatches ``(R, B, ...)`` (or ``(n, B, ...)`` of the
        runs ``runs``); fills ``self.grad`` (see :meth:`Learner.losses`)."""
        return self.learner.losses(s, a, r, s2, term, runs=runs)

    def _lr(self, t_R: np.ndarray) -> np.ndarray:
        """Step size at each run's update number t (0-based)."""
        c = self.cfg
        if c.lr_schedule == "linear":
            return c.lr + (c.lr_end - c.lr) * np.minimum(t_R / c.lr_horizon, 1.0)
        return np.full(t_R.shape, c.lr)

    def _count_step(self, active_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """This update's step sizes and Adam step counts; advances the active runs' counts."""
        lr_R = self._lr(self.updates_R)
        self.updates_R = self.updates_R + active_R
        self.adam_t.add_(torch.as_tensor(active_R, dtype=self.adam_t.dtype, device=self.device))
        return lr_R, self.updates_R

    def _settle(self, active_R: np.ndarray, loss_R: np.ndarray) -> np.ndarray:
        """Records the losses; a run whose loss is not finite took no step (its counts go
        back) and is reported as diverged."""
        bad = active_R & ~np.isfinite(loss_R)
        self.last_loss_R = np.where(active_R & ~bad, loss_R, self.last_loss_R)
        if bad.any():
            self.updates_R = self.updates_R - bad
            self.adam_t.sub_(torch.as_tensor(bad, dtype=self.adam_t.dtype, device=self.device))
            raise DivergenceError(runs=np.flatnonzero(bad), quantity="dqn loss")
        return loss_R

    def _sync_target(self, runs_R: np.ndarray) -> None:
        if not runs_R.any():
            return
        if self.cfg.tau == 1.0:
            idx = torch.as_tensor(np.flatnonzero(runs_R), device=self.device)
            self.target.index_copy_(0, idx, self.online.index_select(0, idx))
        else:  # Polyak: theta^- <- tau theta + (1 - tau) theta^-; weight 0 leaves a run as it is
            w = torch.as_tensor((self.cfg.tau * runs_R).astype(np.float32)[:, None], device=self.device)
            self.target.lerp_(self.online, w)

    def learn(self, batch: Transitions) -> None:
        # drawn every call, whatever the masks: run k's stream position depends on its own steps only
        u_RB = self._sample.next()
        mask_R = np.asarray(batch.mask_R, dtype=bool)
        rows = np.flatnonzero(mask_R)
        if rows.size == 0:
            return
        self._store(batch, rows)
        self.env_steps_R[rows] += 1
        # the article: one gradient step per env step once the buffer holds a batch
        active_R = mask_R & (self.size_R >= self.cfg.batch_size)
        if active_R.any():
            # Adam's first moment of a parameter whose gradient is 0 (a dead ReLU unit) decays
            # by 0.9 per step into denormal floats, and arithmetic on denormals is many times
            # slower on x86 CPUs: after some thousands of steps the update would slow down
            # several-fold (benchmarks/bench_dqn.py prints the update time). Flushing changes
            # values below 1.2e-38 only. It is a per-thread CPU flag, switched on for the
            # update and off again afterwards.
            flushed = torch.set_flush_denormal(True)
            try:
                self._update(u_RB, active_R)
            finally:
                if flushed:
                    torch.set_flush_denormal(False)
        if self.cfg.target_update == "steps":
            self._sync_target(mask_R & (self.env_steps_R % self.cfg.target_every == 0))

    def _update(self, u_RB: np.ndarray, active_R: np.ndarray) -> None:
        # uniform indices over each run's filled slots, from that run's own stream
        idx_RB = np.minimum((u_RB * self.size_R[:, None]).astype(np.int64), np.maximum(self.size_R - 1, 0)[:, None])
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
        weights under :class:`QNetwork`'s own parameter names (``trunk.0.weight``: ``(R,
        128, 4)``), the target's as ``target.<name>``, Adam's moments as
        ``adam_m.<name>``/``adam_v.<name>``; numpy per-run counters (``updates_R`` is
        Adam's t); and the exploration and replay-sampling stream positions (full batch
        only). Run k's rows are a QNetwork state_dict plus extras, so a saved run loads
        with ``QNetwork(...).load_state_dict(torch.load(path, weights_only=True),
        strict=False)``. The replay buffer is not included."""
        out: dict[str, Any] = {}
        for prefix, flat in zip(self.PREFIXES, (self.online, self.target, self.adam_m, self.adam_v)):
            for name, v in self.net.module_views(flat).items():
                out[prefix + name] = v.detach().to("cpu", copy=True).contiguous()
        out |= {"updates_R": self.updates_R.copy(), "env_steps_R": self.env_steps_R.copy(),
                "episodes_R": self.episodes_R.copy(), **super().state_dict(), "sample": self._sample.state_dict()}
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Loads a full-batch state (R rows; torch tensors or numpy arrays). The online
        weights are required; missing ``target.*`` is taken from them, and missing Adam
        state, counters or streams are left as they are (so weights alone load)."""
        def flat_of(prefix: str) -> torch.Tensor | None:
            keys = [prefix + n for n in self.net.names]
            if not all(k in state for k in keys):
                return None
            parts = []
            for k, n, shape in zip(keys, self.net.names, self.net.shapes):
                t = torch.as_tensor(state[k], dtype=torch.float32)
                if tuple(t.shape) != (self.num_runs, *shape):
                    raise ValueError(f"{k} has shape {tuple(t.shape)}, expected {(self.num_runs, *shape)} "
                                     f"({self.num_runs} runs of parameter {n!r})")
                # stored layout: 2-d weights transposed (see StackedNetwork)
                parts.append((t.transpose(1, 2) if t.ndim == 3 else t).reshape(self.num_runs, -1))
            return torch.cat(parts, dim=1).to(self.device)

        online = flat_of("")
        if online is None:
            raise ValueError(f"not a dqn state: needs the entries {', '.join(self.net.names)}")
        self.online.copy_(online)
        target = flat_of("target.")
        self.target.copy_(online if target is None else target)
        for prefix, buf in (("adam_m.", self.adam_m), ("adam_v.", self.adam_v)):
            loaded = flat_of(prefix)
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
        """:meth:`state_dict` plus the replay buffer and its write positions: everything a
        resumed run needs to continue exactly (rl_lab.checkpoint)."""
        return {**self.state_dict(), "replay": self.replay.detach().to("cpu", copy=True),
                "pos_R": self.pos_R.copy(), "size_R": self.size_R.copy(), "last_loss_R": self.last_loss_R.copy()}

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.load_state_dict(state)
        self.replay.copy_(torch.as_tensor(state["replay"]).to(self.device))
        self.pos_R[...] = np.asarray(state["pos_R"])
        self.size_R[...] = np.asarray(state["size_R"])
        self.last_loss_R[...] = np.asarray(state["last_loss_R"])

    # ------------------------------------------------------------ per run
    def module(self, k: int, target: bool = False) -> QNetwork:
        """Run k's network as a plain :class:`QNetwork` (CPU), e.g. to deploy or export."""
        net = QNetwork(self.n_obs, self.n_actions, self.cfg.hidden, self.cfg.dueling)
        net.load_state_dict(self.torch_state_dict(k, target=target))
        return net

    def torch_state_dict(self, k: int, target: bool = False) -> dict[str, torch.Tensor]:
        """Run k's weights as a :class:`QNetwork` state_dict (``torch.save`` it; it loads
        back with ``torch.load(path, weights_only=True)``)."""
        views = self.net.module_views((self.target if target else self.online)[k : k + 1])
        return {n: v[0].detach().cpu().contiguous().clone() for n, v in views.items()}
