"""Linear Q-learning on a fixed feature map, for all runs at once.

The action values are linear in features of the state, one weight vector per
action (the DPOAC paper: Duby et al., "Machine Learning Methods for Control
of a Double Pendulum on A Cart", 2022, sec. 5.3: "for any given state we
calculate the Q value for each action ... and choose the larger")::

    Q(s, a) = w_a . phi(s)

and the weights follow the paper's Algorithm 1 (sec. 6), semi-gradient TD(0)
with the Q-learning target::

    delta = r + gamma max_a' Q(s', a') - Q(s, a)
    w_a  <- w_a + alpha delta phi(s)            (only the taken action's w_a)

with no bootstrap when the episode terminated (a time-limit truncation does
bootstrap: the state after it is not terminal). For the Fourier basis each
feature has its own step size ``alpha / ||c_i||`` (Konidaris et al. 2011),
i.e. ``w_a <- w_a + alpha delta (step_scale * phi(s))``.

All runs share one ``(R, A, F)`` weight array ``w_RAF`` and are updated by one
vectorised step; run k only ever reads and writes row k, so its numbers do not
depend on the other runs in the batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rl_lab.agents.base import DivergenceError, Transitions, per_dimension, require_discrete
from rl_lab.agents.features import FourierFeatures, PaperFeatures, RawFeatures, fourier_size
from rl_lab.agents.value_based import ValueBasedAgent
from rl_lab.config import ConfigError, LinearQConfig

MAX_FEATURES = 100_000  # beyond this the basis is a config mistake (use agent.max_coupling)
MAX_WEIGHTS = 200_000_000  # runs x actions x features, as tabular_q's table cap


def make_features(config: LinearQConfig, n_dims: int, env_config: Any, space: Any = None):
    """The feature map ``config.features`` names, checked against the env."""
    if config.features == "raw":
        return RawFeatures(n_dims)
    if config.features == "paper":
        env_name = getattr(env_config, "name", None)
        if env_name != "dpoac" or n_dims != PaperFeatures.n_dims:
            raise ConfigError(
                f"agent.features=paper is the DPOAC paper's feature vector and needs env=dpoac "
                f"(got env={env_name!r} with {n_dims}-d observations); use agent.features=fourier or raw"
            )
        return PaperFeatures(L1=env_config.L1, L2=env_config.L2)
    # fourier
    # the Fourier basis maps them to [0, 1]
    bounds = per_dimension("bounds", config.bounds, env_config, n_dims, space=space)
    n_features = fourier_size(n_dims, config.order, config.max_coupling)
    if n_features > MAX_FEATURES:
        raise ConfigError(
            f"agent.order={config.order} on {n_dims}-d observations makes {n_features:,} Fourier features "
            f"(max {MAX_FEATURES:,}); lower agent.order or set agent.max_coupling"
        )
    low, high = zip(*bounds)
    return FourierFeatures(low=low, high=high, order=config.order, max_coupling=config.max_coupling)


class _LastFeatures:
    """Remembers phi of the last two observation batches.

    The runner's next observation is the following step's observation, so
    ``learn``'s ``phi(s')`` is ``act``'s ``phi(s)`` one step later: caching
    halves the feature work. Keyed by content, not identity (an env may reuse
    its buffers); a hit returns exactly what a recomputation would.
    """

    def __init__(self, features):
        self.features = features
        self._entries: list[tuple[np.ndarray, np.ndarray]] = []

    def __call__(self, obs_RO: np.ndarray) -> np.ndarray:
        for obs, phi in self._entries:
            if obs.shape == obs_RO.shape and (obs == obs_RO).all():
                return phi
        phi = self.features(obs_RO)
        self._entries = [(np.array(obs_RO, copy=True), phi), *self._entries[:1]]
        return phi


class LinearQ(ValueBasedAgent):
    """Weights ``w_RAF`` (runs x actions x features) of Q(s, a) = w_a . phi(s)."""

    observations = "Box; bounded, or env.bounds, for features=fourier"  # rl-lab-info's column

    @classmethod
    def memory_bytes(cls, *, config: LinearQConfig, observation_space: Any, action_space: Any, num_runs: int,
                     env_config: Any, **kwargs: Any) -> int:
        n_dims = int(np.prod(observation_space.shape))
        features = fourier_size(n_dims, config.order, config.max_coupling) if config.features == "fourier" else n_dims + 1
        return super().memory_bytes(num_runs=num_runs) + num_runs * int(action_space.n) * features * 8

    def __init__(self, *, config: LinearQConfig, observation_space, action_space, num_runs, rngs, env_config=None):
        super().__init__(
            config=config,
            observation_space=observation_space,
            action_space=action_space,
            num_runs=num_runs,
            rngs=rngs,
            env_config=env_config,
        )
        n_actions = require_discrete(action_space, "linear_q")
        n_dims = int(np.prod(observation_space.shape))
        self.features = make_features(config, n_dims, env_config, observation_space)
        n_weights = num_runs * n_actions * self.features.n_features
        if n_weights > MAX_WEIGHTS:
            raise ConfigError(
                f"{self.features.n_features:,} features x {n_actions} actions x {num_runs} runs is "
                f"{n_weights:,} weights; use a smaller basis"
            )
        self.alpha, self.gamma = config.alpha, config.gamma
        # per-feature step sizes: alpha for raw/paper, alpha / ||c|| for Fourier
        self.step_F = config.alpha * self.features.step_scale_F
        self.w_RAF = np.zeros((num_runs, n_actions, self.features.n_features))
        # Q(s, a) = init_q everywhere through the constant feature's weight
        self.w_RAF[:, :, self.features.bias_index] = config.init_q
        self._run_R = np.arange(num_runs)
        self._phi = _LastFeatures(self.features)
        self._q_cache: tuple[np.ndarray, np.ndarray] | None = None

    def q_values(self, obs_RNO: np.ndarray) -> np.ndarray:
        """(R, N, A) action values of each run at its N states (value-function plots)."""
        obs_RNO = np.asarray(obs_RNO)
        n_runs, n_states = obs_RNO.shape[:2]
        phi_RNF = self.features(obs_RNO.reshape(n_runs * n_states, -1)).reshape(n_runs, n_states, -1)
        return np.matmul(phi_RNF, self.w_RAF.transpose(0, 2, 1))

    def action_values(self, obs_RO: np.ndarray) -> np.ndarray:
        """(R, A) action values of every run at its own observation (acting)."""
        phi_RF = self._phi(obs_RO)
        q_RA = self._q(self.w_RAF, phi_RF)
        # learn() of this step needs Q(s, .) under the same weights: keep it,
        # keyed by the cached phi object, until the weights change
        self._q_cache = (phi_RF, q_RA)
        return q_RA

    @staticmethod
    def _q(w_RAF: np.ndarray, phi_RF: np.ndarray) -> np.ndarray:
        # a stacked matmul is one (A, F) x (F, 1) product per run: row k's
        # numbers are the same for any batch size
        return np.matmul(w_RAF, phi_RF[:, :, None])[:, :, 0]

    def learn(self, batch: Transitions) -> None:
        full = bool(batch.mask_R.all())
        run = self._run_R if full else np.flatnonzero(batch.mask_R)
        if run.size == 0:
            return
        phi_RF = self._phi(batch.obs_RO)
        cached = self._q_cache is not None and self._q_cache[0] is phi_RF
        q_RA = self._q_cache[1] if cached else None
        phi_next_RF = self._phi(batch.next_obs_RO)
        if full:  # the usual step: every run learns, no gathering copies
            w, phi_F, phi_next_F = self.w_RAF, phi_RF, phi_next_RF
            a, reward, terminated = batch.action_R, batch.reward_R, batch.terminated_R
        else:
            w, phi_F, phi_next_F = self.w_RAF[run], phi_RF[run], phi_next_RF[run]
            a, reward, terminated = batch.action_R[run], batch.reward_R[run], batch.terminated_R[run]
            q_RA = None if q_RA is None else q_RA[run]
        rows = self._run_R[: run.size]  # 0..n-1: row index into the gathered arrays
        with np.errstate(over="ignore", invalid="ignore"):
            q_sa = (self._q(w, phi_F) if q_RA is None else q_RA)[rows, a]
            q_next = self._q(w, phi_next_F).max(axis=1)
            # Algorithm 1's error; a terminal s' has value 0 (where, not a product: 0 * inf is nan)
            delta = reward + self.gamma * np.where(terminated, 0.0, q_next) - q_sa
            w_a = w[rows, a] + (delta[:, None] * self.step_F) * phi_F
        bad = ~(np.isfinite(delta) & np.isfinite(w_a).all(axis=1))
        self._q_cache = None
        if bad.any():
            # the healthy runs still take this step's update (the runner may
            # stop only the diverged ones, and they must match a run alone);
            # a diverged run keeps its last finite weights
            ok = ~bad
            self.w_RAF[run[ok], a[ok]] = w_a[ok]
            raise DivergenceError(runs=run[bad], quantity="linear_q weights")
        # one transition per run, so (run, a) never repeats within a step
        self.w_RAF[run, a] = w_a

    def state_dict(self) -> dict[str, Any]:
        return {"w_RAF": self.w_RAF.copy(), **super().state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        w = np.asarray(state["w_RAF"])
        if w.shape != self.w_RAF.shape:
            raise ValueError(f"w_RAF has shape {w.shape}, this agent's is {self.w_RAF.shape}")
        self.w_RAF[...] = w
        self._q_cache = None
        super().load_state_dict(state)
