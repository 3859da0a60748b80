"""Typed configuration: every hyperparameter is a dataclass field here.

The dataclasses are stored in Hydra's ConfigStore as schemas (group
``schema/<group>``); the YAML options in ``conf/<group>/<name>.yaml`` extend
them (``defaults: [/schema/agent/tabular_q@_here_, _self_]``). OmegaConf then
rejects unknown keys and wrong types at composition, before anything runs.

Ranges (``episodes >= 1``, ``0 <= epsilon <= 1``) are not something OmegaConf
types can say, so fields carry them as metadata (:func:`field`) and
:func:`validate` checks the whole tree, naming the full key on failure.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from dataclasses import dataclass
from typing import Any, ClassVar, Optional

import gymnasium
from omegaconf import MISSING, DictConfig, OmegaConf

from rl_lab.logged import SUMMARY_METRICS, describes


class ConfigError(ValueError):
    """A config value outside its allowed range; the message names the key."""


# a scheduled setting's type: a number (held) or a schedule mapping of ScheduleConfig's shape
# (OmegaConf has no union of a float and a dataclass, so the check is validate()'s: check_schedule)
Scheduled = Any


def field(
    default: Any = MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[Any, ...] | None = None,
    factory: Any = None,
    units: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field whose allowed range :func:`validate` checks. ``units``: the field is
    scheduled (a number, or a schedule mapping of :class:`ScheduleConfig`'s shape) and these
    are the counters its schedule may run over; the range then holds for the schedule's values."""
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "units": units}
    meta = {k: v for k, v in meta.items() if v is not None}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(meta: dict[str, Any]) -> str:
    if "units" in meta:  # a scheduled setting: its values' range and its counters
        values = _range_text({k: v for k, v in meta.items() if k != "units"}) if len(meta) > 1 else "any value"
        return f"{values}; a number or a schedule over {' or '.join(meta['units'])}"
    if "choices" in meta:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo = f"{meta['ge']} <=" if "ge" in meta else f"{meta['gt']} <" if "gt" in meta else ""
    hi = f"<= {meta['le']}" if "le" in meta else f"< {meta['lt']}" if "lt" in meta else ""
    return " ".join(p for p in (lo, "value", hi) if p)


def _in_range(value: Any, meta: dict[str, Any]) -> bool:
    meta = {k: v for k, v in meta.items() if k != "units"}
    if "choices" in meta:
        return value in meta["choices"]
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if v is None:
            continue
        if isinstance(v, float) and math.isnan(v):
            return False
        if "ge" in meta and not v >= meta["ge"]:
            return False
        if "gt" in meta and not v > meta["gt"]:
            return False
        if "le" in meta and not v <= meta["le"]:
            return False
        if "lt" in meta and not v < meta["lt"]:
            return False
    return True


def validate(obj: Any, path: str = "") -> None:
    """Check every field range and every ``check()`` hook below ``obj``.

    Raises :class:`ConfigError` naming the first offending key, e.g.
    ``runner.episodes=0 is out of range: allowed 1 <= value``.
    """
    if not dataclasses.is_dataclass(obj):
        return
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{path}{f.name}"
        if "units" in f.metadata:
            check_schedule(value, key, dict(f.metadata))
            continue
        if f.metadata and not _in_range(value, dict(f.metadata)):
            raise ConfigError(
                f"{key}={value!r} is out of range: allowed {_range_text(dict(f.metadata))}"
            )
        validate(value, key + ".")
    check = getattr(obj, "check", None)
    if callable(check):
        for sub_key, message in check():
            raise ConfigError(f"{path}{sub_key}: {message}")


def schedule_config(value: Any, key: str) -> "ScheduleConfig":
    """A scheduled setting as a :class:`ScheduleConfig`: a number is that value held
    (``constant``); a mapping is read key by key (an unknown key is named with the known ones)."""
    from collections.abc import Mapping

    if isinstance(value, ScheduleConfig):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return ScheduleConfig(name="constant", start=float(value))
    if isinstance(value, (Mapping, DictConfig)):
        known = [f.name for f in dataclasses.fields(ScheduleConfig)]
        unknown = sorted(set(value) - set(known))
        if unknown:
            raise ConfigError(f"{key}.{unknown[0]} is not a schedule setting; known: {', '.join(known)}")
        return ScheduleConfig(**{k: value[k] for k in value})
    raise ConfigError(f"{key}={value!r} is neither a number nor a schedule "
                      "({name: linear, start: ..., end: ..., horizon: ..., unit: ...})")


def check_schedule(value: Any, key: str, meta: dict[str, Any]) -> None:
    """A scheduled setting's kind, unit and values: ``start`` within the field's range, and a
    decay's ``end`` within it with open bounds closed (a step size may decay to 0)."""
    from rl_lab.registry import schedules

    sc = schedule_config(value, key)
    try:
        schedules.load(sc.name)
    except Exception as exc:  # RegistryError: an unknown kind, listed with the known ones
        raise ConfigError(f"{key}.name={sc.name!r}: {exc}") from None
    if sc.unit not in meta["units"]:
        raise ConfigError(f"{key}.unit={sc.unit!r} is out of range: allowed one of "
                          f"{', '.join(repr(u) for u in meta['units'])}")
    if sc.name != "constant" and sc.horizon is None:
        raise ConfigError(f"{key}.horizon is null: a {sc.name} schedule needs its length (a preset's "
                          f"${{runner.steps}} is null under an episode budget); set {key}.horizon=N, or {key}=<number> "
                          "to hold one value")
    if sc.name != "constant" and not (isinstance(sc.horizon, int) and sc.horizon >= 1):
        raise ConfigError(f"{key}.horizon={sc.horizon!r} is out of range: allowed 1 <= value")
    values = {k: v for k, v in meta.items() if k != "units"}
    closed = {("ge" if k == "gt" else "le" if k == "lt" else k): v for k, v in values.items()}
    for name, v, allowed in (("start", sc.start, values), ("end", sc.end, closed)):
        if name == "end" and sc.name == "constant":
            continue
        if not isinstance(v, (int, float)) or not _in_range(v, allowed):
            shown = f"{key}={v!r}" if isinstance(value, (int, float)) else f"{key}.{name}={v!r}"
            raise ConfigError(f"{shown} is out of range: allowed {_range_text(allowed)}")


def _check_bounds(key: str, bounds: Optional[list[list[float]]]) -> list[tuple[str, str]]:
    if bounds is None:
        return []
    for i, pair in enumerate(bounds):
        if len(pair) != 2:
            return [(key, f"entry {i} must be [low, high], got {list(pair)}")]
        low, high = pair
        if not low < high:
            return [(key, f"entry {i} needs low < high, got low={low}, high={high}")]
    return []


