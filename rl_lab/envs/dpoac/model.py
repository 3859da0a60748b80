r"""The DPOAC model: parameters, equations of motion, energy and integrators.

The model is the one the DPOAC paper ("Machine Learning Methods for Control of
a Double Pendulum on A Cart", 2022, sec. 3) takes from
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

The default ``substeps = 2`` is the smallest count that keeps a 500-step
closed-loop episode within 1e-4 of a DOP853 reference (``rtol = atol =
1e-12``) under the continuous LQR law ``u = -K s`` (clipped to
``+-force_max``, held per step). Under the snapped (bang-bang) LQR no such
pointwise bound exists for any pair of integrators: a difference in the last
digits eventually flips one push, and the trajectories part (both stay
balanced). ``python benchmarks/bench_dpoac.py --accuracy`` prints the
deviations and the energy drift of free swinging; docs/guide/environments.md's DPOAC section
lists them.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property
from typing import NamedTuple

import numpy as np

from rl_lab.config import DPOACConfig, validate

__all__ = ["DPOACParams", "dynamics", "energy", "rk4_step", "dop853_step", "DOP853_RTOL", "DOP853_ATOL"]

#: Tolerances of the ``integrator="dop853"`` reference step.
DOP853_RTOL = 1e-10
DOP853_ATOL = 1e-12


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
    Defaults and allowed ranges are those of the env settings,
    :class:`rl_lab.config.DPOACConfig`.
    """

    m_cart: float = DPOACConfig.m_cart
    m1: float = DPOACConfig.m1
    m2: float = DPOACConfig.m2
    L1: float = DPOACConfig.L1
    L2: float = DPOACConfig.L2
    g: float = DPOACConfig.g

    def __post_init__(self) -> None:
        # the env settings' own range checks, so that no second copy of them exists
        validate(DPOACConfig(**{f.name: getattr(self, f.name) for f in fields(self)}))

    @classmethod
    def of(cls, settings: DPOACConfig) -> DPOACParams:
        """The physical part of (validated) env settings."""
        return cls(**{f.name: getattr(settings, f.name) for f in fields(cls)})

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
