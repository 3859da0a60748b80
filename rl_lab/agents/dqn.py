"""DQN for all R runs at once: R networks, R replay buffers, one batched update.

The CartPole article (Takashi Hasegawa, "Introduction to Reinforcement Learning for Robot
Developers", "Practical Implementation of Learning Using the DQN Algorithm"; DQN is Mnih et
al. 2013, https://arxiv.org/abs/1312.5602) trains Q(s, a; theta) on

    L(theta) = E[(y - Q(s, a; theta))^2],   y = r + gamma max_a' Q(s', a'; theta^-)

one gradient step per env step on a minibatch of 32 from a replay of 10,000, Adam at 5e-4,
gamma 0.98, a 2 x 128 ReLU MLP, theta^- synced after every 20th episode, and ``terminated``
only in the target (a time-limit truncation bootstraps). The options are those of the
overview "Reinforcement Learning: An Evolution from Games to Real-World Impact" (sec. 16):
Double DQN (van Hasselt et al. 2016, y = r + gamma Q(s', argmax_a' Q(s', a'; theta); theta^-)),
the dueling head (Wang et al. 2016), a Huber loss, Polyak targets, a scheduled step size, and
prioritized replay (Schaul et al. 2016, proportional: the weights (N P(i))^-beta / max w
scale each sample's loss, beta the schedule ``agent.per_beta`` over env steps, and the step's
|TD errors| set the sampled transitions' new priorities).

Everything else is the kit's: the replay (:class:`rl_lab.kit.replay.ReplayBuffer`), Adam
(:class:`rl_lab.kit.optim.Adam`), the target moves (:mod:`rl_lab.kit.target`), and the gradient
step of a range of runs on the fastest exact path with its worker processes
(:class:`rl_lab.batched.regression.TDStep`, :mod:`rl_lab.batched.workers`; the contract in
:mod:`rl_lab.batched`). Each run's generator is split into its weights' init, exploration,
replay sampling and (prioritized) stratified-draw streams.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from rl_lab.agents.base import (DivergenceError, Transitions, UniformStreams, check_finite, mlp_parameters,
                                require_discrete)
from rl_lab.agents.networks import NetworkError, q_network
from rl_lab.agents.value_based import epsilon_greedy
from rl_lab.batched.fused import FusedDQNStep
from rl_lab.batched.regression import TDStep
from rl_lab.batched.stacked import stack_module
from rl_lab.batched.workers import SharedStep, share_for_workers
from rl_lab.config import DQNConfig
from rl_lab.kit.off_policy import OffPolicyAgent
from rl_lab.kit.optim import Adam
from rl_lab.kit.target import sync_
from rl_lab.schedules import make_schedule

class Learner(TDStep):
    """DQN's targets and per-sample loss on :class:`~rl_lab.batched.regression.TDStep`'s step."""

    def __init__(self, cfg: DQNConfig, *args: Any):
        super().__init__(*args, max_grad_norm=cfg.max_grad_norm, n_step=cfg.n_step, gamma=cfg.gamma,
                         compiled=cfg.compile)
        self.cfg = cfg

    def targets(self, r, s2, term, online: torch.Tensor | None = None, target: torch.Tensor | None = None,
                discount: torch.Tensor | None = None) -> torch.Tensor:
        """y = r + gamma (1 - terminated) max_a' Q(s', a'; theta^-)  (Double: the online argmax; n-step:
        r the n-step return and gamma^m its ``discount``)."""
        online = self.online if online is None else online
        q_next_RBA = self.net.forward(self.net.views(self.target if target is None else target), s2)
        if self.cfg.double:
            a_star = self.net.forward(self.net.views(online), s2).argmax(dim=-1, keepdim=True)
            q_next = q_next_RBA.gather(-1, a_star).squeeze(-1)
        else:
            q_next = q_next_RBA.max(dim=-1).values
        return r + (self.cfg.gamma if discount is None else discount) * (1.0 - term) * q_next

    def loss_of_td(self, td: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample losses of the TD errors, and their slope in Q(s, a)."""
        if self.cfg.loss == "huber":  # 0.5 td^2 within delta, delta (|td| - delta/2) beyond; slope clip(td)
            delta = self.cfg.huber_delta
            abs_td = td.abs()
            return torch.where(abs_td < delta, 0.5 * td.square(), delta * (abs_td - 0.5 * delta)), td.clamp(-delta, delta)
        return td.square(), 2.0 * td  # the article's MSE, (y - Q(s, a))^2


