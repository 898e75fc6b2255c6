"""CrossFidelityGP: brute-force reference, learned correlation, degradation to physical-only, errors."""

import json
import math

import numpy as np
import pytest
from scipy.optimize import approx_fprime
from scipy.stats import multivariate_normal

from optimizer import GaussianProcess, GpHyperparameters
from optimizer.fidelity import (
    PHYSICAL,
    SIMULATED,
    CrossFidelityGP,
    CrossFidelityHyperparameters,
    _log_marginal_likelihood,
    _neg_log_posterior,
)
from optimizer.settings import GpFitSettings

H = CrossFidelityHyperparameters(
    sim_lengthscales=(0.3, 0.7),
    residual_lengthscales=(0.5, 0.2),
    sim_signal_variance=1.3,
    physical_signal_variance=0.8,
    correlation=0.6,
    sim_noise_variance=0.02,
    physical_noise_variance=0.05,
)
SEEDS = (0, 1, 2)


def _sim(X):
    return np.sin(6.0 * X[:, 0]) + 2.0 * (X[:, 1] - 0.5) ** 2 + 0.5 * np.cos(4.0 * X[:, 1])


def _unrelated(X):
    """A physical reward with nothing in common with :func:`_sim` (other shape, other dimension)."""
    return np.cos(7.0 * X[:, 1] + 1.0) - 1.5 * (X[:, 0] - 0.4) ** 2


def _campaign(seed, n_sim=40, n_phys=6, physical=None):
    """Simulated trials of ``_sim`` and physical ones of ``physical`` (default 0.5 sim + 3)."""
    physical = physical or (lambda X: 0.5 * _sim(X) + 3.0)
    rng = np.random.default_rng(seed)
    X0, X1, Xq = rng.random((n_sim, 2)), rng.random((n_phys, 2)), rng.random((400, 2))
    y0 = _sim(X0) + 0.01 * rng.standard_normal(n_sim)
    y1 = physical(X1) + 0.01 * rng.standard_normal(n_phys)
    X = np.vstack([X0, X1])
    s = np.r_[np.zeros(n_sim, dtype=int), np.ones(n_phys, dtype=int)]
    return X, s, np.r_[y0, y1], X1, y1, Xq, physical(Xq)


# -- (1) the model against a brute-force reference ------------------------------------------------------------
def _matern(x, xp, ls):
    r = math.sqrt(sum(((a - b) / scale) ** 2 for a, b, scale in zip(x, xp, ls)))
    return (1.0 + math.sqrt(5.0) * r + 5.0 / 3.0 * r * r) * math.exp(-math.sqrt(5.0) * r)


def _k(x, t, xp, tp, h):
    """The covariance written out case by case (physical = a sim + residual, corr(sim, phys) = rho)."""
    m0 = _matern(x, xp, h.sim_lengthscales)
    v0, v1, rho = h.sim_signal_variance, h.physical_signal_variance, h.correlation
    if t == 0 and tp == 0:
        return v0 * m0
    if t != tp:
        return rho * math.sqrt(v0 * v1) * m0
    return v1 * (rho**2 * m0 + (1.0 - rho**2) * _matern(x, xp, h.residual_lengthscales))


def _brute_force(X, s, y, Xq, t, h, jitter):
    n, m = len(X), len(Xq)
    mu = {f: y[s == f].mean() for f in (0, 1)}
    sd = {f: y[s == f].std() for f in (0, 1)}
    z = np.array([(y[i] - mu[s[i]]) / sd[s[i]] for i in range(n)])
    noise = (h.sim_noise_variance, h.physical_noise_variance)
    K = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            K[i, j] = _k(X[i], s[i], X[j], s[j], h) + (noise[s[i]] + jitter) * (i == j)
    ks = np.array([[_k(X[i], s[i], Xq[a], t, h) for a in range(m)] for i in range(n)])
    prior = h.sim_signal_variance if t == 0 else h.physical_signal_variance
    mean = mu[t] + sd[t] * ks.T @ np.linalg.solve(K, z)
    var = np.array([prior - ks[:, a] @ np.linalg.solve(K, ks[:, a]) for a in range(m)])
    lml = multivariate_normal(mean=np.zeros(n), cov=K).logpdf(z)
    return mean, sd[t] * np.sqrt(var), lml