# --------------------------------------------------------------------- envs
@dataclass
class EnvConfig:
    # the field holding the episode time limit (evaluation caps episodes through it)
    time_limit_field: ClassVar[Optional[str]] = None
    # which observation index is the pole/lower-rod angle (the heuristic agent's input)
    angle_index: ClassVar[Optional[int]] = None
    observation_names: ClassVar[tuple[str, ...]] = ()  # for plot labels
    reward_threshold: ClassVar[Optional[float]] = None  # "solved" return (runner.threshold's default)

    name: str = MISSING  # registry name of the env (== the config option name)
    # typical [low, high] of each observation dimension; discretising and
    # normalising agents use these when their own bounds are null
    bounds: Optional[list[list[float]]] = None
    # default bins per dimension for discretising agents (tabular_q with agent.bins null)
    bins: Optional[list[int]] = field(None, ge=1)

    def check(self) -> list[tuple[str, str]]:
        return _check_bounds("bounds", self.bounds)

    def episode_limit(self) -> Optional[int]:
        """The episode time limit in steps (None: the env has none)."""
        return getattr(self, self.time_limit_field) if self.time_limit_field else None

    def solved_return(self) -> Optional[float]:
        """The return that counts as solved (``runner.threshold``'s default; None: none)."""
        return self.reward_threshold

    def label(self) -> str:
        """How runs, plots and tags name this env (``cartpole``; ``Acrobot-v1`` for env=gym)."""
        return self.name


# Gymnasium's registration of CartPole-v1 is the source of its time limit and "solved" return
_CARTPOLE_V1 = gymnasium.spec("CartPole-v1")


@dataclass
class CartPoleConfig(EnvConfig):
    time_limit_field: ClassVar[Optional[str]] = "max_episode_steps"
    angle_index: ClassVar[Optional[int]] = 2
    reward_threshold: ClassVar[Optional[float]] = _CARTPOLE_V1.reward_threshold
    observation_names: ClassVar[tuple[str, ...]] = (
        "cart position x (m)", "cart velocity (m/s)", "pole angle theta (rad)", "pole angular velocity (rad/s)")

    name: str = "cartpole"
    max_episode_steps: int = field(_CARTPOLE_V1.max_episode_steps, ge=1)  # time limit (CartPole-v1's spec)
    sutton_barto_reward: bool = False  # Gymnasium's option: 0 per step, -1 on failure


@dataclass
class DPOACConfig(EnvConfig):
    """Double inverted pendulum on a cart: every setting of the env, defined here once.

    ``rl_lab.envs.dpoac`` builds its envs (``DPOACEnv(m1=0.6)``,
    ``gym.make("rl_lab/DPOAC-v0", ...)``, rl-lab's ``env=dpoac``) from this
    schema and :func:`validate`, so defaults and ranges live only here. The
    ``lt=math.inf`` bounds keep the physics finite.
    """

    time_limit_field: ClassVar[Optional[str]] = "max_steps"
    angle_index: ClassVar[Optional[int]] = 1
    reward_threshold: ClassVar[Optional[float]] = 475.0  # as CartPole-v1: 95% of the 500-step episode
    observation_names: ClassVar[tuple[str, ...]] = (
        "cart position x (m)", "lower rod angle theta1 (rad)", "upper rod angle theta2 (rad)",
        "cart velocity (m/s)", "theta1' (rad/s)", "theta2' (rad/s)")

    name: str = "dpoac"
    m_cart: float = field(1.5, gt=0.0, lt=math.inf)  # cart mass, kg (Bogdanov 2004)
    m1: float = field(0.5, gt=0.0, lt=math.inf)  # lower rod mass, kg
    m2: float = field(0.75, gt=0.0, lt=math.inf)  # upper rod mass, kg
    L1: float = field(0.5, gt=0.0, lt=math.inf)  # lower rod length, m
    L2: float = field(0.75, gt=0.0, lt=math.inf)  # upper rod length, m
    g: float = field(9.81, ge=0.0, lt=math.inf)  # gravity, m/s^2
    dt: float = field(0.02, gt=0.0, lt=math.inf)  # control step, s (the paper's 0.02)
    max_steps: int = field(500, ge=1)  # truncation: 500 steps = 10 s as in the paper
    x_threshold: float = field(2.4, gt=0.0, lt=math.inf)  # |x| beyond this ends the episode, m
    # |theta_i| beyond this ends it (default: a rod below horizontal)
    theta_threshold: float = field(math.pi / 2, gt=0.0, le=math.pi)
    force_max: float = field(30.0, gt=0.0, lt=math.inf)  # F: every force lies in [-F, F], N
    force_levels: Optional[int] = field(2, ge=2)  # K evenly spaced forces (2: left/right); null: continuous in [-F, F]
    integrator: str = field("rk4", choices=("rk4", "dop853"))  # dop853: scipy reference
    # RK4 substeps per dt; why 2: rl_lab/envs/dpoac/model.py, figures: benchmarks/bench_dpoac.py --accuracy
    substeps: int = field(2, ge=1)
    # start angles ~ U(-init_noise, init_noise), rad; below theta_threshold (and x_threshold with perturb_all)
    init_noise: float = field(0.1, ge=0.0)
    perturb_all: bool = False  # true: all six start states perturbed, not only the angles
    reward: str = field("alive", choices=("alive", "shaped"))  # shaped: upright/centred bonus in [0, 1]

    def check(self) -> list[tuple[str, str]]:
        # a start outside the failure bounds would end its episode at the first step
        limit, bound = self.theta_threshold, "theta_threshold"
        if self.perturb_all and self.x_threshold < limit:
            limit, bound = self.x_threshold, "x_threshold"
        problems = super().check()
        if not self.init_noise < limit:
            problems.append(("init_noise", f"{self.init_noise!r} is out of range: allowed 0.0 <= value < {limit:g} "
                                           f"({bound}), so that starts lie inside the failure bounds"))
        return problems


def gymnasium_spec(env_id: str) -> gymnasium.envs.registration.EnvSpec:
    """The registered spec of ``env_id`` (``"module:Id"`` imports ``module`` first, as
    ``gymnasium.make`` does), or a one-line :class:`ConfigError` naming ``env.id`` with the
    closest registered ids."""
    import difflib
    import importlib

    name = env_id
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError(f"env.id={env_id!r}: module {module!r} does not import ({exc})") from None
    if name in gymnasium.registry:
        return gymnasium.registry[name]
    namespace = name.split("/")[0] if "/" in name else None
    if namespace is not None and not any(spec.namespace == namespace for spec in gymnasium.registry.values()):
        return _spec_from_namespace_package(env_id, name, namespace)
    close = difflib.get_close_matches(name, list(gymnasium.registry), n=5, cutoff=0.5)
    hint = f"closest: {', '.join(close)}" if close else "see gymnasium.pprint_registry()"
    raise ConfigError(f"env.id={env_id!r} is not a registered Gymnasium id; {hint}")


# Gymnasium namespaces whose ids a package registers when it is imported: (module, install command)
NAMESPACE_PACKAGES = {"ALE": ("ale_py", "pip install ale-py")}