class DQN(OffPolicyAgent):
    """DQN (article defaults), R runs trained together; see the module docstring."""

    action_spaces = ("discrete",)
    uses_epsilon = True  # explores by the runner's epsilon schedule: no uniform warm-up
    wants_envs_per_run = steps_all_envs = False  # one env per run, acted on as the article's loop does
    max_threads = None  # every core of the job: its batched products are large enough, and its workers set their own
    n_streams = 2  # the weights' init, the epsilon-greedy draws
    stream_order = ("own", "slots", "prioritized")

    @classmethod
    def memory_bytes(cls, *, config: DQNConfig, observation_space: Any, action_space: Any, num_runs: int,
                     **kwargs: Any) -> int:
        n_obs, n_actions = int(np.prod(observation_space.shape)), int(getattr(action_space, "n", 1))
        weights = 5 * 4 * mlp_parameters(config.network_spec(), n_obs, n_actions)  # online, target, 2 moments, grad
        explore = 2 * UniformStreams.BLOCK * 8
        return super().memory_bytes(config=config, observation_space=observation_space, action_space=action_space,
                                    num_runs=num_runs, envs_per_run=1) + num_runs * (weights + explore)

    def __init__(self, *, config: DQNConfig, action_space: Any, **kwargs: Any):
        require_discrete(action_space, "dqn")
        super().__init__(config=config, action_space=action_space, **kwargs)
        cfg, R = config, self.num_runs
        self.cfg = cfg
        self.learning_starts = cfg.batch_size if cfg.learning_starts is None else cfg.learning_starts
        self._lr_schedule = make_schedule(cfg.lr, "agent.lr")
        try:
            self.net = stack_module(q_network(cfg.network_spec(), self.n_obs, self.n_actions, dueling=cfg.dueling),
                                    num_runs=R, device=self.device, backprop=cfg.backprop)
            self.online = self.net.init_flat(self.stream(0))
        except ValueError as exc:  # a module the stack cannot hold or initialise per run
            raise NetworkError(f"agent.network: {exc}") from exc
        self.target = self.online.clone()  # theta^- starts as theta
        self.adam = Adam(self.online, lr=cfg.lr, net=self.net, eps=cfg.adam_eps)
        self.adam_m, self.adam_v, self.adam_t, self.grad = self.adam.exp_avg, self.adam.exp_avg_sq, self.adam.steps, self.adam.grads
        self._explore = UniformStreams(self.stream(1), per_step=2)  # explore or not, then the action (epsilon_greedy)
        tensors = {name: getattr(self, name) for name in Learner.TENSORS}
        if self.replay.per is not None:  # the step's importance weights in, TD errors out
            tensors |= {name: torch.zeros(R, cfg.batch_size, device=self.device) for name in Learner.PER_TENSORS}
        self.workers = share_for_workers(cfg.workers, R, self.device, tensors, self.replay)
        self.net.keep_views(self.online, self.target, self.grad)
        self.learner = Learner(cfg, self.net, tensors, self.adam, self.replay)
        self.shared_step = SharedStep(self.learner, num_runs=R, workers=self.workers, batch_size=cfg.batch_size)
        self._loss_R = np.full(R, np.nan)
        self.updates_R = np.zeros(R, dtype=np.int64)  # gradient steps taken (Adam's t)
        self.episodes_R = np.zeros(R, dtype=np.int64)  # finished episodes
        self.last_loss_R = np.full(R, np.nan)  # the latest loss of each run (diagnostics)

    # ---------------------------------------------------------------- acting
    def _q(self, flat: torch.Tensor, obs_RNO: torch.Tensor) -> torch.Tensor:
        return self.net.forward(self.net.views(flat), obs_RNO)

    def policy_action(self, obs_RBO: torch.Tensor, epsilon_R: np.ndarray) -> np.ndarray:
        return epsilon_greedy(self._q(self.online, obs_RBO)[:, 0].cpu().numpy(), epsilon_R, self._explore.next())[:, None]

    def greedy_action(self, obs_RBO: torch.Tensor) -> torch.Tensor:
        return self._q(self.online, obs_RBO).argmax(dim=-1)

    @property
    def greedy_rows_exact(self) -> bool:
        return self.net.hand  # the hand-written ReLU MLP computes single rows bit for bit (ReluMLPStack.forward_rows)

    def greedy_of_run(self, k: int, obs_NO: np.ndarray) -> np.ndarray:
        """Run k's greedy actions at N observations, each row as for that observation alone."""
        return self.net.argmax_rows(self.online, k, np.asarray(obs_NO).reshape(-1, self.n_obs))

    def q_values(self, obs_RNO: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self._q(self.online, self.tensor(obs_RNO)).cpu().numpy().astype(np.float64)

    # -------------------------------------------------------------- learning
    def minibatch(self, u_RB: np.ndarray) -> dict[str, Any]:
        """The slots only (and prioritized, their weights): the TD step gathers them, in each worker."""
        slots_RB, w_RB = self.draw(u_RB)
        return {"slot": slots_RB, "weight": w_RB}

    def update(self, b: dict[str, Any], active_R: np.ndarray) -> dict[str, torch.Tensor]:
        if b["weight"] is not None:
            self.learner.per_w.copy_(torch.as_tensor(b["weight"].astype(np.float32), device=self.device))
        lr_R, t_R = self._count_step(active_R)
        self.shared_step(b["slot"], active_R, lr_R, t_R, self._loss_R)
        if b["weight"] is not None:  # the runs that stepped: their samples' priorities from the new |TD errors|
            self.replay.update_priorities(b["slot"], self.learner.per_td.cpu().numpy(), active_R & np.isfinite(self._loss_R))
        return {"loss": torch.as_tensor(self._settle(active_R, self._loss_R))}

    def _count_step(self, active_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """This update's step sizes (``agent.lr`` over updates or env steps) and Adam step counts."""
        lr_R = self._lr_schedule(self.updates_R if self._lr_schedule.unit == "updates" else self.env_steps_R)
        self.updates_R = self.updates_R + active_R
        return lr_R, self.updates_R

    def _settle(self, active_R: np.ndarray, loss_R: np.ndarray) -> np.ndarray:
        """Records the losses; a run whose loss is not finite took no step and is reported."""
        bad = active_R & ~np.isfinite(loss_R)
        self.last_loss_R = np.where(active_R & ~bad, loss_R, self.last_loss_R)
        if bad.any():
            self.updates_R = self.updates_R - bad  # adam_t: never advanced for them
            raise DivergenceError(runs=np.flatnonzero(bad), quantity="dqn loss")
        return loss_R.copy()

    def learn(self, batch: Transitions) -> None:
        super().learn(batch)
        self.sync_by_steps(np.asarray(batch.mask_R, dtype=bool))

    def sync_by_steps(self, learned_R: np.ndarray) -> None:
        """``agent.target_update=steps``: theta^- follows theta at every ``target_every``-th env step of a run."""
        if self.cfg.target_update == "steps":
            sync_(self.target, self.online, self.cfg.tau, learned_R & (self.env_steps_R % self.cfg.target_every == 0))

    def end_episodes(self, done_R: np.ndarray) -> None:
        done_R = np.asarray(done_R, dtype=bool)
        self.episodes_R += done_R
        if self.cfg.target_update == "episodes":  # the article syncs after every 20th episode of the run
            sync_(self.target, self.online, self.cfg.tau, done_R & (self.episodes_R % self.cfg.target_every == 0))
        check_finite(self.online, done_R, "dqn weights")

    def fused_step(self, env: Any) -> FusedDQNStep | None:
        return FusedDQNStep.build(self, env) if self.cfg.compile else None  # the whole step as one graph

    def close(self) -> None:
        """Stops the update helpers (``agent.workers``); the agent still acts afterwards."""
        self.shared_step.close()

    # ---------------------------------------------------------------- state
    COUNTERS = ("updates_R", "episodes_R")

    def tensors(self) -> dict[str, Any]:
        return {"explore": self._explore}  # the networks and Adam: in the module's layout (state_dict)

    def _flats(self) -> dict[str, torch.Tensor]:  # online weights keep the module's own names
        return {"": self.online, "target.": self.target, "adam_m.": self.adam_m, "adam_v.": self.adam_v}

    def state_dict(self) -> dict[str, Any]:
        """The online weights under the network's own parameter names (run k's rows load into
        ``agent.network``'s module with ``strict=False``), ``target.<name>``, Adam's moments as
        ``adam_m.<name>``/``adam_v.<name>``, the counters (``updates_R`` is Adam's t) and the
        streams; the replay is the checkpoint's (:meth:`checkpoint_state`)."""
        return {**self.net.named_state(self._flats()), **{k: getattr(self, k).copy() for k in self.COUNTERS},
                "last_loss_R": self.last_loss_R.copy(), **super().state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Loads R rows; the online weights are required, a missing target is taken from them, and
        missing Adam state, counters or streams stay as they are (so weights alone load)."""
        self.net.load_named_state(state, self._flats(), what="dqn", defaults={"target.": ""})
        for key in (*self.COUNTERS, "last_loss_R"):
            if key in state:
                getattr(self, key)[...] = np.asarray(state[key])
        self.adam_t.copy_(torch.as_tensor(self.updates_R, dtype=self.adam_t.dtype))
        if "vector_steps" in state:  # the counters and streams of the base
            super().load_state_dict(state)

    # ------------------------------------------------------------ per run
    def module(self, k: int, target: bool = False) -> nn.Module:
        """Run k's network as a plain CPU module, e.g. to deploy or export."""
        return self.net.run_module(self.target if target else self.online, k)

    def torch_state_dict(self, k: int, target: bool = False) -> dict[str, torch.Tensor]:
        """Run k's weights as the network's own state_dict (loads with ``torch.load(path, weights_only=True)``)."""
        return self.net.run_state_dict(self.target if target else self.online, k)
