"""Matern-5/2 ARD kernel: values against scikit-learn, and the gradient contraction."""

import numpy as np
import pytest
from sklearn.gaussian_process.kernels import ConstantKernel, Matern

from optimizer import Matern52


def test_values_match_sklearn():
    rng = np.random.default_rng(0)
    X, Y = rng.random((9, 3)), rng.random((4, 3))
    ls = np.array([0.2, 0.7, 3.0])
    ours = Matern52(ls, 1.7)
    ref = ConstantKernel(1.7) * Matern(length_scale=ls, nu=2.5)
    assert np.allclose(ours(X, Y), ref(X, Y), atol=1e-12)
    assert np.allclose(ours(X), ref(X), atol=1e-12)
    assert np.allclose(ours.diag(X), 1.7)


def test_theta_round_trip():
    k = Matern52(np.array([0.3, 2.0]), 0.5)
    again = Matern52.from_theta(k.theta)
    assert np.allclose(again.lengthscales, k.lengthscales) and again.signal_variance == pytest.approx(0.5)


def test_grad_traces_equal_finite_differences():
    rng = np.random.default_rng(1)
    X = rng.random((12, 3))
    W = rng.standard_normal((12, 12))
    W = W + W.T
    k = Matern52(np.array([0.3, 0.6, 1.1]), 1.3)
    _, cache = k.gram(X)
    traces = k.grad_traces(cache, W)
    h = 1e-6
    for j in range(4):
        t = k.theta.copy()
        t[j] += h
        dK = (Matern52.from_theta(t)(X) - k(X)) / h
        assert traces[j] == pytest.approx(float((W * dK).sum()), rel=1e-4, abs=1e-6)


def test_cross_gradient_factor_matches_finite_differences():
    rng = np.random.default_rng(2)
    X, P = rng.random((6, 2)), rng.random((3, 2))
    k = Matern52(np.array([0.4, 0.9]), 2.0)
    K, G = k.cross_with_grad(X, P)
    h = 1e-7
    for j in range(2):
        Ph = P.copy()
        Ph[:, j] += h
        fd = (k(X, Ph) - K) / h
        analytic = G * (P[None, :, j] - X[:, j, None]) / k.lengthscales[j] ** 2
        assert np.allclose(fd, analytic, atol=1e-5)


@pytest.mark.parametrize(
    ("ls", "sv"), [([0.0, 1.0], 1.0), ([np.nan, 1.0], 1.0), ([1.0, 1.0], -1.0), ([], 1.0)]
)
def test_bad_parameters_raise(ls, sv):
    with pytest.raises(ValueError):
        Matern52(np.array(ls), sv)


def test_wrong_input_width_raises():
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        Matern52(np.ones(2), 1.0)(np.ones((3, 3)))