def _spec_from_namespace_package(env_id: str, name: str, namespace: str) -> gymnasium.envs.registration.EnvSpec:
    """The spec of an id whose namespace no imported package registered yet: a known package's
    (ALE: ale-py) is imported to register it, or named with its install command if missing."""
    import importlib

    if namespace not in NAMESPACE_PACKAGES:
        raise ConfigError(f"env.id={env_id!r}: no installed package registers the {namespace}/ namespace; install the "
                          f"one that provides it and import it through the id: env.id=<module>:{name}")
    module, install = NAMESPACE_PACKAGES[namespace]
    try:
        importlib.import_module(module)
    except ImportError:
        raise ConfigError(f"env.id={env_id!r} needs {module.replace('_', '-')}, which is not installed "
                          f"(it registers the {namespace}/ ids): {install}") from None
    if name not in gymnasium.registry:
        raise ConfigError(f"env.id={env_id!r} is not among the {namespace}/ ids that {module} registers; see "
                          f"gymnasium.pprint_registry()")
    return gymnasium.registry[name]


@dataclass
class GymEnvConfig(EnvConfig):
    """Any registered Gymnasium id (``env=gym env.id=Acrobot-v1``), R x E sub-envs through
    ``rl_lab.envs.gym``. Time limit and "solved" return come from the id's spec unless set here."""

    time_limit_field: ClassVar[Optional[str]] = "max_episode_steps"

    name: str = "gym"
    id: Optional[str] = None  # a registered Gymnasium id (``module:Id`` imports module first), e.g. Acrobot-v1
    kwargs: dict[str, Any] = field(factory=dict)  # keyword arguments of gymnasium.make: +env.kwargs.g=9.81
    max_episode_steps: Optional[int] = field(None, ge=1)  # time limit; null: the spec's max_episode_steps
    reward_threshold: Optional[float] = None  # the "solved" return; null: the spec's reward_threshold
    # auto: rl-lab's batched vector env where it has one (CartPole-v1, Pendulum-v1, Acrobot-v1, MountainCar-v0,
    # MountainCarContinuous-v0) or the id's own where it seeds each sub-env, else sync; sync:
    # gymnasium's SyncVectorEnv (one process, checkpointable for classic control); async: AsyncVectorEnv
    # (one process per sub-env, for slow envs; no checkpoints)
    vectorization: str = field("auto", choices=("auto", "sync", "async"))

    def check(self) -> list[tuple[str, str]]:
        if self.id is None:
            return [("id", "env=gym needs a Gymnasium id, e.g. env=gym env.id=Acrobot-v1")]
        gymnasium_spec(self.id)  # raises ConfigError naming env.id
        return super().check()

    def episode_limit(self) -> Optional[int]:
        return self.max_episode_steps if self.max_episode_steps is not None else gymnasium_spec(self.id).max_episode_steps

    def solved_return(self) -> Optional[float]:
        return self.reward_threshold if self.reward_threshold is not None else gymnasium_spec(self.id).reward_threshold

    def label(self) -> str:
        return self.id


# ------------------------------------------------------------------- agents
@dataclass
class AgentConfig:
    name: str = MISSING  # registry name of the agent (== the config option name)


@dataclass
class TabularQConfig(AgentConfig):
    name: str = "tabular_q"
    alpha: float = field(0.1, gt=0.0, le=1.0)  # step size in Q <- (1-alpha) Q + alpha target
    gamma: float = field(0.99, ge=0.0, le=1.0)  # discount factor
    # bins per observation dimension (one value is used for every dimension); null: the env's `bins`
    bins: Optional[list[int]] = field(None, ge=1)
    # [low, high] clip bounds per dimension; null takes the env's `bounds`
    bounds: Optional[list[list[float]]] = None
    init_q: float = 0.0  # initial Q value; > 0 is optimistic and explores more

    def check(self) -> list[tuple[str, str]]:
        return _check_bounds("bounds", self.bounds)


@dataclass
class LinearQConfig(AgentConfig):
    """Linear Q-learning, Q(s, a) = w_a . phi(s) (DPOAC paper, sec. 5.3 and Algorithm 1)."""

    name: str = "linear_q"
    # step size alpha of w_a <- w_a + alpha delta phi(s) (Fourier: alpha / ||c|| per feature)
    alpha: float = field(0.0005, gt=0.0)
    gamma: float = field(0.99, ge=0.0, le=1.0)  # discount factor
    # feature map phi: fourier (Konidaris et al. 2011), raw (obs + bias), paper (DPOAC's vector + bias)
    features: str = field("fourier", choices=("fourier", "raw", "paper"))
    order: int = field(3, ge=1)  # Fourier order n: coefficients c in {0..n}^D
    # Fourier only: at most this many non-zero entries per c (null: all (n+1)^D features)
    max_coupling: Optional[int] = field(None, ge=1)
    # Fourier only: [low, high] per dimension mapped to [0, 1]; null takes the env's `bounds`
    bounds: Optional[list[list[float]]] = None
    init_q: float = 0.0  # initial Q(s, a) everywhere (the bias weight); > 0 is optimistic

    def check(self) -> list[tuple[str, str]]:
        return _check_bounds("bounds", self.bounds)


@dataclass
class RandomAgentConfig(AgentConfig):
    name: str = "random"


@dataclass
class HeuristicConfig(AgentConfig):
    """The overview's basic policy: push left when the angle is negative, else right."""

    name: str = "heuristic"
    # observation index of the angle; null: the env's (CartPole: pole angle, DPOAC: lower rod)
    angle_index: Optional[int] = field(None, ge=0)


@dataclass
class LQRConfig(AgentConfig):
    """DPOAC's classical-control reference (rl_lab/agents/lqr.py): u = -K s, snapped to the force levels (unsnapped with env.force_levels=null)."""

    name: str = "lqr"
    # diagonal of the state weight Q (Bogdanov 2004): [x, th1, th2, x', th1', th2']
    q_diag: list[float] = field(factory=lambda: [5.0, 50.0, 50.0, 20.0, 700.0, 700.0], ge=0.0)
    r: float = field(1.0, gt=0.0)  # control weight R

    def check(self) -> list[tuple[str, str]]:
        if len(self.q_diag) != 6:
            return [("q_diag", f"needs 6 entries (one per state component), got {len(self.q_diag)}")]
        return []