def test_posterior_and_likelihood_equal_a_brute_force_reference():
    rng = np.random.default_rng(3)
    X = rng.random((18, 2))
    s = np.array([0, 1] * 9)
    y = np.where(s == 0, _sim(X), 40.0 * _sim(X) - 7.0) + 0.1 * rng.standard_normal(18)
    Xq = rng.random((7, 2))
    gp = CrossFidelityGP(H).fit(X, s, y, optimize=False)
    for t in (PHYSICAL, SIMULATED):
        ref_mean, ref_std, ref_lml = _brute_force(X, s, y, Xq, t, H, gp.jitter_)
        mean, std = gp.predict(Xq, fidelity=t)
        np.testing.assert_allclose(mean, ref_mean, rtol=1e-8)
        np.testing.assert_allclose(std, ref_std, rtol=1e-8)
        np.testing.assert_allclose(gp.predict_mean(Xq, fidelity=t), ref_mean, rtol=1e-8)
    assert gp.log_marginal_likelihood() == pytest.approx(ref_lml, rel=1e-8)
    np.testing.assert_allclose(gp.predict(Xq)[0], gp.predict(Xq, fidelity=PHYSICAL)[0])


def test_posterior_draws_have_the_posterior_mean_and_covariance():
    rng = np.random.default_rng(4)
    X = rng.random((14, 2))
    s = np.array([0, 1] * 7)
    y = np.where(s == 0, _sim(X), 3.0 * _sim(X) + 1.0)
    gp = CrossFidelityGP(H).fit(X, s, y, optimize=False)
    Xq = np.array([[0.5, 0.5], [0.52, 0.5], [0.9, 0.1]])
    draws = gp.sample_posterior(Xq, np.random.default_rng(0), n_samples=20000)
    assert draws.shape == (20000, 3)
    mean, std = gp.predict(Xq)
    # 20000 draws: the sample mean is within 5 standard errors, the sample std within 3 %.
    assert np.all(np.abs(draws.mean(axis=0) - mean) < 5.0 * std / math.sqrt(20000))
    np.testing.assert_allclose(draws.std(axis=0), std, rtol=0.03)
    # neighbouring points are drawn jointly (strongly correlated), the far one is not tied to them
    c = np.corrcoef(draws.T)
    assert c[0, 1] > 0.9 and abs(c[0, 2]) < 0.5


def test_gradient_of_the_objective_matches_finite_differences():
    rng = np.random.default_rng(5)
    X, z = rng.random((25, 2)), rng.standard_normal(25)
    for s in (np.array([0, 1, 1, 0, 1] * 5), np.zeros(25, dtype=int), np.ones(25, dtype=int)):
        _, g = _log_marginal_likelihood(H.theta, X, s, z, grad=True)
        fd = approx_fprime(H.theta, lambda t, s=s: _log_marginal_likelihood(t, X, s, z)[0], 1e-6)
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-3)
        _, g = _neg_log_posterior(H.theta, X, s, z, GpFitSettings(), 2.0)
        fd = approx_fprime(
            H.theta, lambda t, s=s: _neg_log_posterior(t, X, s, z, GpFitSettings(), 2.0)[0], 1e-6
        )
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-3)


# -- (2) the learned correlation --------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_correlation_is_high_when_physical_follows_simulation_and_near_zero_when_not(seed):
    X, s, y, *_ = _campaign(seed)
    related = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1))
    assert related.correlation > 0.8  # measured 0.977-0.998
    X, s, y, *_ = _campaign(seed, physical=lambda X: -2.0 * _sim(X) + 1.0)
    inverted = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1))
    assert inverted.correlation < -0.8  # measured -0.980 to -0.997
    X, s, y, *_ = _campaign(seed, n_phys=25, physical=lambda X: 2.0 * _unrelated(X) + 5.0)
    unrelated = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1))
    assert abs(unrelated.correlation) < 0.2  # measured |rho| 0.015-0.026


# -- (3) degradation to physical-only -------------------------------------------------------------------------
def test_at_zero_correlation_the_physical_posterior_is_exactly_the_physical_only_gp():
    X, s, y, X1, y1, Xq, _ = _campaign(0, n_phys=12)
    phys = GpHyperparameters((0.4, 0.25), 1.1, 0.03)
    h = CrossFidelityHyperparameters(
        (0.3, 0.7), phys.lengthscales, 1.3, phys.signal_variance, 0.0, 0.02, 0.03
    )
    cf = CrossFidelityGP(h).fit(X, s, y, optimize=False)
    gp = GaussianProcess(phys).fit(X1, y1, optimize=False)
    np.testing.assert_allclose(cf.predict(Xq)[0], gp.predict(Xq)[0], rtol=1e-7)
    np.testing.assert_allclose(cf.predict(Xq)[1], gp.predict(Xq)[1], rtol=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
def test_unrelated_simulation_degrades_gracefully_to_the_physical_only_gp(seed):
    X, s, y, X1, y1, Xq, truth = _campaign(seed, n_phys=25, physical=lambda X: 2.0 * _unrelated(X) + 5.0)
    cf = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1))
    gp = GaussianProcess().fit(X1, y1, rng=np.random.default_rng(1))
    (mc, sc), (mg, sg) = cf.predict(Xq), gp.predict(Xq)
    scale = y1.std()
    # measured (seeds 0-2): max |mean diff| 0.023-0.060 std(y1), max |std diff| 0.001-0.004 std(y1)
    assert np.max(np.abs(mc - mg)) < 0.12 * scale
    assert np.max(np.abs(sc - sg)) < 0.02 * scale
    rmse_cf, rmse_gp = (float(np.sqrt(np.mean((m - truth) ** 2))) for m in (mc, mg))
    assert rmse_cf < 1.25 * rmse_gp  # measured ratios 1.04-1.10


