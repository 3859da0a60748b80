"""The kit's replay buffer with prioritized replay as an option (rl_lab/kit/replay.py)."""

from __future__ import annotations

import numpy as np
import pytest

from rl_lab.kit.replay import ReplayBuffer

PER = {"alpha": 0.6, "eps": 1e-6}


def filled(prioritized=PER, runs=2, capacity=4, steps=6):
    buf = ReplayBuffer(num_runs=runs, capacity=capacity, obs_shape=(1,), action_shape=(2,), prioritized=prioritized)
    for t in range(steps):
        obs = np.full((runs, 1), t, np.float32)
        buf.add(np.ones(runs, bool), obs, np.full((runs, 2), t), np.full(runs, float(t)), obs + 1, np.zeros(runs, bool))
    return buf


def test_new_transitions_are_drawn_alike_until_priorities_are_set():
    """Every stored slot starts at the run's max priority (1): stratified draws over equal
    priorities are uniform, and every weight is 1."""
    buf = filled()
    batch = buf.sample(np.full((2, 4), 0.5), beta_R=np.array([0.4, 0.4]))
    assert batch["slot"].tolist() == [[0, 1, 2, 3]] * 2 and (batch["weight"] == 1.0).all()
    np.testing.assert_array_equal(batch["obs"][..., 0], buf.obs[np.arange(2)[:, None], batch["slot"], 0])


def test_priorities_follow_the_td_errors_and_the_weights_correct_for_them():
    """After update_priorities: P(i) = p_i / sum p with p = (|delta| + eps)^alpha; w_i =
    (N P(i))^-beta over the minibatch's largest; a masked run's priorities stay."""
    buf = filled()
    td = np.array([[1.0, 2.0, 0.5, 4.0], [9.0, 9.0, 9.0, 9.0]])
    buf.update_priorities(np.array([[0, 1, 2, 3]] * 2), td, mask_R=np.array([True, False]))
    p = (np.abs(td[0]) + 1e-6) ** 0.6
    np.testing.assert_allclose(buf.per.probabilities()[0], p / p.sum(), rtol=1e-12)
    np.testing.assert_allclose(buf.per.probabilities()[1], [0.25] * 4)  # run 1 was masked
    batch = buf.sample(np.full((2, 4), 0.5), beta_R=np.array([1.0, 1.0]))
    want = (4 * p[batch["slot"][0]] / p.sum()) ** -1.0
    np.testing.assert_allclose(batch["weight"][0], want / want.max(), rtol=1e-6)
    assert buf.per.max_R.tolist() == [pytest.approx(p.max()), 1.0]


def test_a_prioritized_buffer_resumes_its_draws_and_refuses_a_state_without_priorities():
    buf = filled()
    buf.update_priorities(np.array([[0, 1, 2, 3]] * 2), np.arange(8.0).reshape(2, 4))
    again = ReplayBuffer(num_runs=2, capacity=4, obs_shape=(1,), action_shape=(2,), prioritized=PER)
    again.load_state_dict(buf.state_dict())
    u = np.random.default_rng(0).random((2, 3))
    a, b = buf.sample(u, beta_R=np.array([0.5, 0.7])), again.sample(u, beta_R=np.array([0.5, 0.7]))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="holds no priorities"):
        again.load_state_dict(filled(prioritized=None).state_dict())
