r"""DPOAC: the double inverted pendulum on a cart, as a Gymnasium environment.

The model is the one the DPOAC paper (002 seed, "Machine Learning Methods for
Control of a Double Pendulum on A Cart", 2022, sec. 3) takes from
Crowe-Wright (2018, "Control theory: the double pendulum inverted on a cart",
UNM, https://digitalrepository.unm.edu/math_etds/132) and Bogdanov (2004,
"Optimal control of a double inverted pendulum on a cart", OGI tech. report
CSE-04-006).

Geometry and coordinates
------------------------
A cart of mass ``m0`` moves on a horizontal track; rod 1 (mass ``m1``, length
``L1``) is hinged on the cart, rod 2 (``m2``, ``L2``) on the top of rod 1. The
rods are uniform: each mass sits at the rod's centre, ``l_i = L_i / 2``, and
each rod has the moment of inertia ``I_i = m_i L_i**2 / 12`` about its centre.
The generalised coordinates are ``q = (x, theta1, theta2)``: cart position and
the two *absolute* rod angles, measured from the upright vertical, positive
towards +x. The rod centres are at::

    p1 = (x + l1 sin theta1,                 l1 cos theta1)
    p2 = (x + L1 sin theta1 + l2 sin theta2, L1 cos theta1 + l2 cos theta2)

Lagrangian
----------
Kinetic energy (translation of cart and rod centres plus rotation of rods)::

    T = 1/2 m0 x'^2 + 1/2 m1 |p1'|^2 + 1/2 I1 theta1'^2 + 1/2 m2 |p2'|^2 + 1/2 I2 theta2'^2
      = 1/2 d1 x'^2 + 1/2 d4 theta1'^2 + 1/2 d6 theta2'^2
        + d2 cos(theta1) x' theta1' + d3 cos(theta2) x' theta2'
        + d5 cos(theta1 - theta2) theta1' theta2'

potential energy (the cart's height is constant)::

    V = g (m1 l1 + m2 L1) cos theta1 + g m2 l2 cos theta2 = f1 cos theta1 + f2 cos theta2

with the constants (Bogdanov 2004, eq. 2-4; Crowe-Wright 2018, ch. 2)::

    d1 = m0 + m1 + m2          d4 = m1 l1^2 + m2 L1^2 + I1     f1 = (m1 l1 + m2 L1) g
    d2 = m1 l1 + m2 L1         d5 = m2 L1 l2                   f2 = m2 l2 g
    d3 = m2 l2                 d6 = m2 l2^2 + I2

The Lagrangian ``L = T - V`` and the Euler-Lagrange equations
``d/dt dL/dq' - dL/dq = (u, 0, 0)`` (``u`` the horizontal force on the cart,
the only generalised force) give the paper's eq. (2)-(3)::

    D(q) q'' + C(q, q') q' + G(q) = H u

    D = [[d1,          d2 cos th1,       d3 cos th2      ],
         [d2 cos th1,  d4,               d5 cos(th1-th2) ],
         [d3 cos th2,  d5 cos(th1-th2),  d6              ]]

    C = [[0,  -d2 sin(th1) th1',         -d3 sin(th2) th2'       ],
         [0,   0,                         d5 sin(th1-th2) th2'   ],
         [0,  -d5 sin(th1-th2) th1',      0                      ]]

    G = [0, -f1 sin th1, -f2 sin th2]^T        H = [1, 0, 0]^T

``D`` is symmetric positive definite (it is the kinetic-energy metric), so the
first-order form with state ``s = (x, th1, th2, x', th1', th2')`` is::

    s' = [ q' ;  D^-1 (H u - C q' - G) ]

Note the sign: ``H u`` enters with a plus, ``C q'`` and ``G`` with a minus
(the paper's ``q'' = -D^-1 C q' - D^-1 G + D^-1 H u``). A slip in the
paper's printed Lagrangian is not reproduced here: its potential term reads
``g (m1 l1 + m2 L2) cos th1`` where its own ``V2`` gives ``m2 L1``. A useful
consequence of the model that the tests check: the power balance
``d(T + V)/dt = u x'`` (energy is conserved for ``u = 0``; with a constant
force ``T + V - u x`` is conserved), which fixes the sign of ``H u``.

``D^-1`` is applied in closed form (adjugate / determinant of the symmetric
3x3 matrix), elementwise over a batch of states, so the right-hand side is a
few dozen numpy operations on arrays of length ``N`` with no Python loop over
sub-envs.

Integration
-----------
``integrator="rk4"``: classical fixed-step Runge-Kutta 4, ``substeps`` steps of
``dt / substeps`` per env step, the force held constant over the env step
(zero-order hold). ``integrator="dop853"``: :func:`scipy.integrate.solve_ivp`
with the order-8 Dormand-Prince method (the paper's integrator), per env and
per step, ``rtol = 1e-10``, ``atol = 1e-12``: the accuracy reference.

The default ``substeps = 2`` was chosen as the smallest count that keeps a
500-step closed-loop episode within 1e-4 of a DOP853 reference
(``rtol = atol = 1e-12``): with the continuous LQR law ``u = -K s`` (clipped to
``+-force_max``, held per step) from the four corner starts and random starts
in ``U(-0.1, 0.1)``, the largest state deviation over 500 steps is ``1.6e-5``
for ``substeps = 2`` (``2.3e-4`` for 1, ``1.0e-6`` for 4). With the 2-level
(bang-bang) LQR the trajectories of *any* two integrators part within an
episode (largest deviation about 2, mostly in the cart position, for RK4 at 1
to 8 substeps alike), because a 1e-9 difference eventually flips one push;
both stay balanced, but no pointwise bound is possible there. Energy drift
with ``u = 0`` over 10 s of free (chaotic) swinging from near upright or from
a large swing, RK4 at ``substeps = 2``: relative drift below ``2e-2``
(measured 0.9e-2 and 1.2e-2; below ``1e-3`` at 4 substeps).

The LQR reference controller
----------------------------
:func:`linearize` differentiates the model numerically at the upright
equilibrium (central differences of :func:`dynamics`, nothing typed in),
:func:`lqr_gain` solves the continuous-time algebraic Riccati equation with
:func:`scipy.linalg.solve_continuous_are` for Bogdanov's weights
``Q = diag(5, 50, 50, 20, 700, 700)``, ``R = 1``, and :func:`lqr_action` snaps
``u = -K s`` to the nearest available force level. At the default 2 levels of
+-30 N it balances 100% of 1000 random starts for 500 steps (at +-20 N 97.7%,
at +-10 N 71%: 10 N is at the physical edge for the worst starts; more levels
help little, e.g. 11 levels of +-20 N reach 99.5%). Figures from
``benchmarks/bench_dpoac.py``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, is_dataclass
from functools import cached_property
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import logger, spaces
from gymnasium.error import DependencyNotInstalled
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

__all__ = [
    "DPOACParams",
    "DPOACEnv",
    "DPOACVectorEnv",
    "dynamics",
    "energy",
    "rk4_step",
    "dop853_step",
    "linearize",
    "lqr_gain",
    "lqr_action",
    "nearest_level",
    "force_values",
    "make_vector",
    "BOGDANOV_Q",
    "BOGDANOV_R",
]

#: Bogdanov's (2004) LQR weights on (x, th1, th2, x', th1', th2') and on u.
BOGDANOV_Q = np.diag([5.0, 50.0, 50.0, 20.0, 700.0, 700.0])
BOGDANOV_R = np.array([[1.0]])

#: Tolerances of the ``integrator="dop853"`` reference step.
DOP853_RTOL = 1e-10
DOP853_ATOL = 1e-12

INTEGRATORS = ("rk4", "dop853")
REWARDS = ("alive", "shaped")


# --------------------------------------------------------------- validation
def _real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _positive(name: str, value: Any) -> float:
    value = _real(name, value)
    if value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


def _integer(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _choice(name: str, value: Any, allowed: Sequence[Any]) -> Any:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
    return value


# ------------------------------------------------------------------ physics
class _Coeffs(NamedTuple):
    """The constants d1..d6, f1, f2 of the module docstring."""

    d1: float
    d2: float
    d3: float
    d4: float
    d5: float
    d6: float
    f1: float
    f2: float


@dataclass(frozen=True)
class DPOACParams:
    """Physical parameters (SI units); defaults are Bogdanov's (2004).

    ``m_cart``, ``m1``, ``m2`` in kg; ``L1``, ``L2`` full rod lengths in m;
    ``g`` in m/s^2. Rods are uniform (``l_i = L_i/2``, ``I_i = m_i L_i^2/12``).
    """

    m_cart: float = 1.5
    m1: float = 0.5
    m2: float = 0.75
    L1: float = 0.5
    L2: float = 0.75
    g: float = 9.81

    def __post_init__(self) -> None:
        for name in ("m_cart", "m1", "m2", "L1", "L2"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        g = _real("g", self.g)
        if g < 0.0:
            raise ValueError(f"g must be >= 0, got {self.g!r}")
        object.__setattr__(self, "g", g)

    @property
    def l1(self) -> float:
        """Distance from the cart hinge to rod 1's centre of mass."""
        return self.L1 / 2.0

    @property
    def l2(self) -> float:
        """Distance from the rod-1/rod-2 hinge to rod 2's centre of mass."""
        return self.L2 / 2.0

    @property
    def I1(self) -> float:
        """Rod 1's moment of inertia about its centre."""
        return self.m1 * self.L1**2 / 12.0

    @property
    def I2(self) -> float:
        """Rod 2's moment of inertia about its centre."""
        return self.m2 * self.L2**2 / 12.0

    @cached_property
    def coeffs(self) -> _Coeffs:
        """d1..d6, f1, f2 (Bogdanov 2004, eq. 2-4)."""
        m0, m1, m2, L1, g = self.m_cart, self.m1, self.m2, self.L1, self.g
        l1, l2 = self.l1, self.l2
        d2 = m1 * l1 + m2 * L1
        d3 = m2 * l2
        return _Coeffs(
            d1=m0 + m1 + m2,
            d2=d2,
            d3=d3,
            d4=m1 * l1**2 + m2 * L1**2 + self.I1,
            d5=m2 * L1 * l2,
            d6=m2 * l2**2 + self.I2,
            f1=d2 * g,
            f2=d3 * g,
        )