# -- (4) better than physical-only on related data ---------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_few_physical_points_are_predicted_far_better_with_the_simulation(seed):
    X, s, y, X1, y1, Xq, truth = _campaign(seed, n_phys=6)
    cf = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1))
    gp = GaussianProcess().fit(X1, y1, rng=np.random.default_rng(1))
    rmse_cf = float(np.sqrt(np.mean((cf.predict(Xq)[0] - truth) ** 2)))
    rmse_gp = float(np.sqrt(np.mean((gp.predict(Xq)[0] - truth) ** 2)))
    assert rmse_cf < 0.4 * rmse_gp  # measured ratios 0.076-0.181 (RMSE 0.016-0.063 vs 0.21-0.35)
    # the simulated fidelity is still predicted in simulated units
    sim_rmse = float(np.sqrt(np.mean((cf.predict(Xq, fidelity=SIMULATED)[0] - _sim(Xq)) ** 2)))
    assert sim_rmse < 0.05


# -- (5) bad input -----------------------------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors():
    X, s, y, *_ = _campaign(0, n_sim=8, n_phys=4)
    gp = CrossFidelityGP()
    with pytest.raises(RuntimeError, match="not fitted"):
        gp.predict(X)
    with pytest.raises(RuntimeError, match="no hyperparameters"):
        _ = gp.correlation
    for bad, where in ((2, 3), (-1, 0), (0.5, 11)):
        s_bad = s.astype(float)
        s_bad[where] = bad
        with pytest.raises(ValueError, match=f"0 \\(simulated\\) or 1 \\(physical\\).*index {where}"):
            gp.fit(X, s_bad, y)
    with pytest.raises(ValueError, match=r"s must have shape \(12,\)"):
        gp.fit(X, s[:-1], y)
    with pytest.raises(ValueError, match=r"y must have shape \(12,\)"):
        gp.fit(X, s, y[:-1])
    y_bad = y.copy()
    y_bad[5] = np.inf
    with pytest.raises(ValueError, match=r"non-finite value.*index 5"):
        gp.fit(X, s, y_bad)
    with pytest.raises(ValueError, match="X contains"):
        gp.fit(np.where(X > 0.9, np.nan, X), s, y)
    with pytest.raises(ValueError, match="optimize=False"):
        gp.fit(X, s, y, optimize=False)
    with pytest.raises(ValueError, match="lengthscales but X has 2"):
        CrossFidelityGP(CrossFidelityHyperparameters((1.0,), (1.0,), 1.0, 1.0, 0.0, 0.1, 0.1)).fit(
            X, s, y, optimize=False
        )
    with pytest.raises(ValueError, match="Generator"):
        gp.fit(X, s, y, rng=1)
    gp.fit(X, s, y)
    with pytest.raises(ValueError, match=r"shape \(m, 2\)"):
        gp.predict(np.ones((3, 4)))
    with pytest.raises(ValueError, match="fidelity must be 0"):
        gp.predict(X, fidelity=2)
    with pytest.raises(ValueError, match="correlation_prior"):
        CrossFidelityGP(correlation_prior=0.5)


# -- (6) hyperparameters ---------------------------------------------------------------------------------------
def test_hyperparameters_round_trip_through_json_and_validate():
    assert CrossFidelityHyperparameters.from_dict(json.loads(json.dumps(H.to_dict()))) == H
    np.testing.assert_allclose(CrossFidelityHyperparameters.from_theta(H.theta).theta, H.theta)
    X, s, y, *_ = _campaign(0)
    fitted = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(0)).hyperparameters
    assert fitted is not None
    assert CrossFidelityHyperparameters.from_dict(json.loads(json.dumps(fitted.to_dict()))) == fitted
    with pytest.raises(ValueError, match="correlation"):
        CrossFidelityHyperparameters((1.0,), (1.0,), 1.0, 1.0, 1.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="physical_noise_variance"):
        CrossFidelityHyperparameters((1.0,), (1.0,), 1.0, 1.0, 0.0, 0.1, -0.1)
    with pytest.raises(ValueError, match="same length"):
        CrossFidelityHyperparameters((1.0,), (1.0, 2.0), 1.0, 1.0, 0.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="keys must be"):
        CrossFidelityHyperparameters.from_dict({"correlation": 0.1})


