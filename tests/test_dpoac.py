"""Tests of the DPOAC environment (issue 3): physics, LQR, Gymnasium API, vector env.

The physics checks are independent of the model code where it matters: energy
and the power balance come from the Lagrangian's own invariants, and the
Euler-Lagrange check rebuilds the Lagrangian from the rod geometry alone
(positions only; velocities by complex-step differentiation) and evaluates the
residual ``d/dt dL/dq' - dL/dq - (u, 0, 0)`` by finite differences.
"""

from __future__ import annotations

import doctest
import math
import os
import warnings

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # headless pygame for the render tests

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from scipy.integrate import solve_ivp

from rl_lab.envs import dpoac
from rl_lab.envs.dpoac import (
    DPOACEnv,
    DPOACParams,
    DPOACVectorEnv,
    dop853_step,
    dynamics,
    energy,
    linearize,
    lqr_action,
    lqr_gain,
    make_vector,
    nearest_level,
    rk4_step,
)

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


# --------------------------------------------------------------------- LQR
def test_linearisation_unstable_and_lqr_closes_loop():
    A, B = linearize(PARAMS)
    assert A.shape == (6, 6) and B.shape == (6, 1)
    eig = np.linalg.eigvals(A)
    assert np.any((eig.real > 1.0) & (np.abs(eig.imag) < 1e-9))  # a positive real eigenvalue
    # the linearisation matches the full model near upright
    s = np.array([0.01, 0.002, -0.003, 0.004, -0.002, 0.001])
    assert np.allclose(dynamics(s, 0.3, PARAMS), A @ s + B[:, 0] * 0.3, atol=1e-5)
    K = lqr_gain(PARAMS)
    assert K.shape == (1, 6)
    assert np.all(np.linalg.eigvals(A - B @ K).real < 0)


def test_lqr_gain_follows_parameters():
    assert not np.allclose(lqr_gain(DPOACParams(m2=1.0)), lqr_gain(PARAMS))


@pytest.mark.parametrize("corner", [(a, b) for a in (-0.1, 0.1) for b in (-0.1, 0.1)])
def test_lqr_balances_nonlinear_from_corners(corner):
    env = DPOACEnv()
    env.reset(seed=0)
    env.unwrapped.state = np.array([0.0, corner[0], corner[1], 0.0, 0.0, 0.0])
    K = lqr_gain(env.unwrapped.params)
    for t in range(500):
        action = int(lqr_action(env.unwrapped.state, K, env.unwrapped.forces))
        _, _, terminated, truncated, _ = env.step(action)
        assert not terminated, f"fell at step {t}"
    assert truncated
    assert np.abs(env.unwrapped.state[1:3]).max() < 0.1


def test_lqr_success_rate_vectorised():
    venv = DPOACVectorEnv(num_envs=200)
    venv.reset(seed=list(range(200)))
    K = lqr_gain(venv.params)
    failed = np.zeros(200, dtype=bool)
    for _ in range(500):
        _, _, terminated, truncated, _ = venv.step(lqr_action(venv.state, K, venv.forces))
        failed |= terminated
    assert truncated.all()
    assert failed.mean() <= 0.01


def test_nearest_level_and_lqr_action_shapes():
    forces = np.linspace(-30, 30, 5)
    assert nearest_level(np.array([-100.0, -23.0, -22.0, 0.1, 29.0, 100.0]), forces).tolist() == [0, 0, 1, 2, 4, 4]
    K = lqr_gain(PARAMS)
    states = np.random.default_rng(0).uniform(-0.1, 0.1, (7, 6))
    a = lqr_action(states, K, forces)
    assert a.shape == (7,)
    assert a.tolist() == [int(lqr_action(s, K, forces)) for s in states]


# -------------------------------------------------------------- integrators
def test_rk4_step_close_to_dop853_one_step():
    s = np.array([0.1, 0.3, -0.2, 0.5, -1.0, 2.0])
    ref = dop853_step(s, 12.0, 0.02, PARAMS, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(rk4_step(s, 12.0, 0.02, 2, PARAMS) - ref)) < 1e-6