def _rhs(y: np.ndarray, u: np.ndarray | float, c: _Coeffs) -> np.ndarray:
    """s' for a (6, N) batch of states ``y`` and forces ``u`` (N,) or scalar.

    Rows of ``y`` are the state components, so every operation below is one
    numpy call on a contiguous length-N row (no Python loop over sub-envs).
    """
    th1, th2, v, w1, w2 = y[1], y[2], y[3], y[4], y[5]
    s1, c1 = np.sin(th1), np.cos(th1)
    s2, c2 = np.sin(th2), np.cos(th2)
    # cos/sin of th1 - th2 from the angle-difference identities: saves two trig calls
    c12 = c1 * c2 + s1 * s2
    s12 = s1 * c2 - c1 * s2
    # D = [[a, b, cc], [b, d, e], [cc, e, f]] (module docstring)
    b = c.d2 * c1
    cc = c.d3 * c2
    e = c.d5 * c12
    w1sq = w1 * w1
    w2sq = w2 * w2
    # r = H u - C q' - G, written out row by row
    r0 = u + c.d2 * s1 * w1sq + c.d3 * s2 * w2sq
    r1 = c.f1 * s1 - c.d5 * s12 * w2sq
    r2 = c.f2 * s2 + c.d5 * s12 * w1sq
    # adjugate of the symmetric D; q'' = adj(D) r / det(D)
    a00 = c.d4 * c.d6 - e * e
    a01 = cc * e - b * c.d6
    a02 = b * e - cc * c.d4
    a11 = c.d1 * c.d6 - cc * cc
    a12 = b * cc - c.d1 * e
    a22 = c.d1 * c.d4 - b * b
    inv_det = 1.0 / (c.d1 * a00 + b * a01 + cc * a02)
    out = np.empty_like(y)
    out[0] = v
    out[1] = w1
    out[2] = w2
    out[3] = (a00 * r0 + a01 * r1 + a02 * r2) * inv_det
    out[4] = (a01 * r0 + a11 * r1 + a12 * r2) * inv_det
    out[5] = (a02 * r0 + a12 * r1 + a22 * r2) * inv_det
    return out