@dataclass
class PolicyConfig(AgentConfig):
    """What the policy-gradient agents share (rl_lab/kit/on_policy.py); defaults are Stable-Baselines3's."""

    # actor and critic, each a Hydra `_target_` module built with n_inputs and n_outputs filled in
    # (the critic's n_outputs is 1); SB3's default policy: 2 x 64 tanh
    network: dict[str, Any] = dataclasses.field(default_factory=lambda: {
        "_target_": "rl_lab.agents.networks.MLP", "hidden": [64, 64], "activation": "tanh"})
    ortho_init: bool = True  # orthogonal init, gains sqrt(2) / 0.01 (actor out) / 1 (critic out), as SB3
    # one network for both, with A + 1 outputs (A logits, or a Box's A means; the last is the value): a shared trunk (false: two networks)
    share_trunk: bool = False
    # a Box action space: the Gaussian acts in [-1, 1] units mapped onto [low, high] (SB3's advice for Boxes
    # far from [-1, 1]); false: in the env's units, the log-std starting at 0 (SB3's default)
    scale_actions: bool = False
    log_std_init: float = 0.0  # a Box: the Gaussian's initial log-std, every dimension (SB3's log_std_init)
    n_steps: int = field(2048, ge=1)  # vector steps per rollout (each of a run's envs_per_run envs: n_steps cells)
    gamma: float = field(0.99, ge=0.0, le=1.0)  # discount factor
    gae_lambda: float = field(0.95, ge=0.0, le=1.0)  # GAE's lambda (1: n-step returns to the rollout's end)
    # Adam's (A2C: RMSprop's) step size: a number, or a schedule over the run's env steps (SB3's linear_schedule:
    # {name: linear, start: 3.0e-4, end: 0.0, horizon: ${runner.steps}})
    lr: Scheduled = field(3e-4, gt=0.0, units=("steps",))
    normalize_advantage: bool = True  # per minibatch
    ent_coef: Scheduled = field(0.0, ge=0.0, units=("steps",))  # entropy bonus weight: a number or a schedule over env steps
    vf_coef: float = field(0.5, ge=0.0)  # value loss weight
    max_grad_norm: Optional[float] = field(0.5, gt=0.0)  # per-run gradient-norm clip (null: none)
    adam_eps: float = field(1e-8, gt=0.0)  # Adam's epsilon (torch's default; SB3 uses 1e-5)
    device: str = field("cpu", choices=("cpu", "cuda"))  # torch device of the networks
    # SB3's VecNormalize per run (rl_lab/kit/normalize.py): observations by their running mean and std, frozen in evaluation
    normalize_obs: bool = False
    normalize_reward: bool = False  # rewards over the running std of the discounted return (gamma: agent.gamma)
    clip_obs: float = field(10.0, gt=0.0)  # normalised observations clipped to [-clip_obs, clip_obs] (VecNormalize's)
    clip_reward: float = field(10.0, gt=0.0)  # scaled rewards clipped to [-clip_reward, clip_reward] (VecNormalize's)
    norm_eps: float = field(1e-8, gt=0.0)  # VecNormalize's epsilon under the square roots

    def check(self) -> list[tuple[str, str]]:
        if not isinstance(self.network.get("_target_"), str):
            return [("network", "needs a _target_ (e.g. agent.network._target_=rl_lab.agents.networks.MLP)")]
        return []


@dataclass
class PPOConfig(PolicyConfig):
    """PPO (Schulman et al. 2017); defaults are Stable-Baselines3's PPO."""

    name: str = "ppo"
    batch_size: int = field(64, ge=1)  # minibatch, in rollout cells per run
    n_epochs: int = field(10, ge=1)  # passes over each rollout
    clip_range: Scheduled = field(0.2, gt=0.0, units=("steps",))  # c of the clipped surrogate: a number or a schedule
    clip_range_vf: Optional[float] = field(None, gt=0.0)  # clip the value around the rollout's (null: no clip)
    # a run's update stops at the first minibatch whose approximate KL passes 1.5 target_kl, as SB3 (null: never)
    target_kl: Optional[float] = field(None, gt=0.0)
    # processes sharing each minibatch's gradient step, each with its share of the runs (rl_lab/batched/workers.py);
    # null: the job's cores (a lone CLI job: all) with >= 4 runs each, on CPU; 1: this process only
    workers: Optional[int] = field(None, ge=1)
    # torch.compile (needs g++): each minibatch's step (gather, loss, backward, clip, Adam) as one graph
    # (rl_lab/batched/graph_step.py); equal to the eager path within float tolerance, not bit for bit
    compile: bool = False

    def check(self) -> list[tuple[str, str]]:
        return super().check() or compile_problems(self.compile, self.device)


@dataclass
class A2CConfig(PolicyConfig):
    """A2C (Mnih et al. 2016), synchronous; defaults are Stable-Baselines3's A2C."""

    name: str = "a2c"
    n_steps: int = field(5, ge=1)  # vector steps per rollout: one gradient step each
    gae_lambda: float = field(1.0, ge=0.0, le=1.0)  # 1: n-step returns to the rollout's end (SB3's default)
    lr: Scheduled = field(7e-4, gt=0.0, units=("steps",))  # RMSprop's step size: a number or a schedule over env steps
    normalize_advantage: bool = False  # SB3's default for A2C
    optimizer: str = field("rmsprop", choices=("rmsprop", "adam"))  # SB3's A2C: RMSprop(alpha=0.99, eps=1e-5)
    rms_alpha: float = field(0.99, gt=0.0, lt=1.0)  # RMSprop's smoothing constant
    rms_eps: float = field(1e-5, gt=0.0)  # RMSprop's epsilon


@dataclass
class ReinforceConfig(PolicyConfig):
    """REINFORCE (Williams 1992), Monte-Carlo policy gradient over whole episodes (rl_lab/agents/reinforce.py)."""

    name: str = "reinforce"
    n_steps: int = field(256, ge=1)  # vector steps per update; an episode still running is carried to the next
    lr: Scheduled = field(1e-3, gt=0.0, units=("steps",))  # Adam's step size: a number or a schedule over env steps
    baseline: bool = field(True, choices=(True, False))  # subtract a learned baseline b(s) = V(s), fit by MSE to G
    normalize_returns: bool = field(True, choices=(True, False))  # standardise G (or G - b) per run per update
    gae_lambda: float = field(1.0, ge=1.0, le=1.0)  # fixed: Monte-Carlo returns (no bootstrap, no GAE)
    normalize_advantage: bool = field(False, choices=(False,))  # not used: see normalize_returns


def compile_problems(compile: bool, device: str) -> list[tuple[str, str]]:
    """What is wrong with ``agent.compile=true`` here (an agent config's check), or nothing."""
    if compile and device != "cpu":
        return [("compile", "compiles the update for agent.device=cpu only so far (Inductor's C++ backend); "
                            "set agent.compile=false on a GPU")]
    if compile and (missing := compiler_missing()):
        return [("compile", missing)]
    return []


def compiler_missing() -> str | None:
    """Why ``agent.compile`` cannot work here, or None: the C++ compiler that torch.compile's CPU
    backend calls (``torch._inductor.config.cpp.cxx``: ``$CXX``, else g++) is not on PATH. Checked when
    the config is validated, not at the first update minutes later."""
    cxx = os.environ.get("CXX") or "g++"
    if shutil.which(cxx):
        return None
    return (f"needs a C++ compiler for torch.compile's CPU backend, and {cxx!r} is not on PATH: install one "
            "(Debian: apt-get install -y g++) or set agent.compile=false")