def test_rk4_closed_loop_within_1e4_of_dop853():
    # the docstring's criterion for the default substeps, on one corner start:
    # smooth LQR (clipped, held per step) so both runs see the same control law
    sub = DPOACEnv().substeps
    K = lqr_gain(PARAMS)[0]
    y_rk = y_ref = np.array([0.0, 0.1, -0.1, 0.0, 0.0, 0.0])
    worst = 0.0
    for _ in range(500):
        y_rk = rk4_step(y_rk, float(np.clip(-K @ y_rk, -30, 30)), 0.02, sub, PARAMS)
        y_ref = dop853_step(y_ref, float(np.clip(-K @ y_ref, -30, 30)), 0.02, PARAMS, rtol=1e-12, atol=1e-12)
        worst = max(worst, np.abs(y_rk - y_ref).max())
    assert worst < 1e-4


# ---------------------------------------------------------- Gymnasium API
def test_check_env_passes():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(DPOACEnv(), skip_render_check=True)
        check_env(DPOACEnv(integrator="dop853", force_levels=3, reward="shaped"), skip_render_check=True)
        check_env(DPOACEnv(render_mode="rgb_array"))


def _rollout(env, seed: int, n: int = 200, action_seed: int = 99) -> np.ndarray:
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(n):
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        out.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs)
    return np.array(out)


def test_same_seed_same_rollout_and_different_seeds_differ():
    a = _rollout(DPOACEnv(), seed=3)
    b = _rollout(DPOACEnv(), seed=3)
    c = _rollout(DPOACEnv(), seed=4)
    assert np.array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    assert not np.array_equal(a[0], c[0])


def test_start_state_distribution():
    env = DPOACEnv()
    starts = np.array([env.reset(seed=s)[0] for s in range(200)])
    assert np.all(starts[:, [0, 3, 4, 5]] == 0)
    assert np.all(np.abs(starts[:, 1:3]) <= 0.1) and starts[:, 1:3].std() > 0.04
    env = DPOACEnv(perturb_all=True, init_noise=0.05)
    starts = np.array([env.reset(seed=s)[0] for s in range(50)])
    assert np.all(np.abs(starts) <= 0.05) and np.all(starts.std(axis=0) > 0.01)


def test_termination_and_truncation():
    env = DPOACEnv(max_steps=5)
    env.reset(seed=0)
    env.unwrapped.state = np.array([2.399, 0.0, 0.0, 1.0, 0.0, 0.0])  # leaving the track
    _, reward, terminated, truncated, _ = env.step(1)
    assert terminated and not truncated and reward == 1.0
    env.reset(seed=0)
    env.unwrapped.state = np.array([0.0, math.pi / 2 - 1e-3, 0.0, 0.0, 2.0, 0.0])  # rod 1 falling
    assert env.step(0)[2]
    env.reset(seed=0)
    env.unwrapped.state = np.zeros(6)
    for _ in range(4):
        assert env.step(0)[3] is False
    assert env.step(0)[3] is True


def test_shaped_reward():
    env = DPOACEnv(reward="shaped")
    env.reset(seed=0)
    env.unwrapped.state = np.zeros(6)
    r0 = env.step(0)[1]
    assert 0.99 < r0 <= 1.0
    env.unwrapped.state = np.array([1.2, 0.4, -0.4, 0.0, 0.0, 0.0])
    r1 = env.step(0)[1]
    assert 0.0 <= r1 < r0