def dynamics(state: np.ndarray, u: np.ndarray | float, params: DPOACParams | None = None) -> np.ndarray:
    """The time derivative ``s'`` of state(s) ``s`` under force(s) ``u``.

    ``state`` is (6,) or (N, 6) as ``(x, th1, th2, x', th1', th2')``; ``u`` a
    scalar or (N,). Returns an array of ``state``'s shape.
    """
    params = DPOACParams() if params is None else params
    s = np.asarray(state, dtype=np.float64)
    y = np.ascontiguousarray(np.atleast_2d(s).T)
    u_arr = np.broadcast_to(np.asarray(u, dtype=np.float64), (y.shape[1],))
    return _rhs(y, u_arr, params.coeffs).T.reshape(s.shape)


def energy(state: np.ndarray, params: DPOACParams | None = None) -> np.ndarray | float:
    """Total mechanical energy ``T + V`` (J) of state(s) (6,) or (N, 6)."""
    c = (DPOACParams() if params is None else params).coeffs
    s = np.asarray(state, dtype=np.float64)
    _, th1, th2, v, w1, w2 = np.moveaxis(s, -1, 0)
    kinetic = (
        0.5 * c.d1 * v * v
        + 0.5 * c.d4 * w1 * w1
        + 0.5 * c.d6 * w2 * w2
        + c.d2 * np.cos(th1) * v * w1
        + c.d3 * np.cos(th2) * v * w2
        + c.d5 * np.cos(th1 - th2) * w1 * w2
    )
    potential = c.f1 * np.cos(th1) + c.f2 * np.cos(th2)
    return kinetic + potential


def _rk4_T(y: np.ndarray, u: np.ndarray, dt: float, substeps: int, c: _Coeffs) -> np.ndarray:
    """``substeps`` classical RK4 steps on a (6, N) batch (force held constant)."""
    h = dt / substeps
    half = 0.5 * h
    sixth = h / 6.0
    for _ in range(substeps):
        k1 = _rhs(y, u, c)
        k2 = _rhs(y + half * k1, u, c)
        k3 = _rhs(y + half * k2, u, c)
        k4 = _rhs(y + h * k3, u, c)
        y = y + sixth * (k1 + 2.0 * (k2 + k3) + k4)
    return y


def rk4_step(
    states: np.ndarray, u: np.ndarray | float, dt: float, substeps: int, params: DPOACParams | None = None
) -> np.ndarray:
    """Advance (N, 6) states by ``dt`` with ``substeps`` RK4 steps; returns (N, 6)."""
    params = DPOACParams() if params is None else params
    s = np.asarray(states, dtype=np.float64)
    y = np.ascontiguousarray(np.atleast_2d(s).T)
    u_arr = np.ascontiguousarray(np.broadcast_to(np.asarray(u, dtype=np.float64), (y.shape[1],)))
    return np.ascontiguousarray(_rk4_T(y, u_arr, dt, substeps, params.coeffs).T).reshape(s.shape)


def dop853_step(
    state: np.ndarray,
    u: float,
    dt: float,
    params: DPOACParams | None = None,
    rtol: float = DOP853_RTOL,
    atol: float = DOP853_ATOL,
) -> np.ndarray:
    """Advance one (6,) state by ``dt`` with scipy's DOP853 (the reference)."""
    from scipy.integrate import solve_ivp

    c = (DPOACParams() if params is None else params).coeffs
    u_arr = np.array([float(u)])

    def f(_t: float, z: np.ndarray) -> np.ndarray:
        return _rhs(z.reshape(6, 1), u_arr, c)[:, 0]

    sol = solve_ivp(f, (0.0, dt), np.asarray(state, dtype=np.float64), method="DOP853", rtol=rtol, atol=atol)
    if not sol.success:  # pragma: no cover - solve_ivp fails only on non-finite states
        raise RuntimeError(f"DOP853 step failed: {sol.message}")
    return sol.y[:, -1].copy()