# -- (7) one fidelity missing -----------------------------------------------------------------------------------
def test_without_physical_points_the_physical_prediction_is_the_prior_on_the_simulated_scale():
    rng = np.random.default_rng(6)
    X0, Xq = rng.random((30, 2)), rng.random((50, 2))
    y0 = 10.0 * _sim(X0) + 1.0
    cf = CrossFidelityGP().fit(X0, np.zeros(30, dtype=int), y0, rng=np.random.default_rng(1))
    h = cf.hyperparameters
    assert h is not None
    # nothing informs rho or v_1: the fit sets rho = 0 (the prior's mode) and v_1 = v_0, so the physical
    # posterior is the prior of the simulated reward: constant, the simulated mean and prior spread
    assert cf.correlation == 0.0 and h.physical_signal_variance == h.sim_signal_variance
    mean, std = cf.predict(Xq)
    np.testing.assert_allclose(mean, y0.mean(), rtol=1e-12)
    np.testing.assert_allclose(std, y0.std() * math.sqrt(h.sim_signal_variance), rtol=1e-12)
    assert np.all(np.isfinite(cf.sample_posterior(Xq, np.random.default_rng(0), 2)))
    # the simulated fidelity is the plain GP of the simulated points
    gp = GaussianProcess().fit(X0, y0, rng=np.random.default_rng(1))
    assert np.max(np.abs(cf.predict(Xq, fidelity=SIMULATED)[0] - gp.predict(Xq)[0])) < 0.01 * y0.std()


def test_without_simulated_points_the_model_is_the_physical_only_gp():
    rng = np.random.default_rng(7)
    X1, Xq = rng.random((20, 2)), rng.random((50, 2))
    y1 = 0.3 * _unrelated(X1) - 2.0
    cf = CrossFidelityGP().fit(X1, np.ones(20, dtype=int), y1, rng=np.random.default_rng(1))
    gp = GaussianProcess().fit(X1, y1, rng=np.random.default_rng(1))
    assert np.max(np.abs(cf.predict(Xq)[0] - gp.predict(Xq)[0])) < 0.02 * y1.std()
    assert np.all(np.isfinite(cf.predict(Xq, fidelity=SIMULATED)[1]))


def test_one_physical_point_is_centred_on_its_value_with_the_simulated_spread():
    X, s, y, *_ = _campaign(0, n_phys=1)
    cf = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1))
    assert cf.y_mean_[PHYSICAL] == y[-1] and cf.y_std_[PHYSICAL] == pytest.approx(y[:-1].std())
    mean, std = cf.predict(np.random.default_rng(0).random((20, 2)))
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)