def _sac_network() -> dict[str, Any]:
    return {"_target_": "rl_lab.agents.networks.MLP", "hidden": [256, 256], "activation": "relu"}


@dataclass
class OffPolicyConfig(AgentConfig):
    """What every agent on the off-policy base shares (rl_lab/kit/off_policy.py); defaults are SB3's SAC's."""

    # the policy's (or the Q-function's) network, a Hydra `_target_` module built with n_inputs = obs and
    # n_outputs filled in; SB3's 2 x 256 ReLU
    network: dict[str, Any] = dataclasses.field(default_factory=_sac_network)
    buffer_size: int = field(1_000_000, ge=1)  # replay capacity per run, in transitions
    learning_starts: int = field(100, ge=0)  # transitions per run of uniform random actions before learning
    batch_size: int = field(256, ge=1)  # minibatch per run per gradient step
    train_freq: int = field(1, ge=1)  # vector steps between rounds of updates
    gradient_steps: int = field(1, ge=1)  # updates per round
    gamma: float = field(0.99, ge=0.0, le=1.0)  # discount factor
    n_step: int = field(1, ge=1)  # n-step returns in the targets, cut at episode ends (1: one-step, SB3's default)
    # Adam's step size, every network: a number, or a schedule over each optimizer's updates or the env steps
    lr: Scheduled = field(3e-4, gt=0.0, units=("updates", "steps"))
    device: str = field("cpu", choices=("cpu", "cuda"))  # torch device of the networks

    def check(self) -> list[tuple[str, str]]:
        for key in ("network", "critic_network"):
            spec = getattr(self, key, None)
            if spec is not None and not isinstance(spec.get("_target_"), str):
                return [(key, f"needs a _target_ (e.g. agent.{key}._target_=rl_lab.agents.networks.MLP)")]
        return []


@dataclass
class DQNConfig(OffPolicyConfig):
    """DQN (the CartPole article, "Introduction to Reinforcement Learning for Robot Developers"; options from
    the overview, "Reinforcement Learning: An Evolution from Games to Real-World Impact", sec. 16)."""

    name: str = "dqn"
    # the Q-network, a Hydra `_target_` mapping: any importable torch.nn.Module class (or function returning one),
    # built per run with n_inputs (observation size) and n_outputs (actions) filled in; the article: 2 x 128 ReLU
    network: dict[str, Any] = dataclasses.field(default_factory=lambda: {
        "_target_": "rl_lab.agents.networks.MLP", "hidden": [128, 128], "activation": "relu"})
    hidden: Optional[list[int]] = field(None, ge=1)  # shorthand for agent.network.hidden; null: agent.network's own
    dueling: bool = False  # dueling head Q = V + A - mean_a A (Wang et al. 2016) on agent.network's MLP trunk
    # auto: a plain ReLU MLP runs a hand-written batched forward/backward, any other network torch.func (vmap +
    # autograd); autograd: torch.func always
    backprop: str = field("auto", choices=("auto", "autograd"))
    max_grad_norm: Optional[float] = field(None, gt=0.0)  # clip each run's gradient norm to this (null: no clipping)
    double: bool = False  # Double DQN target: online argmax_a' evaluated by the target net (van Hasselt et al.)
    loss: str = field("mse", choices=("mse", "huber"))  # TD loss per sample; the article: MSE
    huber_delta: float = field(1.0, gt=0.0)  # loss=huber: quadratic within |delta|, linear beyond
    gamma: float = field(0.98, ge=0.0, le=1.0)  # discount factor (the article: 0.98)
    # Adam step size (the article: 5e-4): a number, or a schedule over the run's gradient updates or env steps
    lr: Scheduled = field(5e-4, gt=0.0, units=("updates", "steps"))
    adam_eps: float = field(1e-8, gt=0.0)  # Adam's epsilon (torch's default)
    buffer_size: int = field(10_000, ge=1)  # replay capacity per run (the article: 10,000)
    batch_size: int = field(32, ge=1)  # minibatch per gradient step
    # transitions per run before the first update (epsilon explores meanwhile); null: agent.batch_size (the article)
    learning_starts: Optional[int] = field(None, ge=0)
    # prioritized replay (Schaul et al. 2016, proportional; rl_lab/kit/prioritized.py): P(i) ~ (|delta_i| + eps)^alpha,
    # each sample's loss weighted by (N P(i))^-beta / the minibatch's largest
    prioritized: bool = False  # prioritized replay on; false: uniform sampling (the article's)
    per_alpha: float = field(0.6, ge=0.0)  # prioritized: priority exponent alpha (0: uniform); Schaul et al.: 0.6
    # prioritized: the importance-weight exponent beta, a schedule (Schaul et al.: 0.4 -> 1) over the run's env steps
    per_beta: Scheduled = field(factory=lambda: {"name": "linear", "start": 0.4, "end": 1.0, "horizon": 100_000,
                                           "unit": "steps"}, ge=0.0, le=1.0, units=("steps",))
    per_eps: float = field(1e-6, gt=0.0)  # prioritized: added to |delta| so that no priority is 0
    # when the target net follows the online net: every `target_every` finished episodes or env steps of that run
    target_update: str = field("episodes", choices=("episodes", "steps"))
    target_every: int = field(20, ge=1)  # the article: every 20 episodes
    tau: float = field(1.0, gt=0.0, le=1.0)  # 1: copy; < 1: soft (Polyak) update target <- tau online + (1-tau) target
    device: str = field("cpu", choices=("cpu", "cuda"))  # torch device of networks and replay (the env stays numpy)
    # processes sharing the gradient step, each with its share of the runs (rl_lab/batched/workers.py);
    # null: the job's threads (a lone CLI job: all cores) with >= 4 runs each, on CPU; 1: this process only
    workers: Optional[int] = field(None, ge=1)
    # torch.compile (needs g++): on CartPole the whole env step as one graph (rl_lab/batched/fused.py), elsewhere the
    # update's arithmetic (rl_lab/batched/compiled.py); equal to the eager path within float tolerance, not bit for bit
    compile: bool = False

    def network_spec(self) -> dict[str, Any]:
        """``network`` with the ``hidden`` shorthand applied (what the agent instantiates)."""
        spec = dict(self.network)
        if self.hidden is not None:
            spec["hidden"] = list(self.hidden)
        return spec

    def check(self) -> list[tuple[str, str]]:
        if super().check():
            return super().check()
        target = self.network["_target_"]
        if self.hidden is not None and "hidden" not in self.network:
            return [("hidden", f"is a shorthand for agent.network.hidden, but agent.network ({target}) has no "
                               "hidden; set that network's own arguments under agent.network")]
        if problems := compile_problems(self.compile, self.device):
            return problems
        if self.batch_size > self.buffer_size:
            return [("batch_size", f"{self.batch_size} is larger than agent.buffer_size={self.buffer_size}: minibatches "
                                   "are drawn from a run's replay buffer, which would never hold one, so the agent would "
                                   "never learn; use agent.batch_size <= agent.buffer_size")]
        return []