# --------------------------------------------------------------------- LQR
def linearize(params: DPOACParams | None = None, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of ``s' ~ A s + B u`` at upright rest, from the model itself.

    Central differences of :func:`dynamics` around ``s = 0, u = 0`` (error
    O(eps^2), about 1e-10 here), so the LQR follows any parameter change.
    """
    params = DPOACParams() if params is None else params
    basis = np.eye(6) * eps
    # columns j: (f(+eps e_j) - f(-eps e_j)) / 2 eps, all six at once as a batch
    A = ((dynamics(basis, 0.0, params) - dynamics(-basis, 0.0, params)) / (2.0 * eps)).T
    zero = np.zeros((1, 6))
    B = (dynamics(zero, eps, params) - dynamics(zero, -eps, params)) / (2.0 * eps)
    return A, B.reshape(6, 1)


def lqr_gain(
    params: DPOACParams | None = None,
    Q: np.ndarray | None = None,
    R: np.ndarray | float | None = None,
) -> np.ndarray:
    """Continuous-time LQR gain ``K`` (1, 6) for ``u = -K s`` at upright.

    Solves ``A'P + PA - P B R^-1 B' P + Q = 0`` with
    :func:`scipy.linalg.solve_continuous_are`; ``K = R^-1 B' P``. Defaults are
    Bogdanov's weights ``Q = diag(5, 50, 50, 20, 700, 700)``, ``R = 1``.
    """
    from scipy.linalg import solve_continuous_are

    A, B = linearize(params)
    Q = BOGDANOV_Q if Q is None else np.asarray(Q, dtype=np.float64)
    R = BOGDANOV_R if R is None else np.atleast_2d(np.asarray(R, dtype=np.float64))
    P = solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


def force_values(force_max: float, force_levels: int) -> np.ndarray:
    """The ``force_levels`` evenly spaced forces in ``[-force_max, force_max]``."""
    return np.linspace(-force_max, force_max, force_levels)


def nearest_level(u: np.ndarray | float, forces: np.ndarray) -> np.ndarray:
    """Index of the force level nearest to each ``u`` (ties: the lower level)."""
    u = np.asarray(u, dtype=np.float64)
    return np.abs(u[..., None] - np.asarray(forces, dtype=np.float64)).argmin(axis=-1)


def lqr_action(states: np.ndarray, K: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """Discrete actions for ``u = -K s`` snapped to ``forces``, vectorised.

    ``states`` (N, 6) gives (N,) action indices; a single (6,) state gives a
    0-d index (``int(...)`` it for ``env.step``).
    """
    s = np.asarray(states, dtype=np.float64)
    u = -(s @ np.asarray(K, dtype=np.float64).reshape(6))
    return nearest_level(u, forces)


# ------------------------------------------------------------ shared core
class _Core:
    """Validated settings and the step arithmetic shared by both env classes.

    Both classes call the same methods on (N, 6) batches (N = 1 for the single
    env), so a single env and sub-env i of a vector env given the same seed and
    actions run through identical floating-point operations.
    """

    def __init__(
        self,
        *,
        m_cart: float,
        m1: float,
        m2: float,
        L1: float,
        L2: float,
        g: float,
        dt: float,
        max_steps: int,
        x_threshold: float,
        theta_threshold: float,
        force_max: float,
        force_levels: int,
        integrator: str,
        substeps: int,
        init_noise: float,
        perturb_all: bool,
        reward: str,
    ):
        self.params = DPOACParams(m_cart=m_cart, m1=m1, m2=m2, L1=L1, L2=L2, g=g)
        self.dt = _positive("dt", dt)
        self.max_steps = _integer("max_steps", max_steps, 1)
        self.x_threshold = _positive("x_threshold", x_threshold)
        self.theta_threshold = _real("theta_threshold", theta_threshold)
        if not 0.0 < self.theta_threshold <= math.pi:
            raise ValueError(f"theta_threshold must be in (0, pi], got {theta_threshold!r}")
        self.force_max = _positive("force_max", force_max)
        self.force_levels = _integer("force_levels", force_levels, 2)
        self.integrator = _choice("integrator", integrator, INTEGRATORS)
        self.substeps = _integer("substeps", substeps, 1)
        self.init_noise = _real("init_noise", init_noise)
        if not isinstance(perturb_all, (bool, np.bool_)):
            raise ValueError(f"perturb_all must be a bool, got {perturb_all!r}")
        self.perturb_all = bool(perturb_all)
        limit = min(self.theta_threshold, self.x_threshold) if self.perturb_all else self.theta_threshold
        if not 0.0 <= self.init_noise < limit:
            raise ValueError(
                f"init_noise must be in [0, {limit:g}) so that starts lie inside the failure bounds, "
                f"got {init_noise!r}"
            )
        self.reward = _choice("reward", reward, REWARDS)
        self.forces = force_values(self.force_max, self.force_levels)

    def observation_space(self) -> spaces.Box:
        # Positions: a state that just failed lies at most one step past a
        # threshold, so twice the thresholds bound every returned observation
        # (as CartPole does); velocities are unbounded.
        high = np.array(
            [
                2.0 * self.x_threshold,
                2.0 * self.theta_threshold,
                2.0 * self.theta_threshold,
                np.inf,
                np.inf,
                np.inf,
            ],
            dtype=np.float32,
        )
        return spaces.Box(-high, high, dtype=np.float32)

    def start_state(self, rng: np.random.Generator) -> np.ndarray:
        """One start state (6,), drawn from ``rng`` only (paper sec. 6)."""
        if self.perturb_all:
            return rng.uniform(-self.init_noise, self.init_noise, size=6)
        s = np.zeros(6)
        s[1:3] = rng.uniform(-self.init_noise, self.init_noise, size=2)
        return s

    def advance(self, states: np.ndarray, actions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """States (N, 6) after one env step under action indices (N,).

        ``active`` (bool (N,)) limits the per-env DOP853 loop to sub-envs whose
        result is used; RK4 integrates the whole batch (cheaper than masking).
        """
        u = self.forces[actions]
        if self.integrator == "rk4":
            y = np.ascontiguousarray(states.T)
            return np.ascontiguousarray(_rk4_T(y, u, self.dt, self.substeps, self.params.coeffs).T)
        out = states.copy()
        for i in (range(states.shape[0]) if active is None else np.flatnonzero(active)):
            out[i] = dop853_step(states[i], u[i], self.dt, self.params)
        return out

    def terminated(self, states: np.ndarray) -> np.ndarray:
        # cart off the track or either rod below horizontal (paper sec. 6);
        # a NaN state (never from these equations) also counts as failure
        ok = (np.abs(states[:, 0]) <= self.x_threshold) & (
            np.abs(states[:, 1:3]) <= self.theta_threshold
        ).all(axis=1)
        return ~ok

    def rewards(self, states: np.ndarray) -> np.ndarray:
        if self.reward == "alive":
            return np.ones(states.shape[0])
        # shaped: 1 at upright and centred, falling quadratically to 0 at the
        # failure bounds: 1 - mean((x/x_thr)^2, (th1/th_thr)^2, (th2/th_thr)^2)
        z = (
            (states[:, 0] / self.x_threshold) ** 2
            + (states[:, 1] / self.theta_threshold) ** 2
            + (states[:, 2] / self.theta_threshold) ** 2
        )
        return np.clip(1.0 - z / 3.0, 0.0, 1.0)


_DEFAULTS: dict[str, Any] = dict(
    m_cart=1.5,
    m1=0.5,
    m2=0.75,
    L1=0.5,
    L2=0.75,
    g=9.81,
    dt=0.02,
    max_steps=500,
    x_threshold=2.4,
    theta_threshold=math.pi / 2,
    force_max=30.0,
    force_levels=2,
    integrator="rk4",
    substeps=2,
    init_noise=0.1,
    perturb_all=False,
    reward="alive",
)


# ---------------------------------------------------------------- rendering
_SCREEN_W, _SCREEN_H = 600, 400


def _draw(pygame: Any, gfxdraw: Any, state: np.ndarray, force: float, core: _Core) -> Any:
    """One frame (a pygame Surface): track, cart, both rods, force arrow."""
    p = core.params
    world_w = 2.0 * core.x_threshold * 1.2  # track plus a margin either side
    track_y = 110.0  # pixel height of the cart's hinge (y grows upwards until the flip)
    scale = min(_SCREEN_W / world_w, (_SCREEN_H - track_y - 20.0) / (p.L1 + p.L2))
    surf = pygame.Surface((_SCREEN_W, _SCREEN_H))
    surf.fill((255, 255, 255))

    x, th1, th2 = float(state[0]), float(state[1]), float(state[2])
    cx = _SCREEN_W / 2.0 + x * scale
    # track and its limits
    gfxdraw.hline(surf, 0, _SCREEN_W, int(track_y - 18), (0, 0, 0))
    for edge in (-core.x_threshold, core.x_threshold):
        ex = int(_SCREEN_W / 2.0 + edge * scale)
        gfxdraw.vline(surf, ex, int(track_y - 28), int(track_y - 8), (200, 0, 0))
    # cart
    cw, ch = 50.0, 30.0
    cart = [(cx - cw / 2, track_y - 15), (cx - cw / 2, track_y + ch - 15), (cx + cw / 2, track_y + ch - 15),
            (cx + cw / 2, track_y - 15)]
    gfxdraw.filled_polygon(surf, cart, (40, 40, 40))
    gfxdraw.aapolygon(surf, cart, (0, 0, 0))

    def rod(x0: float, y0: float, theta: float, length: float, colour: tuple[int, int, int]) -> tuple[float, float]:
        # theta from upright, positive towards +x: tip = base + L (sin, cos)
        x1, y1 = x0 + length * scale * math.sin(theta), y0 + length * scale * math.cos(theta)
        half = 4.0
        nx, ny = half * math.cos(theta), -half * math.sin(theta)
        poly = [(x0 - nx, y0 - ny), (x1 - nx, y1 - ny), (x1 + nx, y1 + ny), (x0 + nx, y0 + ny)]
        gfxdraw.filled_polygon(surf, poly, colour)
        gfxdraw.aapolygon(surf, poly, colour)
        return x1, y1

    jx, jy = rod(cx, track_y, th1, p.L1, (202, 152, 101))
    rod(jx, jy, th2, p.L2, (101, 152, 202))
    for hx, hy in ((cx, track_y), (jx, jy)):
        gfxdraw.filled_circle(surf, int(hx), int(hy), 5, (129, 132, 203))
        gfxdraw.aacircle(surf, int(hx), int(hy), 5, (129, 132, 203))
    # force arrow below the cart, length proportional to u / force_max
    if force != 0.0:
        ay = int(track_y - 35)
        length = 60.0 * force / core.force_max
        tip = cx + length
        gfxdraw.hline(surf, int(min(cx, tip)), int(max(cx, tip)), ay, (0, 150, 0))
        head = 8.0 if length > 0 else -8.0
        gfxdraw.filled_trigon(surf, int(tip), ay, int(tip - head), ay + 5, int(tip - head), ay - 5, (0, 150, 0))
    return pygame.transform.flip(surf, False, True)


def _import_pygame() -> tuple[Any, Any]:
    try:
        import pygame
        from pygame import gfxdraw
    except ImportError as e:
        raise DependencyNotInstalled(
            'pygame is not installed; rendering DPOAC needs it: run `pip install "gymnasium[classic_control]"` '
            "(or `pip install pygame`)"
        ) from e
    return pygame, gfxdraw


def _frame(pygame: Any, surf: Any) -> np.ndarray:
    return np.transpose(np.array(pygame.surfarray.pixels3d(surf)), axes=(1, 0, 2))


# -------------------------------------------------------------- single env
class DPOACEnv(gym.Env[np.ndarray, np.integer]):
    """Double inverted pendulum on a cart (DPOAC), balance task.

    ## Description

    A cart moves on a frictionless track of half-length ``x_threshold``; two
    uniform rods hang in series above it on frictionless hinges, both starting
    near upright. Pushing the cart left or right must keep both rods up. The
    dynamics are the Lagrangian model of Crowe-Wright (2018) and Bogdanov (2004)
    used by the DPOAC paper (2022); see the module docstring for the
    derivation. The upright equilibrium is unstable (open-loop eigenvalues
    about +-10.4 and +-4.1 1/s at the defaults) and the free system is chaotic.

    ## Action Space

    ``Discrete(force_levels)``: action ``k`` applies the horizontal force
    ``-force_max + k * 2 force_max / (force_levels - 1)`` newtons, held for
    ``dt``. With the default 2 levels (the paper's):

    | Num | Action                          |
    |-----|---------------------------------|
    | 0   | push the cart left  (-30 N)     |
    | 1   | push the cart right (+30 N)     |

    ## Observation Space

    ``Box(6,)`` float32, the full state; angles are absolute, from upright,
    positive towards +x, not wrapped.

    | Num | Observation               | Min                 | Max                |
    |-----|---------------------------|---------------------|--------------------|
    | 0   | cart position x (m)       | -2 x_threshold      | 2 x_threshold      |
    | 1   | rod 1 angle theta1 (rad)  | -2 theta_threshold  | 2 theta_threshold  |
    | 2   | rod 2 angle theta2 (rad)  | -2 theta_threshold  | 2 theta_threshold  |
    | 3   | cart velocity (m/s)       | -inf                | inf                |
    | 4   | rod 1 angular vel. (rad/s)| -inf                | inf                |
    | 5   | rod 2 angular vel. (rad/s)| -inf                | inf                |

    A failing state is returned one step past a threshold, within the bounds.

    ## Rewards

    ``reward="alive"`` (default, as CartPole): +1 for every step taken,
    including the step that fails, so the return is the episode length (500 at
    most). ``reward="shaped"``: ``1 - ((x/x_threshold)^2 + (theta1/theta_threshold)^2
    + (theta2/theta_threshold)^2) / 3`` clipped to ``[0, 1]``, evaluated on the new
    state: 1 when upright and centred, 0 at the failure bounds.

    ## Starting State

    ``theta1, theta2 ~ U(-init_noise, init_noise)`` (default 0.1 rad), the other
    four components 0. With ``perturb_all=True`` all six components are drawn
    from ``U(-init_noise, init_noise)``.

    ## Episode End

    Termination: ``|x| > x_threshold`` (2.4 m, the cart leaves the track, as in
    Gymnasium's cartpole.py which the paper started from) or
    ``|theta1| > theta_threshold`` or ``|theta2| > theta_threshold`` (pi/2: a rod
    below horizontal). Truncation: after ``max_steps`` steps (500 = 10 s); the
    env truncates itself, no TimeLimit wrapper is needed.

    ## Arguments

    ``m_cart=1.5, m1=0.5, m2=0.75`` (kg), ``L1=0.5, L2=0.75`` (m, full lengths),
    ``g=9.81``: physical parameters (``env.unwrapped.params``).
    ``dt=0.02`` (s per step), ``max_steps=500``, ``x_threshold=2.4``,
    ``theta_threshold=pi/2`` (in (0, pi]), ``force_max=30.0`` (N),
    ``force_levels=2`` (>= 2), ``integrator="rk4"`` or ``"dop853"``,
    ``substeps=2`` (RK4 steps per env step), ``init_noise=0.1``,
    ``perturb_all=False``, ``reward="alive"`` or ``"shaped"``,
    ``render_mode=None``, ``"rgb_array"`` or ``"human"``. Invalid values raise
    ``ValueError`` naming the argument and its allowed range.

    The defaults of 2 levels of 30 N let the snapped LQR reference balance
    every one of 1000 random starts; with 20 N about 2% of starts fall.
    ``env.unwrapped.state`` (6,) float64 can be read and set (e.g. to start
    from a chosen state after ``reset``); ``env.unwrapped.forces`` holds the
    force of each action.

    >>> import gymnasium as gym
    >>> import rl_lab  # registers rl_lab/DPOAC-v0
    >>> env = gym.make("rl_lab/DPOAC-v0", force_levels=5)
    >>> env.action_space
    Discrete(5)

    ## Version History

    * v0: initial version (rl-lab 0.1).

    ## Example

    >>> from rl_lab.envs.dpoac import DPOACEnv, lqr_action, lqr_gain
    >>> env = DPOACEnv()
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype
    ((6,), dtype('float32'))
    >>> K = lqr_gain(env.unwrapped.params)
    >>> steps = 0
    >>> while True:
    ...     action = int(lqr_action(env.unwrapped.state, K, env.unwrapped.forces))
    ...     obs, reward, terminated, truncated, info = env.step(action)
    ...     steps += 1
    ...     if terminated or truncated:
    ...         break
    >>> steps, terminated, truncated
    (500, False, True)
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        m_cart: float = _DEFAULTS["m_cart"],
        m1: float = _DEFAULTS["m1"],
        m2: float = _DEFAULTS["m2"],
        L1: float = _DEFAULTS["L1"],
        L2: float = _DEFAULTS["L2"],
        g: float = _DEFAULTS["g"],
        dt: float = _DEFAULTS["dt"],
        max_steps: int = _DEFAULTS["max_steps"],
        x_threshold: float = _DEFAULTS["x_threshold"],
        theta_threshold: float = _DEFAULTS["theta_threshold"],
        force_max: float = _DEFAULTS["force_max"],
        force_levels: int = _DEFAULTS["force_levels"],
        integrator: str = _DEFAULTS["integrator"],
        substeps: int = _DEFAULTS["substeps"],
        init_noise: float = _DEFAULTS["init_noise"],
        perturb_all: bool = _DEFAULTS["perturb_all"],
        reward: str = _DEFAULTS["reward"],
        render_mode: str | None = None,
    ):
        self._core = _Core(
            m_cart=m_cart, m1=m1, m2=m2, L1=L1, L2=L2, g=g, dt=dt, max_steps=max_steps,
            x_threshold=x_threshold, theta_threshold=theta_threshold, force_max=force_max,
            force_levels=force_levels, integrator=integrator, substeps=substeps,
            init_noise=init_noise, perturb_all=perturb_all, reward=reward,
        )  # fmt: skip
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self._core.dt))}
        self.action_space = spaces.Discrete(self._core.force_levels)
        self.observation_space = self._core.observation_space()
        self._state: np.ndarray | None = None
        self._steps = 0
        self._steps_beyond_terminated: int | None = None
        self._last_force = 0.0
        self._screen: Any = None
        self._clock: Any = None

    # read-only views of the settings
    params = property(lambda self: self._core.params, doc="Physical parameters (:class:`DPOACParams`).")
    forces = property(lambda self: self._core.forces.copy(), doc="Force (N) of each action index.")
    dt = property(lambda self: self._core.dt, doc="Seconds per step.")
    max_steps = property(lambda self: self._core.max_steps, doc="Steps before truncation.")
    x_threshold = property(lambda self: self._core.x_threshold)
    theta_threshold = property(lambda self: self._core.theta_threshold)
    integrator = property(lambda self: self._core.integrator)
    substeps = property(lambda self: self._core.substeps)

    @property
    def state(self) -> np.ndarray | None:
        """The current state (6,) float64 ``(x, th1, th2, x', th1', th2')``; settable."""
        return self._state

    @state.setter
    def state(self, value: np.ndarray) -> None:
        s = np.array(value, dtype=np.float64)
        if s.shape != (6,):
            raise ValueError(f"state must have shape (6,), got {s.shape}")
        self._state = s

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._state = self._core.start_state(self.np_random)
        self._steps = 0
        self._steps_beyond_terminated = None
        self._last_force = 0.0
        if self.render_mode == "human":
            self.render()
        return self._state.astype(np.float32), {}

    def step(self, action: Any):
        if self._state is None:
            raise RuntimeError("Call reset before using step method.")
        if not self.action_space.contains(action):
            raise ValueError(f"{action!r} ({type(action)}) is not a valid action in {self.action_space}")
        a = np.array([int(action)])
        self._state = self._core.advance(self._state[None, :], a)[0]
        self._last_force = float(self._core.forces[a[0]])
        self._steps += 1
        terminated = bool(self._core.terminated(self._state[None, :])[0])
        truncated = self._steps >= self._core.max_steps
        reward = float(self._core.rewards(self._state[None, :])[0])
        if self._steps_beyond_terminated is not None:
            # stepping a finished episode (CartPole's convention): no reward
            if self._steps_beyond_terminated == 0:
                logger.warn(
                    "You are calling 'step()' even though this environment has already returned "
                    "terminated = True. Call 'reset()' before stepping again."
                )
            self._steps_beyond_terminated += 1
            reward = 0.0
        elif terminated:
            self._steps_beyond_terminated = 0
        if self.render_mode == "human":
            self.render()
        return self._state.astype(np.float32), reward, terminated, truncated, {}

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode, "
                'e.g. gym.make("rl_lab/DPOAC-v0", render_mode="rgb_array")'
            )
            return None
        if self._state is None:
            raise RuntimeError("Call reset before rendering.")
        pygame, gfxdraw = _import_pygame()
        if self._screen is None:
            # display only (pygame.init() would also open the audio mixer)
            if self.render_mode == "human":
                pygame.display.init()
                pygame.display.set_caption("DPOAC")
                self._screen = pygame.display.set_mode((_SCREEN_W, _SCREEN_H))
            else:
                self._screen = pygame.Surface((_SCREEN_W, _SCREEN_H))
        if self._clock is None:
            self._clock = pygame.time.Clock()
        self._screen.blit(_draw(pygame, gfxdraw, self._state, self._last_force, self._core), (0, 0))
        if self.render_mode == "human":
            pygame.event.pump()
            self._clock.tick(self.metadata["render_fps"])
            pygame.display.flip()
            return None
        return _frame(pygame, self._screen)

    def close(self):
        if self._screen is not None:
            import pygame

            if self.render_mode == "human":
                pygame.display.quit()
            pygame.quit()
            self._screen = None
            self._clock = None


