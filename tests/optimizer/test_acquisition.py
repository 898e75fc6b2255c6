"""GP-UCB: the beta schedules (the numbers of docs/algorithm.md §5) and the acquisition's gradient."""

import math

import numpy as np
import pytest

from optimizer import GaussianProcess, GpHyperparameters, UcbSettings, beta, ucb
from optimizer.acquisition import PAPER_NU, UcbAcquisition


def test_brochu_schedule_reproduces_the_spec_numbers():
    # docs/algorithm.md §5: d = 3, t = 10 gives tau = 23.1, sqrt(beta) = 1.5 at nu = 0.1;
    # d = 8, t = 50 gives tau = 53.9, sqrt(beta) = 2.3 at nu = 0.1.
    tau = beta(10, 3, UcbSettings(nu=1.0))
    assert tau == pytest.approx(23.1, abs=0.05)
    assert math.sqrt(beta(10, 3, UcbSettings())) == pytest.approx(1.52, abs=0.01)
    assert beta(50, 8, UcbSettings(nu=1.0)) == pytest.approx(53.9, abs=0.05)
    assert math.sqrt(beta(50, 8, UcbSettings())) == pytest.approx(2.32, abs=0.01)
    assert beta(51, 8, UcbSettings()) > beta(50, 8, UcbSettings())


def test_constant_and_paper_compat_schedules():
    assert beta(7, 3, UcbSettings(beta_schedule="constant", sqrt_beta=2.0)) == pytest.approx(4.0)
    paper = UcbSettings(nu=0.5, beta_schedule="constant", paper_compat=True)  # nu and schedule ignored
    assert beta(50, 8, paper) == pytest.approx(PAPER_NU * beta(50, 8, UcbSettings(nu=1.0)))
    assert math.sqrt(beta(50, 8, paper)) == pytest.approx(0.73, abs=0.01)  # paper_compat, §5


def test_ucb_multiplies_std_or_variance():
    mean, std = np.array([1.0, 2.0]), np.array([0.5, 2.0])
    assert np.allclose(ucb(mean, std, 4.0), [2.0, 6.0])
    assert np.allclose(ucb(mean, std, 4.0, variance=True), [1.5, 10.0])


@pytest.mark.parametrize(("t", "d"), [(0, 3), (3, 0), (1.5, 3), (True, 3)])
def test_beta_rejects_bad_counts(t, d):
    with pytest.raises(ValueError, match="integer >= 1"):
        beta(t, d, UcbSettings())


def test_ucb_rejects_bad_inputs():
    with pytest.raises(ValueError, match="same shape"):
        ucb(np.zeros(2), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="beta_t"):
        ucb(np.zeros(2), np.zeros(2), -1.0)
    with pytest.raises(ValueError, match="UcbSettings"):
        beta(3, 3, {"nu": 0.1})


@pytest.mark.parametrize("variance", [False, True])
def test_acquisition_gradient_matches_finite_differences(variance):
    rng = np.random.default_rng(0)
    X = rng.random((20, 2))
    gp = GaussianProcess(GpHyperparameters((0.3, 0.4), 1.0, 1e-3)).fit(
        X, 5 * np.sin(5 * X[:, 0]), optimize=False
    )
    acq = UcbAcquisition(gp, 2.5, variance=variance)
    P = rng.random((5, 2))
    v, g = acq.value_and_grad(P)
    assert np.allclose(v, acq(P))
    h = 1e-6
    for j in range(2):
        Ph = P.copy()
        Ph[:, j] += h
        assert np.allclose(g[:, j], (acq(Ph) - v) / h, rtol=1e-3, atol=1e-3)