def test_state_is_settable_and_used():
    env = DPOACEnv()
    env.reset(seed=0)
    s = np.array([0.1, 0.05, -0.02, 0.3, 0.1, -0.2])
    env.unwrapped.state = s
    obs = env.step(1)[0]
    expected = rk4_step(s, 30.0, 0.02, env.substeps, PARAMS)
    assert np.array_equal(env.unwrapped.state, expected)
    assert np.array_equal(obs, expected.astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.unwrapped.state = np.zeros(5)


def test_params_and_forces_exposed():
    env = DPOACEnv(m1=0.6, force_max=12.0, force_levels=4)
    assert env.unwrapped.params == DPOACParams(m1=0.6)
    assert np.allclose(env.unwrapped.forces, [-12, -4, 4, 12])
    assert env.action_space == gym.spaces.Discrete(4)
    with pytest.raises(Exception):
        env.unwrapped.params.m1 = 1.0  # frozen


# ------------------------------------------------------- parameter checks
BAD = [
    ("m_cart", 0.0), ("m1", -1.0), ("m2", 0.0), ("L1", 0.0), ("L2", -0.5), ("g", -9.81),
    ("dt", 0.0), ("max_steps", 0), ("x_threshold", -1.0), ("theta_threshold", 4.0),
    ("force_max", 0.0), ("force_max", float("nan")), ("force_levels", 1), ("force_levels", 2.5),
    ("integrator", "euler"), ("substeps", 0), ("init_noise", -0.1), ("init_noise", 2.0),
    ("perturb_all", "yes"), ("reward", "sparse"), ("render_mode", "ansi"),
]  # fmt: skip


@pytest.mark.parametrize("cls", [DPOACEnv, DPOACVectorEnv])
@pytest.mark.parametrize("name,value", BAD, ids=[f"{n}={v}" for n, v in BAD])
def test_bad_params_raise_naming_parameter(cls, name, value):
    with pytest.raises(ValueError, match=name):
        cls(**{name: value})


def test_bad_num_envs():
    with pytest.raises(ValueError, match="num_envs"):
        DPOACVectorEnv(num_envs=0)


def test_error_message_gives_range():
    with pytest.raises(ValueError, match=r"force_levels must be an integer >= 2"):
        DPOACEnv(force_levels=1)
    with pytest.raises(ValueError, match=r"integrator must be one of \['rk4', 'dop853'\]"):
        DPOACEnv(integrator="rk45")


# -------------------------------------------------------------- vector env
def test_vector_env_spaces_and_metadata():
    venv = DPOACVectorEnv(num_envs=4, force_levels=3)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert venv.single_observation_space.shape == (6,) and venv.single_observation_space.dtype == np.float32
    assert venv.single_action_space == gym.spaces.Discrete(3)
    assert venv.observation_space.shape == (4, 6)
    assert venv.action_space.shape == (4,)
    obs, _ = venv.reset(seed=0)
    assert obs.dtype == np.float32 and venv.state.shape == (4, 6)
    assert venv.observation_space.contains(obs)


def test_vector_int_seed_convention():
    obs, _ = DPOACVectorEnv(num_envs=3).reset(seed=10)
    for i in range(3):
        assert np.array_equal(obs[i], DPOACEnv().reset(seed=10 + i)[0])


def _policy_actions(rng, states, K, forces, eps):
    # LQR with a per-sub-env chance eps of a random action: eps 0 balances to
    # truncation, eps 1 falls within ~25 steps
    a = lqr_action(states, K, forces)
    rand = rng.random(len(a)) < eps
    a[rand] = rng.integers(len(forces), size=rand.sum())
    return a


@pytest.mark.parametrize("integrator,steps", [("rk4", 400), ("dop853", 60)])
def test_vector_env_equals_single_envs_step_for_step(integrator, steps):
    n = 4
    kwargs = dict(integrator=integrator, max_steps=30, force_levels=3)
    seeds = [11, 5, 2024, 7]
    venv = DPOACVectorEnv(num_envs=n, **kwargs)
    singles = [DPOACEnv(**kwargs) for _ in range(n)]
    v_obs, _ = venv.reset(seed=seeds)
    s_obs = [env.reset(seed=s)[0] for env, s in zip(singles, seeds)]
    K = lqr_gain(venv.params)
    rng = np.random.default_rng(0)
    done = [False] * n
    n_term = n_trunc = 0
    for _ in range(steps):
        assert np.array_equal(v_obs, np.array(s_obs))
        actions = _policy_actions(rng, venv.state, K, venv.forces, eps=np.array([0.0, 0.3, 1.0, 1.0]))
        v_obs, v_rew, v_term, v_trunc, _ = venv.step(actions)
        for i, env in enumerate(singles):
            if done[i]:
                # next-step autoreset: the vector env ignored this action and reset sub-env i
                s_obs[i], _ = env.reset()
                assert v_rew[i] == 0.0 and not v_term[i] and not v_trunc[i]
                done[i] = False
                continue
            s_obs[i], r, term, trunc, _ = env.step(int(actions[i]))
            assert (v_rew[i], bool(v_term[i]), bool(v_trunc[i])) == (r, term, trunc)
            done[i] = term or trunc
            n_term += term
            n_trunc += trunc and not term
    assert np.array_equal(v_obs, np.array(s_obs))
    assert n_term > 0 and n_trunc > 0  # both kinds of episode end were exercised


def test_sub_env_independent_of_batch():
    # sub-env 0's trajectory must not depend on what the other sub-envs do
    rng = np.random.default_rng(1)
    acts = rng.integers(2, size=(300, 5))
    v1 = DPOACVectorEnv(num_envs=1)
    v5 = DPOACVectorEnv(num_envs=5)
    o1, _ = v1.reset(seed=[42])
    o5, _ = v5.reset(seed=[42, 1, 2, 3, 4])
    for t in range(300):
        assert np.array_equal(o1[0], o5[0])
        o1 = v1.step(acts[t, :1])[0]
        o5 = v5.step(acts[t])[0]


def test_next_step_autoreset_semantics():
    venv = DPOACVectorEnv(num_envs=2)
    venv.reset(seed=[0, 1])
    venv.state[0] = [3.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # off the track: fails on this step
    obs, rew, term, trunc, _ = venv.step(np.array([0, 0]))
    assert term.tolist() == [True, False] and rew.tolist() == [1.0, 1.0]
    expected_start = DPOACEnv().reset(seed=0)[0]  # draw 1 of sub-env 0's generator
    obs, rew, term, trunc, _ = venv.step(np.array([1, 1]))
    assert rew[0] == 0.0 and not term[0] and not trunc[0]
    assert not np.array_equal(obs[0], expected_start)  # it is the *second* draw
    single = DPOACEnv()
    single.reset(seed=0)
    assert np.array_equal(obs[0], single.reset()[0])


def test_vector_state_settable():
    venv = DPOACVectorEnv(num_envs=3)
    venv.reset(seed=0)
    venv.state = np.zeros((3, 6))
    venv.step(np.array([0, 1, 0]))
    assert venv.state[0, 3] < 0 < venv.state[1, 3]
    with pytest.raises(ValueError, match="shape"):
        venv.state = np.zeros((2, 6))


def test_vector_reset_seed_list_length():
    with pytest.raises(ValueError, match="seeds"):
        DPOACVectorEnv(num_envs=3).reset(seed=[1, 2])


def test_make_vector_factory():
    venv = make_vector({"name": "dpoac", "bounds": None, "force_levels": 5, "max_steps": 100}, num_envs=3)
    assert venv.num_envs == 3 and venv.single_action_space.n == 5 and venv.max_steps == 100
    with pytest.raises(TypeError, match="max_episode_steps"):
        make_vector({"name": "dpoac", "max_episode_steps": 100}, num_envs=1)


@pytest.mark.parametrize("bad", [np.array([0, 2]), np.array([0.0, 1.0]), np.array([0, 1, 1]), np.array([-1, 0])])
def test_vector_step_rejects_bad_actions(bad):
    venv = DPOACVectorEnv(num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        venv.step(bad)


# ------------------------------------------------------------ registration
def test_gym_make_and_make_vec():
    import rl_lab  # noqa: F401  (registers rl_lab/DPOAC-v0)

    env = gym.make("rl_lab/DPOAC-v0", force_levels=5)
    assert isinstance(env.unwrapped, DPOACEnv) and env.action_space.n == 5
    env.reset(seed=0)
    K = lqr_gain(env.unwrapped.params)
    for t in range(500):
        _, _, terminated, truncated, _ = env.step(int(lqr_action(env.unwrapped.state, K, env.unwrapped.forces)))
        if terminated or truncated:
            break
    assert truncated and not terminated and t == 499  # the env truncates itself at max_steps
    venv = gym.make_vec("rl_lab/DPOAC-v0", num_envs=3, max_steps=50)
    assert isinstance(venv.unwrapped, DPOACVectorEnv) and venv.num_envs == 3
    obs, _ = venv.reset(seed=[1, 2, 3])
    assert obs.shape == (3, 6)


# --------------------------------------------------------------- rendering
def test_render_rgb_array():
    pytest.importorskip("pygame")
    env = DPOACEnv(render_mode="rgb_array")
    env.reset(seed=0)
    env.step(1)
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    assert (frame != 255).any() and (frame == 255).any()
    env.close()
    venv = DPOACVectorEnv(num_envs=2, render_mode="rgb_array")
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 2 and frames[0].shape == (400, 600, 3)
    venv.close()


def test_render_human_headless():
    pytest.importorskip("pygame")
    env = DPOACEnv(render_mode="human")
    env.reset(seed=0)
    env.step(0)
    env.close()


def test_render_without_pygame_raises(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "pygame" or name.startswith("pygame."):
            raise ImportError("no pygame")
        return real_import(name, *args, **kwargs)

    env = DPOACEnv(render_mode="rgb_array")
    env.reset(seed=0)
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(gym.error.DependencyNotInstalled, match="pygame"):
        env.render()


# ----------------------------------------------------------------- doctest
def test_docstring_examples():
    result = doctest.testmod(dpoac, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted >= 8
    assert result.failed == 0
