"""Fixed feature maps phi(s) for linear value functions.

Every map turns an ``(N, D)`` batch of observations into an ``(N, F)`` float64
array and carries ``step_scale_F``, the factor each feature's step size is
multiplied by (1 everywhere except the Fourier basis, whose higher
frequencies learn more slowly: Konidaris, Osentoski and Thomas 2011, sec. 3).

Rows are computed independently of each other with elementwise numpy only
(no BLAS matrix product whose blocking could depend on the batch size), so a
run's features are bit-for-bit the same whichever runs share its batch.
"""

from __future__ import annotations

import itertools
import math
from typing import Optional, Sequence

import numpy as np


class RawFeatures:
    """The observation itself plus a constant bias feature: ``[s, 1]``.

    >>> f = RawFeatures(2)
    >>> f(np.array([[0.5, -2.0]])).tolist()
    [[0.5, -2.0, 1.0]]
    >>> f.n_features, f.step_scale_F.tolist()
    (3, [1.0, 1.0, 1.0])
    """

    def __init__(self, n_dims: int):
        self.n_features = n_dims + 1
        self.step_scale_F = np.ones(self.n_features)
        self.bias_index = n_dims  # the constant-1 feature (init_q sets its weight)

    def __call__(self, obs_NO: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs_NO, dtype=np.float64)
        return np.concatenate([obs, np.ones((obs.shape[0], 1))], axis=1)


def link_heights(theta1: np.ndarray, theta2: np.ndarray, L1: float, L2: float) -> tuple[np.ndarray, np.ndarray]:
    """Heights above the hinge of the top of rod 1 and of the tip of rod 2.

    Angles are DPOAC's absolute angles from the upright vertical
    (:mod:`rl_lab.envs.dpoac`), so ``y1 = L1 cos th1`` and
    ``y2 = L1 cos th1 + L2 cos th2``.

    >>> y1, y2 = link_heights(np.array([0.0, math.pi / 2]), np.array([0.0, 0.0]), 0.5, 0.75)
    >>> np.round(y1, 12).tolist(), np.round(y2, 12).tolist()  # upright; rod 1 horizontal, rod 2 up
    ([0.5, 0.0], [1.25, 0.75])
    """
    y1 = L1 * np.cos(theta1)
    return y1, y1 + L2 * np.cos(theta2)


class PaperFeatures:
    """The DPOAC paper's linear-Q feature vector (sec. 5.3), plus a bias.

    ``[x, th1, th2, x', th1', th2', y2 - y1, 2L - y2, 1]`` for the DPOAC state
    ``(x, th1, th2, x', th1', th2')``.

    Interpretation of the paper's last two entries: the text calls ``y2 - y1``
    "the horizontal difference between the end of either arm" but names it
    with ``y``, which its sec. 3.1 uses for heights (``V = m g y``); we follow
    the symbols: ``y1``, ``y2`` are the *heights* of the ends of rod 1 and rod 2
    (:func:`link_heights`, the rod ends rather than the paper's centres of
    mass, since the text speaks of "the end of either arm" and "the tip").
    ``2L - y2`` is "the difference between the tip of the second arm and 2*L":
    with two rods of one length ``L``, ``2L`` is the tip's upright height, so
    for unequal rods we take ``2L = L1 + L2``: the feature is the tip's drop
    below upright, 0 when balanced and positive otherwise. (The paper's weight
    vector lists 7 entries for its 8 features; we use one weight per feature
    and per action, plus the bias weight.)

    >>> f = PaperFeatures(L1=0.5, L2=0.75)
    >>> f(np.array([[0.1, 0.0, 0.0, 0.2, 0.3, 0.4]])).tolist()
    [[0.1, 0.0, 0.0, 0.2, 0.3, 0.4, 0.75, 0.0, 1.0]]
    """

    n_dims = 6

    def __init__(self, *, L1: float, L2: float):
        self.L1, self.L2 = float(L1), float(L2)
        self.n_features = 9
        self.step_scale_F = np.ones(self.n_features)
        self.bias_index = 8

    def __call__(self, obs_NO: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs_NO, dtype=np.float64)
        y1, y2 = link_heights(obs[:, 1], obs[:, 2], self.L1, self.L2)
        extra = np.stack([y2 - y1, (self.L1 + self.L2) - y2, np.ones(obs.shape[0])], axis=1)
        return np.concatenate([obs, extra], axis=1)