@dataclass
class OffPolicyActorCriticConfig(OffPolicyConfig):
    """An actor and n critics with Polyak targets: what SAC and TD3 share."""

    # each critic, built with n_inputs = obs + action and n_outputs = 1 (null: the actor's network spec)
    critic_network: Optional[dict[str, Any]] = None
    tau: float = field(0.005, gt=0.0, le=1.0)  # Polyak step of the targets after each update
    n_critics: int = field(2, ge=1)  # Q-networks; the target is the smallest of their estimates


@dataclass
class SACConfig(OffPolicyActorCriticConfig):
    """SAC (Haarnoja et al. 2018) with automatic entropy tuning; defaults are Stable-Baselines3's SAC."""

    name: str = "sac"
    # the entropy temperature alpha: "auto" learns log alpha towards target_entropy (SB3's "auto"),
    # starting at ent_coef_init; a number fixes alpha
    ent_coef: Any = "auto"
    ent_coef_init: float = field(1.0, gt=0.0)  # alpha at the start with ent_coef=auto (SB3's "auto_1.0")
    target_entropy: Optional[float] = None  # the entropy alpha is tuned towards; null: -dim(A), as the paper
    target_update_interval: int = field(1, ge=1)  # gradient steps between Polyak updates of the target critics
    # gSDE (Raffin et al. 2021, SB3's use_sde): explore by noise latent @ M, a state-dependent Gaussian
    use_sde: bool = field(False, choices=(True, False))
    # vector steps between redraws of the exploration matrices; -1 (or 0): only at each round of train_freq steps
    sde_sample_freq: int = field(-1, ge=-1)
    log_std_init: float = -3.0  # gSDE: the initial log std of M's entries (SB3's SAC actor default)
    clip_mean: float = field(2.0, ge=0.0)  # gSDE: the mean clipped to [-clip_mean, clip_mean] before tanh (0: none)

    def check(self) -> list[tuple[str, str]]:
        ent = self.ent_coef
        if ent != "auto" and not (isinstance(ent, (int, float)) and not isinstance(ent, bool) and ent > 0):
            return [("ent_coef", f"must be 'auto' or a number > 0, got {ent!r}")]
        return super().check()


@dataclass
class TD3Config(OffPolicyActorCriticConfig):
    """TD3 (Fujimoto et al. 2018); defaults are Stable-Baselines3's TD3. DDPG (Lillicrap et al. 2016) is
    policy_delay=1, target_policy_noise=0, n_critics=1, as SB3's DDPG."""

    name: str = "td3"
    # the actor (a tanh squashes its outputs) and the critics: SB3's TD3 default, 400 then 300 ReLU
    network: dict[str, Any] = dataclasses.field(default_factory=lambda: {
        "_target_": "rl_lab.agents.networks.MLP", "hidden": [400, 300], "activation": "relu"})
    lr: Scheduled = field(1e-3, gt=0.0, units=("updates", "steps"))  # Adam's step size, actor and critics (a schedule too)
    policy_delay: int = field(2, ge=1)  # critic updates per actor and target update
    target_policy_noise: float = field(0.2, ge=0.0)  # std of the smoothing noise on the target's actions, in [-1, 1] units
    target_noise_clip: float = field(0.5, ge=0.0)  # that noise clipped to +-this
    action_noise: float = field(0.0, ge=0.0)  # std of the Gaussian exploration noise, in [-1, 1] units (SB3: none)


# ---------------------------------------------------------------- schedules
@dataclass
class ScheduleConfig:
    """One shape for every scheduled setting (epsilon, step sizes, clip ranges, PER's beta;
    rl_lab/schedules.py). ``linear`` is the DPOAC paper's decay ("Machine Learning Methods
    for Control of a Double Pendulum on A Cart", sec. 5.2.1): r = max((N-n)/N, 0),
    v = (s-e) r + e. A scheduled agent setting may also be a plain number: that value held."""

    name: str = "linear"  # the kind: linear (the paper's decay), constant (start held), or a plugin's
    start: float = 1.0  # s: the value at n = 0 (constant: the value)
    end: float = 0.0  # e: the value from n = N on (linear)
    horizon: int = 40_000  # N: decay length, in `unit`s of that run
    unit: str = "steps"  # what n counts: steps (the run's env steps), episodes, updates (its gradient steps)


@dataclass
class LinearScheduleConfig(ScheduleConfig):
    """``schedule=linear``: epsilon from 1 to 0 over 40,000 env steps of each run (ScheduleConfig's shape)."""

    name: str = "linear"


@dataclass
class ConstantScheduleConfig(ScheduleConfig):
    """``schedule=constant``: a fixed epsilon, ``start`` (the CartPole article's DQN used 0.1)."""

    name: str = "constant"
    start: float = 0.1  # the CartPole article's DQN used 0.1


EPSILON_UNITS = ("steps", "episodes")