# -- (8) what the controller search needs: gradients, conditioning, a fit subset, the physical view ----------
def test_predict_with_grad_matches_predict_and_finite_differences():
    X, s, y, *_ = _campaign(0, n_sim=20, n_phys=8)
    gp = CrossFidelityGP(H).fit(X, s, y, optimize=False)
    P = np.random.default_rng(8).random((5, 2))
    for t in (PHYSICAL, SIMULATED):
        mean, std, dmean, dstd = gp.predict_with_grad(P, fidelity=t)
        ref_mean, ref_std = gp.predict(P, fidelity=t)
        np.testing.assert_allclose(mean, ref_mean, rtol=1e-10)
        np.testing.assert_allclose(std, ref_std, rtol=1e-10)
        for a in range(P.shape[0]):
            fd_m = approx_fprime(P[a], lambda p, t=t: gp.predict(p[None, :], fidelity=t)[0][0], 1e-7)
            fd_s = approx_fprime(P[a], lambda p, t=t: gp.predict(p[None, :], fidelity=t)[1][0], 1e-7)
            np.testing.assert_allclose(dmean[a], fd_m, rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(dstd[a], fd_s, rtol=1e-4, atol=1e-5)


def test_condition_on_extends_the_factor_and_keeps_the_standardisation():
    X, s, y, *_ = _campaign(1, n_sim=15, n_phys=5)
    gp = CrossFidelityGP(H).fit(X, s, y, optimize=False)
    rng = np.random.default_rng(9)
    X_new, s_new = rng.random((3, 2)), np.array([1, 0, 1])
    y_new = np.where(s_new == 0, _sim(X_new), 0.5 * _sim(X_new) + 3.0)
    out = gp.condition_on(X_new, y_new, fidelity=s_new)
    assert out is not gp and gp.n_train == 20 and out.n_train == 23
    np.testing.assert_array_equal(out.y_mean_, gp.y_mean_)
    X_all, s_all = np.vstack([X, X_new]), np.r_[s, s_new]
    ref = CrossFidelityGP(H).fit(X_all, s_all, np.r_[y, y_new], optimize=False)
    # same kernel matrix; the posterior equals a direct solve with the old standardisation
    np.testing.assert_allclose(
        out.L_ @ out.L_.T, ref.L_ @ ref.L_.T - ref.jitter_ * np.eye(23) + gp.jitter_ * np.eye(23)
    )
    z = (np.r_[y, y_new] - gp.y_mean_[s_all]) / gp.y_std_[s_all]
    np.testing.assert_allclose(out.alpha_, np.linalg.solve(out.L_ @ out.L_.T, z), rtol=1e-7)
    one = gp.condition_on(X_new[0], y_new[:1])  # a (d,) point, physical by default
    assert one.s_train_[-1] == PHYSICAL and one.fit_info_["conditioned"] == 1
    with pytest.raises(ValueError, match="0 \\(simulated\\) or 1 \\(physical\\)"):
        gp.condition_on(X_new, y_new, fidelity=2)


def test_fit_subset_limits_what_the_map_sees_but_not_the_posterior():
    X, s, y, *_ = _campaign(2, n_sim=30, n_phys=6)
    full = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1))
    same = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1), fit_subset=np.arange(36))
    assert same.hyperparameters == full.hyperparameters and same.fit_info_["n_fit"] == 36
    sub = np.r_[np.arange(10), np.arange(30, 36)]
    part = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1), fit_subset=sub)
    assert part.fit_info_["n_fit"] == 16 and part.n_train == 36
    assert part.hyperparameters != full.hyperparameters
    only_sim = CrossFidelityGP().fit(X, s, y, rng=np.random.default_rng(1), fit_subset=np.arange(30))
    assert only_sim.correlation == 0.0  # no physical point in the MAP: rho is pinned
    with pytest.raises(ValueError, match="fit_subset"):
        CrossFidelityGP().fit(X, s, y, fit_subset=np.array([0, 99]))


def test_physical_view_and_fidelity_codes():
    from optimizer import GaussianProcess, PhysicalPosterior, fidelity_codes

    X, s, y, X1, y1, Xq, _ = _campaign(0, n_phys=12)
    h = CrossFidelityHyperparameters((0.3, 0.7), (0.4, 0.25), 1.3, 1.1, 0.0, 0.02, 0.03)
    view = PhysicalPosterior(CrossFidelityGP(h).fit(X, s, y, optimize=False))
    gp = GaussianProcess(GpHyperparameters((0.4, 0.25), 1.1, 0.03)).fit(X1, y1, optimize=False)
    # at rho = 0 the view is the physical-only GP: data, scale, marginal, predictions
    np.testing.assert_array_equal(view.X_train_, X1)
    assert view.n_train == 12 and view.y_mean_ == gp.y_mean_ and view.y_std_ == gp.y_std_
    assert view.hyperparameters == gp.hyperparameters and view.X_simulated_.shape == (40, 2)
    np.testing.assert_allclose(view.predict_mean(Xq), gp.predict_mean(Xq), rtol=1e-7)
    np.testing.assert_allclose(
        view.predict_with_grad(Xq)[2], gp.predict_with_grad(Xq)[2], rtol=1e-6, atol=1e-7
    )
    assert view.sample_posterior(Xq[:5], np.random.default_rng(0), 3).shape == (3, 5)
    marg = CrossFidelityHyperparameters((0.1, 1.0), (1.0, 0.1), 1.0, 2.0, 0.6, 0.0, 0.1).physical_marginal()
    np.testing.assert_allclose(marg.lengthscales, [0.1**0.36, 0.1**0.64])
    assert marg.signal_variance == 2.0 and marg.noise_variance == 0.1
    np.testing.assert_array_equal(fidelity_codes("simulated", 3), [SIMULATED] * 3)
    np.testing.assert_array_equal(fidelity_codes(["physical", 0, np.int64(1)], 3), [1, 0, 1])
    np.testing.assert_array_equal(fidelity_codes(np.array([1, 0]), 2), [1, 0])
    with pytest.raises(ValueError, match="model must be a CrossFidelityGP"):
        PhysicalPosterior(gp)