def fourier_coefficients(n_dims: int, order: int, max_coupling: Optional[int] = None) -> np.ndarray:
    """All integer vectors ``c`` in ``{0..order}^D`` (with at most ``max_coupling`` non-zero entries).

    Rows are in ``itertools.product`` order, so ``c = 0`` comes first.
    ``max_coupling`` restricts how many state variables one feature couples,
    the usual way to keep the basis tractable in more dimensions: the full
    basis has ``(order + 1)^D`` features.

    >>> fourier_coefficients(2, 1).tolist()
    [[0, 0], [0, 1], [1, 0], [1, 1]]
    >>> len(fourier_coefficients(4, 3)), len(fourier_coefficients(6, 3)), len(fourier_coefficients(6, 3, 2))
    (256, 4096, 154)
    """
    k_max = n_dims if max_coupling is None else min(max_coupling, n_dims)
    rows = []
    # built support by support (k non-zero entries), so a coupling cap never
    # enumerates the whole (order + 1)^D grid; sorted back into product order
    for k in range(k_max + 1):
        for support in itertools.combinations(range(n_dims), k):
            for values in itertools.product(range(1, order + 1), repeat=k):
                c = [0] * n_dims
                for d, v in zip(support, values):
                    c[d] = v
                rows.append(tuple(c))
    rows.sort()
    return np.array(rows, dtype=np.int64).reshape(len(rows), n_dims)


def fourier_size(n_dims: int, order: int, max_coupling: Optional[int] = None) -> int:
    """Number of Fourier features, without building them.

    >>> fourier_size(4, 3), fourier_size(6, 3, 2)
    (256, 154)
    """
    k_max = n_dims if max_coupling is None else min(max_coupling, n_dims)
    return sum(math.comb(n_dims, k) * order**k for k in range(k_max + 1))


class FourierFeatures:
    """Fourier basis: ``cos(pi c . s)`` over a state normalised to ``[0, 1]^D``.

    Konidaris, Osentoski and Thomas 2011 ("Value function approximation in
    reinforcement learning using the Fourier basis", AAAI), eq. (4): the
    order-``n`` basis has one feature per ``c`` in ``{0..n}^D``. Each dimension
    is mapped ``s = (obs - low) / (high - low)`` and clipped to ``[0, 1]``
    (the basis is only meant for that box). Their sec. 3 step-size rule
    ``alpha_i = alpha / ||c_i||`` (``alpha`` for ``c = 0``) is ``step_scale_F``.

    >>> f = FourierFeatures(low=[0.0], high=[2.0], order=2)
    >>> np.round(f(np.array([[0.0], [1.0], [5.0]])), 12).tolist()
    [[1.0, 1.0, 1.0], [1.0, 0.0, -1.0], [1.0, -1.0, 1.0]]
    >>> f.step_scale_F.tolist()
    [1.0, 1.0, 0.5]
    """

    def __init__(
        self, *, low: Sequence[float], high: Sequence[float], order: int, max_coupling: Optional[int] = None
    ):
        self.low = np.asarray(low, dtype=np.float64)
        self.width = np.asarray(high, dtype=np.float64) - self.low
        self.coeffs_FD = fourier_coefficients(len(self.low), order, max_coupling).astype(np.float64)
        # pi folded into the coefficients once; column d multiplies state dimension d
        self._pi_c_DF = np.ascontiguousarray(np.pi * self.coeffs_FD.T)
        self.n_features = len(self.coeffs_FD)
        norm_F = np.sqrt((self.coeffs_FD**2).sum(axis=1))
        self.step_scale_F = np.where(norm_F > 0, 1.0 / np.where(norm_F > 0, norm_F, 1.0), 1.0)
        self.bias_index = 0  # c = 0: the constant feature cos(0) = 1
        # no coupling cap in effect: the basis is the whole grid and factorises
        self._full = self.n_features == (order + 1) ** len(self.low)
        self._pi_k = np.pi * np.arange(order + 1, dtype=np.float64)

    def normalise(self, obs_NO: np.ndarray) -> np.ndarray:
        return np.clip((np.asarray(obs_NO, dtype=np.float64) - self.low) / self.width, 0.0, 1.0)

    def __call__(self, obs_NO: np.ndarray) -> np.ndarray:
        s_ND = self.normalise(obs_NO)
        if self._full:
            return self._full_grid(s_ND)
        # pi c . s summed dimension by dimension (D is 4 or 6): elementwise, row by row
        arg_NF = s_ND[:, 0:1] * self._pi_c_DF[0]
        for d in range(1, s_ND.shape[1]):
            arg_NF += s_ND[:, d : d + 1] * self._pi_c_DF[d]
        return np.cos(arg_NF, out=arg_NF)

    def _full_grid(self, s_ND: np.ndarray) -> np.ndarray:
        # The full grid factorises: exp(i pi c.s) = prod_d exp(i pi c_d s_d), so
        # the (n+1)^D features are the real part of outer products of D short
        # phasor tables: D (n+1) complex exponentials instead of (n+1)^D
        # cosines, and a complex multiply is cheaper than a cosine. The outer product with
        # the last dimension varying fastest is itertools.product order, the
        # order of coeffs_FD.
        n, n_dims = s_ND.shape
        e_NDK = np.exp(1j * (s_ND[:, :, None] * self._pi_k))
        z_NF = e_NDK[:, 0]
        for d in range(1, n_dims):
            z_NF = (z_NF[:, :, None] * e_NDK[:, d, None, :]).reshape(n, -1)
        return np.ascontiguousarray(z_NF.real)