# ------------------------------------------------------------------- runner
@dataclass
class RunnerConfig:
    runs: int = field(20, ge=1)  # R independent runs, trained together as one batch
    # E sub-envs per run (R x E in one vector env); a run's E transitions of a step reach its agent in env order
    envs_per_run: int = field(1, ge=1)
    # the budget per run, exactly one of the two: E episodes (a run stops at exactly E) or N env
    # steps (transitions; the episode running at the N-th is cut off and not logged)
    episodes: Optional[int] = field(1000, ge=1)
    steps: Optional[int] = field(None, ge=1)
    seed: int = field(0, ge=0)  # run k uses seed + k
    final_episodes: int = field(100, ge=1)  # last episodes averaged for the final return
    # return that counts as solved, for `episodes_to_threshold` (first episode whose
    # final_episodes-moving average of the mean curve reaches it); null: the env's
    threshold: Optional[float] = None
    ci: float = field(0.95, gt=0.0, lt=1.0)  # confidence level of bootstrap intervals
    bootstrap_resamples: int = field(2000, ge=100)  # scipy.stats.bootstrap n_resamples
    window: int = field(1, ge=1)  # moving-average window of the plot, in episodes (display only)
    # x axis of learning_curve.png: auto follows the budget (episodes or steps)
    plot_x: str = field("auto", choices=("auto", "episodes", "steps"))
    # env-step grid of the curve by steps (`return_mean_by_step` ...): this many evenly spaced points
    curve_points: int = field(200, ge=2)
    # flush per-episode metrics to MLflow every N episodes of all runs; 250 fills MLflow's
    # 1000-metric log_batch with 4 metrics per episode (each call is a sqlite transaction: fewer, fuller calls are cheaper)
    log_every: int = field(250, ge=1)
    checkpoint_every: int = field(0, ge=0)  # checkpoint every N episodes of the slowest run; 0: by time only
    # also checkpoint at the first episode end after this many seconds (a crash costs minutes, not
    # the experiment; short experiments never pay for a checkpoint); 0: off. Signals always checkpoint.
    checkpoint_interval_s: float = field(300.0, ge=0.0)
    # auto: continue the newest unfinished experiment with the same config (same command);
    # never: always start a new one; or a checkpoint path / an MLflow parent run id
    resume: str = "auto"
    # a run whose numbers stop being finite: stop_run masks it (its child run ends FAILED with its
    # history, the others go on); stop_experiment fails the whole experiment
    on_divergence: str = field("stop_run", choices=("stop_run", "stop_experiment"))
    progress: str = field("auto", choices=("auto", "bar", "log", "none"))  # auto: bar on a TTY
    # BLAS/torch threads for this job; null: all cores, divided by n_jobs under a parallel launcher, and at most
    # the agent's max_threads (the policy agents: 1)
    threads: Optional[int] = field(None, ge=1)
    # processes that each train their own share of the runs from start to end, one core each (rl_lab/shards.py),
    # at least 2 runs each; the same numbers as 1 (all runs in this process, DQN's update shared by agent.workers);
    # null: one per core of the job (1 with a GPU agent, runner.callbacks or runner.stop_learning_at)
    shards: Optional[int] = field(1, ge=1)
    # evaluation during training: every N episodes of each run, eval_every_episodes
    # greedy (see eval_epsilon) episodes on fresh seeds, logged per run (0: off)
    eval_every: int = field(0, ge=0)
    eval_every_episodes: int = field(10, ge=1)
    keep_best: bool = True  # with eval_every: the saved agent is each run's best by periodic evaluation
    # with eval_every: a run whose periodic check averages at least this stops learning, set back
    # to the checked weights (early stopping); it plays on, epsilon-greedy, for the curve; null: never
    stop_learning_at: Optional[float] = None
    # with eval_every: epsilon of the periodic checks (0: greedy); the training epsilon scores each
    # snapshot as its curve will play it, so stop_learning_at and keep_best pick noise-robust agents
    eval_epsilon: float = field(0.0, ge=0.0, le=1.0)
    eval_episodes: int = field(100, ge=0)  # greedy (epsilon = 0) episodes per run after training, fresh seeds; 0: none
    save_agents: bool = True  # save each run's learned state (agents/run-<k>.npz) and log it
    value_slice: bool = True  # plot V(s) = max_a Q(s, a) along one state component (agents with Q values)
    value_slice_index: Optional[int] = field(None, ge=0)  # that component; null: the env's angle
    # extra callbacks (rl_lab.callbacks.Callback), each a Hydra `_target_` entry with its arguments:
    # [{_target_: my_pkg.LogLength, every: 50}]; called after the built-in ones, before checkpointing
    callbacks: list[Any] = field(factory=list)

    def check(self) -> list[tuple[str, str]]:
        if (self.episodes is None) == (self.steps is None):
            return [("steps", f"{self.steps} and runner.episodes={self.episodes}: give exactly one budget per run, "
                     "runner.steps=N or runner.episodes=E (the one given on the command line replaces a preset's)")]
        if self.stop_learning_at is not None and self.eval_every == 0:
            return [("stop_learning_at", f"{self.stop_learning_at} needs periodic checks: set runner.eval_every > 0")]
        if self.eval_epsilon > 0 and self.eval_every == 0:
            return [("eval_epsilon", f"{self.eval_epsilon} is the epsilon of the periodic checks: set runner.eval_every > 0")]
        if self.shards is not None and self.shards > 1 and self.shards > self.runs // 2:
            # a batch of one run can take other torch kernels, which round the last bit differently
            return [("shards", f"{self.shards} must be at most runner.runs // 2 = {self.runs // 2}: each shard trains "
                     "at least 2 runs, so that the numbers are those of runner.shards=1")]
        if self.shards is not None and self.shards > 1 and self.callbacks:
            return [("shards", f"{self.shards} does not take runner.callbacks yet (a callback expects the runner that "
                     "steps, and with shards the runs step in other processes); use runner.shards=1")]
        for i, entry in enumerate(self.callbacks):
            if not (isinstance(entry, dict) and isinstance(entry.get("_target_"), str)):
                return [(f"callbacks[{i}]", f"{entry!r} must be a mapping with a `_target_` (e.g. "
                         "{_target_: my_pkg.MyCallback, every: 50})")]
        return []


@dataclass
class TrackingConfig:
    enabled: bool = True  # false: train and write outputs/, no MLflow
    uri: str = "sqlite:///outputs/mlflow.db"  # MLflow tracking URI (sqlite file or http server)
    experiment: str = "rl-lab"  # MLflow experiment name
    # where a new experiment keeps its artifacts (relative to the cwd); null: outputs/mlartifacts for a
    # local store, the server's own artifact store (proxied, so every machine sees them) for http(s)
    artifact_location: Optional[str] = None
    run_name: Optional[str] = None  # parent run name; null: "<env>-<agent>-<schedule>"
    # metric points held in memory while the server is away; a full queue makes training wait
    queue_points: int = field(1_000_000, ge=1000)
    # per-episode points also go out at least this often (seconds), besides every runner.log_every
    # episodes: the UI stays current and little is left to send at the end; 0: by episodes only
    flush_interval_s: float = field(2.0, ge=0.0)
    # at the end, how long to wait for an unreachable server before leaving the unsent writes in
    # <output dir>/tracking_pending.json for `rl-lab-sync`
    drain_timeout_s: float = field(120.0, ge=0)


