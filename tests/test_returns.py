"""GAE, n-step and Monte-Carlo returns against hand-computed values, with a termination
and a truncation inside the rollout, and against a plain per-env loop for random rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_lab.kit.returns import discounted_returns, gae, n_step_targets

GAMMA, LAM = 0.9, 0.8


def one_env(rewards, values, next_values, terminated, truncated):
    """A (1, T, 1) rollout from per-step lists."""
    t = lambda x, dtype=torch.float64: torch.tensor(x, dtype=dtype).reshape(1, -1, 1)  # noqa: E731
    term, trunc = t(terminated, torch.bool), t(truncated, torch.bool)
    return t(rewards), t(values), t(next_values), term, term | trunc


# steps 0-1: an episode that terminates at 1; steps 2-3: one truncated at 3 (V(final obs) = 5);
# step 4: the rollout ends mid-episode (V(s') = 2)
ROLLOUT = one_env(rewards=[1.0, 2.0, 1.0, 1.0, 3.0], values=[0.5, 1.0, 2.0, 4.0, 1.0],
                  next_values=[1.0, 9.0, 4.0, 5.0, 2.0], terminated=[0, 1, 0, 0, 0], truncated=[0, 0, 0, 1, 0])


def test_gae_hand_computed():
    r, v, nv, term, end = ROLLOUT
    adv, target = gae(r, v, nv, term, end, gamma=GAMMA, lam=LAM)
    d = [1 + 0.9 * 1.0 - 0.5, 2 - 1.0, 1 + 0.9 * 4.0 - 2.0, 1 + 0.9 * 5.0 - 4.0, 3 + 0.9 * 2.0 - 1.0]
    # the termination's V(s') = 9 is not used; the truncation bootstraps from its final state's 5
    expected = [d[0] + 0.72 * d[1], d[1], d[2] + 0.72 * d[3], d[3], d[4]]
    np.testing.assert_allclose(adv[0, :, 0], expected)
    np.testing.assert_allclose(target[0, :, 0], np.array(expected) + [0.5, 1.0, 2.0, 4.0, 1.0])


def test_n_step_targets_hand_computed():
    r, _, nv, term, end = ROLLOUT
    target = n_step_targets(r, nv, term, end, gamma=GAMMA)
    expected = [1 + 0.9 * 2, 2.0, 1 + 0.9 * (1 + 0.9 * 5.0), 1 + 0.9 * 5.0, 3 + 0.9 * 2.0]
    np.testing.assert_allclose(target[0, :, 0], expected)


def test_monte_carlo_returns_hand_computed():
    r, _, _, _, end = ROLLOUT
    np.testing.assert_allclose(discounted_returns(r, end, GAMMA)[0, :, 0], [1 + 0.9 * 2, 2, 1.9, 1, 3])


def reference_gae(r, v, nv, term, end, gamma, lam):
    """Per env, a plain Python loop over time (CleanRL's recursion)."""
    out = np.zeros_like(r)
    for k in range(r.shape[0]):
        for e in range(r.shape[2]):
            running = 0.0
            for t in reversed(range(r.shape[1])):
                delta = r[k, t, e] + gamma * nv[k, t, e] * (1 - term[k, t, e]) - v[k, t, e]
                running = delta + gamma * lam * (1 - end[k, t, e]) * running
                out[k, t, e] = running
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_gae_equals_a_per_env_loop_on_random_rollouts(seed):
    rng = np.random.default_rng(seed)
    shape = (3, 12, 4)
    r, v, nv = (rng.normal(size=shape) for _ in range(3))
    term = rng.random(shape) < 0.1
    end = term | (rng.random(shape) < 0.1)
    adv, _ = gae(*(torch.as_tensor(x) for x in (r, v, nv, term, end)), gamma=0.97, lam=0.9)
    np.testing.assert_allclose(adv.numpy(), reference_gae(r, v, nv, term, end, 0.97, 0.9), rtol=1e-12)
    # lam = 1 and no bootstrap values: GAE + V is the discounted return of each (whole) episode
    zeros = np.zeros(shape)
    adv1, target1 = gae(*(torch.as_tensor(x) for x in (r, zeros, zeros, end, end)), gamma=0.97, lam=1.0)
    np.testing.assert_allclose(target1.numpy(), discounted_returns(torch.as_tensor(r), torch.as_tensor(end), 0.97).numpy())
