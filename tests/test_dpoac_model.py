"""Tests of the DPOAC model (rl_lab/envs/dpoac/model.py): energy, power balance, Euler-Lagrange, integrators.

The physics checks are independent of the model code where it matters: energy
and the power balance come from the Lagrangian's own invariants, and the
Euler-Lagrange check rebuilds the Lagrangian from the rod geometry alone
(positions only; velocities by complex-step differentiation) and evaluates the
residual ``d/dt dL/dq' - dL/dq - (u, 0, 0)`` by finite differences.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rl_lab.config import DPOACConfig
from rl_lab.envs.dpoac import DPOACEnv, DPOACParams, dop853_step, dynamics, energy, rk4_step

PARAMS = DPOACParams()
SMALL = np.array([0.0, 0.1, -0.05, 0.0, 0.0, 0.0])  # near upright, u = 0: falls and swings
LARGE = np.array([0.3, 2.5, -1.0, 0.5, 3.0, -2.0])  # a large swing


def _integrate(s0: np.ndarray, u: float, t_end: float = 10.0) -> np.ndarray:
    """Tight-tolerance DOP853 solution sampled every 0.02 s, (n, 6)."""
    sol = solve_ivp(
        lambda _t, z: dynamics(z, u, PARAMS),
        (0.0, t_end),
        s0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        t_eval=np.linspace(0.0, t_end, int(round(t_end / 0.02)) + 1),
    )
    assert sol.success
    return sol.y.T


# ------------------------------------------------------------------ energy
@pytest.mark.parametrize("s0", [SMALL, LARGE], ids=["small", "large"])
def test_energy_conserved_dop853(s0):
    e = energy(_integrate(s0, 0.0), PARAMS)
    drift = np.max(np.abs(e - e[0])) / abs(e[0])
    assert drift < 1e-6


@pytest.mark.parametrize("s0", [SMALL, LARGE], ids=["small", "large"])
def test_energy_rk4_default_substeps_within_documented_bound(s0):
    # module docstring: relative drift below 2e-2 over 10 s of free swinging
    env = DPOACEnv()
    s = s0[None, :]
    e0 = energy(s0, PARAMS)
    drift = 0.0
    for _ in range(500):
        s = rk4_step(s, 0.0, env.dt, env.substeps, PARAMS)
        drift = max(drift, abs(float(energy(s[0], PARAMS)) - e0) / abs(e0))
    assert drift < 2e-2


def test_power_balance_fixes_sign_of_force():
    # d(T+V)/dt = u x', so with constant u, T + V - u x is conserved; a wrong
    # sign on H u would make it drift by about 2 u (x(t) - x(0))
    u = 7.5
    traj = _integrate(np.array([0.0, 0.05, 0.02, 0.0, 0.0, 0.0]), u, t_end=2.0)
    assert abs(traj[-1, 0] - traj[0, 0]) > 0.5  # the force actually moved the cart
    inv = energy(traj, PARAMS) - u * traj[:, 0]
    assert np.max(np.abs(inv - inv[0])) / abs(inv[0]) < 1e-8


def test_force_pushes_cart_forward():
    # at rest upright, a push to +x accelerates the cart to +x and tips the rods back
    acc = dynamics(np.zeros(6), 10.0, PARAMS)
    assert acc[3] > 0 and acc[4] < 0


# --------------------------------------------------- Euler-Lagrange check
def _positions(q: np.ndarray, p: DPOACParams) -> np.ndarray:
    """Rod centres (x1, y1, x2, y2) from geometry alone; works for complex q."""
    x, t1, t2 = q
    return np.array(
        [
            x + p.L1 / 2 * np.sin(t1),
            p.L1 / 2 * np.cos(t1),
            x + p.L1 * np.sin(t1) + p.L2 / 2 * np.sin(t2),
            p.L1 * np.cos(t1) + p.L2 / 2 * np.cos(t2),
        ]
    )


def _lagrangian(q: np.ndarray, qd: np.ndarray, p: DPOACParams) -> float:
    h = 1e-30  # complex-step derivative: exact velocities d/dt pos = J(q) qd
    vel = np.imag(_positions(q + 1j * h * qd, p)) / h
    pos = _positions(q, p)
    kinetic = 0.5 * (
        p.m_cart * qd[0] ** 2
        + p.m1 * (vel[0] ** 2 + vel[1] ** 2)
        + p.m2 * (vel[2] ** 2 + vel[3] ** 2)
        + p.m1 * p.L1**2 / 12 * qd[1] ** 2
        + p.m2 * p.L2**2 / 12 * qd[2] ** 2
    )
    potential = p.g * (p.m1 * pos[1] + p.m2 * pos[3])
    return kinetic - potential


def _momenta(q: np.ndarray, qd: np.ndarray, p: DPOACParams) -> np.ndarray:
    # L is quadratic in qd, so a central difference with step 1 is exact
    eye = np.eye(3)
    return np.array([(_lagrangian(q, qd + eye[k], p) - _lagrangian(q, qd - eye[k], p)) / 2 for k in range(3)])


@pytest.mark.parametrize("seed", range(8))
def test_equations_of_motion_satisfy_euler_lagrange(seed):
    rng = np.random.default_rng(seed)
    p = DPOACParams(
        m_cart=rng.uniform(0.5, 3), m1=rng.uniform(0.2, 1), m2=rng.uniform(0.2, 1),
        L1=rng.uniform(0.3, 1), L2=rng.uniform(0.3, 1), g=9.81,
    )  # fmt: skip
    s = np.r_[rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi, 2), rng.uniform(-3, 3, 3)]
    u = rng.uniform(-30, 30)
    q, qd = s[:3], s[3:]
    qdd = dynamics(s, u, p)[3:]
    h = 1e-5
    # d/dt dL/dq' along the motion (q, q') -> (q + h q', q' + h q'')
    dpdt = (_momenta(q + h * qd, qd + h * qdd, p) - _momenta(q - h * qd, qd - h * qdd, p)) / (2 * h)
    eye = np.eye(3)
    dldq = np.array(
        [(_lagrangian(q + h * eye[k], qd, p) - _lagrangian(q - h * eye[k], qd, p)) / (2 * h) for k in range(3)]
    )
    residual = dpdt - dldq - np.array([u, 0.0, 0.0])
    scale = 1.0 + np.abs(dpdt).max() + np.abs(dldq).max() + abs(u)
    assert np.max(np.abs(residual)) / scale < 1e-7


# -------------------------------------------------------------- integrators
def test_rk4_step_close_to_dop853_one_step():
    s = np.array([0.1, 0.3, -0.2, 0.5, -1.0, 2.0])
    ref = dop853_step(s, 12.0, 0.02, PARAMS, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(rk4_step(s, 12.0, 0.02, 2, PARAMS) - ref)) < 1e-6


# ---------------------------------------------------------------- parameters
def test_params_defaults_are_the_env_settings():
    # one source of truth: DPOACParams reads its defaults from DPOACConfig
    cfg = DPOACConfig()
    assert dataclasses.asdict(PARAMS) == {f.name: getattr(cfg, f.name) for f in dataclasses.fields(DPOACParams)}
    assert DPOACParams.of(DPOACConfig(m1=0.6)) == DPOACParams(m1=0.6)


@pytest.mark.parametrize("name,value,allowed", [("m1", -1.0, "0.0 < value"), ("g", -9.81, "0.0 <= value"),
                                                ("L2", math.inf, "value < inf")])
def test_params_range_checked_by_the_config_validator(name, value, allowed):
    with pytest.raises(ValueError, match=rf"^{name}={value!r} is out of range: allowed .*{allowed}"):
        DPOACParams(**{name: value})