# --------------------------------------------------------------------- root
@dataclass
class RLLabConfig:
    env: EnvConfig = MISSING  # which environment (conf/env/)
    agent: AgentConfig = MISSING  # which agent (conf/agent/)
    schedule: ScheduleConfig = MISSING  # epsilon schedule (conf/schedule/)
    runner: RunnerConfig = dataclasses.field(default_factory=RunnerConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    objective: str = "final_return_mean"  # the summary metric `rl-lab` returns to a sweeper (hydra/sweeper=optuna)

    def check(self) -> list[tuple[str, str]]:
        if isinstance(self.schedule, ScheduleConfig):  # epsilon: a probability, over steps or episodes
            check_schedule(self.schedule, "schedule", {"ge": 0.0, "le": 1.0, "units": EPSILON_UNITS})
        # a name no summary can hold is refused before training; one this experiment happens not
        # to log (eval_return_mean without evaluation) only once its summary is known
        if not describes(SUMMARY_METRICS, self.objective):
            return [("objective", f"{self.objective!r} is no summary metric; an objective is one of: "
                                  f"{', '.join(SUMMARY_METRICS)} (a * stands for mean, ci_low, ci_high, ...; "
                                  "docs/reference/logged.md)")]
        return []


@dataclass
class EvaluateConfig:
    """`rl-lab-evaluate`: greedy episodes of saved agents or of a non-learning agent."""

    # a training run's output dir (holding config.yaml and agents/) or its MLflow parent run id;
    # null: evaluate the composed env/agent as they are (non-learning agents)
    source: Optional[str] = None
    episodes: int = field(500, ge=1)  # greedy episodes per run
    max_steps: Optional[int] = field(None, ge=1)  # step cap per episode; null: the env's time limit
    # env seeds: null reuses the training run's evaluation seeds (so it reproduces the in-training
    # greedy evaluation exactly); a number n uses fresh seeds n + k for run k
    seed: Optional[int] = field(None, ge=0)
    video: bool = False  # record one greedy episode of `video_run`
    video_run: int = field(0, ge=0)  # which run to record
    video_format: str = field("gif", choices=("gif", "mp4"))  # mp4 needs imageio-ffmpeg
    log_to_mlflow: bool = True  # with an MLflow source: log results and video to that parent run


@dataclass
class EvaluateAppConfig(RLLabConfig):
    evaluate: EvaluateConfig = dataclasses.field(default_factory=EvaluateConfig)


SCHEMAS: dict[str, dict[str, type]] = {
    "env": {"cartpole": CartPoleConfig, "dpoac": DPOACConfig, "gym": GymEnvConfig},
    "agent": {
        "tabular_q": TabularQConfig,
        "linear_q": LinearQConfig,
        "random": RandomAgentConfig,
        "heuristic": HeuristicConfig,
        "lqr": LQRConfig,
        "dqn": DQNConfig,
        "ppo": PPOConfig,
        "a2c": A2CConfig,
        "reinforce": ReinforceConfig,
        "sac": SACConfig,
        "td3": TD3Config,
    },
    "schedule": {"linear": LinearScheduleConfig, "constant": ConstantScheduleConfig},
    "runner": {"default": RunnerConfig},
    "tracking": {"mlflow": TrackingConfig},
}


def share_config_store_in_copies(store_class: type) -> None:
    """Deep copies of Hydra's ConfigStore singleton are the singleton itself.

    Hydra 1.3's ``CachingConfigRepository`` deep-copies its repository, and the repository's
    structured-config source holds the ConfigStore, so every copy copies every stored schema:
    ``rl-lab --help`` made 111 such copies (hydra-ecosystem/hydra#1543; upstream's #2928 makes
    the source fetch the singleton instead of holding it). The copy exists so that
    ``initialize_sources`` cannot change the original's source list; no caller changes the
    store through a copy (``ConfigStore.load`` hands out deep copies of its nodes), so sharing
    it changes no composed config (tests/test_config.py: ``--cfg job`` with and without it, and
    every stored node before and after composing).
    """
    store_class.__deepcopy__ = lambda self, memo: self  # type: ignore[attr-defined]


def register_configs() -> None:
    """Store the root schema and every group schema in Hydra's ConfigStore."""
    from hydra.core.config_store import ConfigStore

    share_config_store_in_copies(ConfigStore)
    cs = ConfigStore.instance()
    cs.store(name="rl_lab_schema", node=RLLabConfig)
    cs.store(name="rl_lab_evaluate_schema", node=EvaluateAppConfig)
    for group, options in SCHEMAS.items():
        for name, node in options.items():
            cs.store(group=f"schema/{group}", name=name, node=node, package=group)


def _reject_unknown_keys(node: Any, obj: Any, path: str = "") -> None:
    # Hydra's `+key=value` appends even to structured nodes, and to_object then
    # drops the key silently; a typo must not be ignored.
    if not (dataclasses.is_dataclass(obj) and isinstance(node, DictConfig)):
        return
    fields = {f.name for f in dataclasses.fields(obj)}
    for key in node.keys():
        if key not in fields:
            raise ConfigError(
                f"{path}{key} is not a setting of {path.rstrip('.') or 'the config'} "
                f"({type(obj).__name__}); known: {', '.join(sorted(fields))}"
            )
        _reject_unknown_keys(node[key], getattr(obj, key), f"{path}{key}.")


# settings that became part of a scheduled one: an override naming one gets a one-line error
# naming the setting that holds it now (rl_lab.cli, before Hydra composes)
RENAMED = {
    "lr_schedule": "agent.lr={name:linear,start:5e-4,end:0.0,horizon:100000,unit:updates}",
    "lr_end": "agent.lr.end (with agent.lr a schedule: agent.lr={name:linear,start:...,end:...,horizon:...})",
    "lr_horizon": "agent.lr.horizon (with agent.lr a schedule: agent.lr={name:linear,start:...,end:...,horizon:...})",
    "lr_end_fraction": "agent.lr.end, the end value itself (agent.lr={name:linear,start:3e-4,end:0.0,horizon:...})",
    "decay_steps": "agent.lr.horizon and agent.clip_range.horizon (each schedule has its own horizon)",
    "clip_end_fraction": "agent.clip_range.end, the end value itself (agent.clip_range={name:linear,start:0.2,end:0.0,horizon:...})",
    "per_beta_steps": "agent.per_beta.horizon",
    "value": "schedule.start (a constant schedule holds its start)",
}


def renamed_keys(overrides: list[str]) -> list[str]:
    """One line per override that names a setting now held by a schedule (:data:`RENAMED`)."""
    lines = []
    for o in overrides:
        key = o.split("=", 1)[0].lstrip("+~")
        group, _, leaf = key.rpartition(".")
        if group in ("agent", "schedule") and leaf in RENAMED and (leaf == "value") == (group == "schedule"):
            lines.append(f"{key} is gone: use {RENAMED[leaf]}")
    return lines


BUDGET_KEYS = ("runner.episodes", "runner.steps")


def apply_typed_budget(cfg: DictConfig, overrides: list[str]) -> None:
    """The budget typed on the command line wins: ``runner.steps=N`` alone sets the composed
    ``runner.episodes`` (a default's or a preset's) to null, and ``runner.episodes=E`` alone the
    composed ``runner.steps``. Both typed (neither null) stay for :meth:`RunnerConfig.check`
    to refuse. ``overrides``: the job's override strings (``hydra.overrides.task``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    typed = {o.key_or_group for o in OverridesParser.create().parse_overrides(overrides)
             if o.key_or_group in BUDGET_KEYS and not o.is_delete() and o.value() is not None}
    if len(typed) == 1 and "runner" in cfg:
        other = next(k for k in BUDGET_KEYS if k not in typed).split(".")[1]
        cfg.runner[other] = None


def to_object(cfg: DictConfig) -> Any:
    """Composed DictConfig -> validated dataclass tree."""
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, (RLLabConfig, EvaluateAppConfig)):
        raise ConfigError(f"the config is not an rl-lab config (got {type(obj).__name__})")
    cfg_plain = OmegaConf.masked_copy(cfg, [k for k in cfg.keys() if k != "hydra"]) if "hydra" in cfg else cfg
    _reject_unknown_keys(cfg_plain, obj)
    validate(obj)
    return obj