# -------------------------------------------------------------- vector env
class DPOACVectorEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` DPOAC sub-envs stepped together in numpy (see :class:`DPOACEnv`).

    Same keyword arguments as :class:`DPOACEnv` plus ``num_envs``. Gymnasium
    1.x next-step autoreset (as ``CartPoleVectorEnv``): the step after a
    sub-env returned ``terminated`` or ``truncated`` resets it, ignores its
    action and returns its start observation with reward 0, terminated and
    truncated False.

    One RNG per sub-env: ``reset(seed=[s_0, ..., s_{N-1}])`` seeds sub-env i
    with ``s_i``, ``reset(seed=s)`` with ``s + i``; every later (auto)reset of
    sub-env i draws only from its own generator. Sub-env i seeded with ``s``
    follows exactly the trajectory of ``DPOACEnv().reset(seed=s)`` under the
    same actions. ``state`` is the (N, 6) float64 state, readable and
    settable. ``render()`` (``render_mode="rgb_array"``) returns one frame per
    sub-env.

    >>> venv = DPOACVectorEnv(num_envs=3)
    >>> obs, info = venv.reset(seed=[1, 2, 3])
    >>> obs.shape
    (3, 6)
    >>> single_obs, _ = DPOACEnv().reset(seed=2)
    >>> bool((obs[1] == single_obs).all())
    True
    """

    metadata: dict[str, Any] = {
        "render_modes": ["rgb_array"],
        "render_fps": 50,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        m_cart: float = _DEFAULTS["m_cart"],
        m1: float = _DEFAULTS["m1"],
        m2: float = _DEFAULTS["m2"],
        L1: float = _DEFAULTS["L1"],
        L2: float = _DEFAULTS["L2"],
        g: float = _DEFAULTS["g"],
        dt: float = _DEFAULTS["dt"],
        max_steps: int = _DEFAULTS["max_steps"],
        x_threshold: float = _DEFAULTS["x_threshold"],
        theta_threshold: float = _DEFAULTS["theta_threshold"],
        force_max: float = _DEFAULTS["force_max"],
        force_levels: int = _DEFAULTS["force_levels"],
        integrator: str = _DEFAULTS["integrator"],
        substeps: int = _DEFAULTS["substeps"],
        init_noise: float = _DEFAULTS["init_noise"],
        perturb_all: bool = _DEFAULTS["perturb_all"],
        reward: str = _DEFAULTS["reward"],
        render_mode: str | None = None,
    ):
        self.num_envs = _integer("num_envs", num_envs, 1)
        self._core = _Core(
            m_cart=m_cart, m1=m1, m2=m2, L1=L1, L2=L2, g=g, dt=dt, max_steps=max_steps,
            x_threshold=x_threshold, theta_threshold=theta_threshold, force_max=force_max,
            force_levels=force_levels, integrator=integrator, substeps=substeps,
            init_noise=init_noise, perturb_all=perturb_all, reward=reward,
        )  # fmt: skip
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self._core.dt))}
        self.single_action_space = spaces.Discrete(self._core.force_levels)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = self._core.observation_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.sub_rngs: list[np.random.Generator] | None = None
        self._state: np.ndarray | None = None
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=bool)
        self._last_force = np.zeros(self.num_envs)
        self._surfaces: list[Any] | None = None

    params = property(lambda self: self._core.params, doc="Physical parameters (:class:`DPOACParams`).")
    forces = property(lambda self: self._core.forces.copy(), doc="Force (N) of each action index.")
    dt = property(lambda self: self._core.dt)
    max_steps = property(lambda self: self._core.max_steps)
    x_threshold = property(lambda self: self._core.x_threshold)
    theta_threshold = property(lambda self: self._core.theta_threshold)
    integrator = property(lambda self: self._core.integrator)
    substeps = property(lambda self: self._core.substeps)

    @property
    def state(self) -> np.ndarray | None:
        """The current states (N, 6) float64; settable (in place or whole)."""
        return self._state

    @state.setter
    def state(self, value: np.ndarray) -> None:
        s = np.array(value, dtype=np.float64)
        if s.shape != (self.num_envs, 6):
            raise ValueError(f"state must have shape ({self.num_envs}, 6), got {s.shape}")
        self._state = s

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ):
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(self.num_envs)]  # Gymnasium's convention
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} sub-envs")
        if self.sub_rngs is None or seed is not None:
            # an unseeded reset keeps existing generators (like Env.reset(seed=None))
            old = self.sub_rngs
            self.sub_rngs = [
                seeding.np_random(s)[0] if (s is not None or old is None) else old[i] for i, s in enumerate(seeds)
            ]
        self._state = np.stack([self._core.start_state(rng) for rng in self.sub_rngs])
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=bool)
        self._last_force = np.zeros(self.num_envs)
        return self._state.astype(np.float32), {}

    def step(self, actions: Any):
        if self._state is None:
            raise RuntimeError("Call reset before using step method.")
        a = np.asarray(actions)
        if (
            a.shape != (self.num_envs,)
            or not np.issubdtype(a.dtype, np.integer)
            or (a < 0).any()
            or (a >= self._core.force_levels).any()
        ):
            raise ValueError(f"{actions!r} is not a valid action batch for {self.action_space}")
        a = a.astype(np.int64, copy=False)
        resetting = self._prev_done
        self._state = self._core.advance(self._state, a, active=~resetting)
        self._last_force = self._core.forces[a]
        self._steps += 1
        terminated = self._core.terminated(self._state)
        truncated = self._steps >= self._core.max_steps
        reward = self._core.rewards(self._state)
        # next-step autoreset: sub-envs done at the previous step restart now
        for i in np.flatnonzero(resetting):
            self._state[i] = self._core.start_state(self.sub_rngs[i])
        self._steps[resetting] = 0
        self._last_force[resetting] = 0.0
        reward[resetting] = 0.0
        terminated[resetting] = False
        truncated[resetting] = False
        self._prev_done = terminated | truncated
        return self._state.astype(np.float32), reward, terminated, truncated, {}

    def get_state(self) -> dict[str, Any]:
        """Everything the next steps depend on (rl-lab checkpoints): plain arrays and RNG states."""
        return {
            "state": self._state.copy(),
            "steps": self._steps.copy(),
            "prev_done": self._prev_done.copy(),
            "last_force": self._last_force.copy(),
            "sub_rngs": [rng.bit_generator.state for rng in self.sub_rngs],
        }

    def set_state(self, saved: dict[str, Any]) -> None:
        self._state = np.array(saved["state"], dtype=np.float64)
        self._steps = np.array(saved["steps"], dtype=np.int64)
        self._prev_done = np.array(saved["prev_done"], dtype=bool)
        self._last_force = np.array(saved["last_force"], dtype=np.float64)
        for rng, st in zip(self.sub_rngs, saved["sub_rngs"], strict=True):
            rng.bit_generator.state = st

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode, "
                'e.g. gym.make_vec("rl_lab/DPOAC-v0", render_mode="rgb_array")'
            )
            return None
        if self._state is None:
            raise RuntimeError("Call reset before rendering.")
        pygame, gfxdraw = _import_pygame()
        self._surfaces = [
            _draw(pygame, gfxdraw, self._state[i], float(self._last_force[i]), self._core) for i in range(self.num_envs)
        ]
        return tuple(_frame(pygame, s) for s in self._surfaces)

    def close_extras(self, **kwargs: Any) -> None:
        if self._surfaces is not None:
            import pygame

            pygame.quit()
            self._surfaces = None


# ---------------------------------------------------- rl-lab registry hook
_KWARGS = tuple(_DEFAULTS) + ("render_mode",)
_CONFIG_ONLY = {"name", "bounds", "bins"}  # rl-lab EnvConfig fields that are not env arguments


def make_vector(config: Any, num_envs: int, render_mode: str | None = None) -> DPOACVectorEnv:
    """rl-lab's env factory: a :class:`DPOACVectorEnv` with one sub-env per run.

    ``config`` is a mapping (an OmegaConf ``DictConfig`` is one), a dataclass
    instance, or any object with attributes. Its entries named like the env's
    keyword arguments (``dt``, ``force_max``, ...) are passed on; ``name`` and
    ``bounds`` (rl-lab's own env-config fields) are skipped; any other entry
    raises ``TypeError`` so that a misspelt setting is not silently ignored.
    """
    if isinstance(config, Mapping):
        items = dict(config)
    elif is_dataclass(config) and not isinstance(config, type):
        items = asdict(config)
    else:
        items = {k: getattr(config, k) for k in _KWARGS if hasattr(config, k)}
    unknown = sorted(set(items) - set(_KWARGS) - _CONFIG_ONLY)
    if unknown:
        raise TypeError(f"unknown DPOAC env setting(s) {unknown}; known: {sorted(_KWARGS)}")
    kwargs = {k: v for k, v in items.items() if k in _KWARGS}
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    return DPOACVectorEnv(num_envs=num_envs, **kwargs)
