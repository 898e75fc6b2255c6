"""GaussianProcess: exact posterior vs scikit-learn, MAP fit, fantasies, jitter and the fallback."""

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import approx_fprime
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

from optimizer import GaussianProcess, GpFitSettings, GpHyperparameters
from optimizer.gp import JITTER_LEVELS, _log_marginal_likelihood, _neg_log_posterior, cholesky_with_jitter

H = GpHyperparameters((0.3, 0.5, 1.2), 1.5, 0.01)


def _data(n=40, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.random((n, d))
    y = 3.0 * np.sin(6 * X[:, 0]) + X[:, 1] ** 2 + 10.0 + 0.05 * rng.standard_normal(n)
    return X, y, rng


def _sklearn(gp: GaussianProcess, X, y):
    h = gp.hyperparameters
    kernel = ConstantKernel(h.signal_variance, "fixed") * Matern(
        list(h.lengthscales), "fixed", nu=2.5
    ) + WhiteKernel(h.noise_variance, "fixed")
    return GaussianProcessRegressor(kernel, alpha=gp.jitter_, optimizer=None, normalize_y=True).fit(X, y)


def test_posterior_equals_sklearn_with_fixed_hyperparameters():
    X, y, rng = _data()
    gp = GaussianProcess(H).fit(X, y, optimize=False)
    sk = _sklearn(gp, X, y)
    Xq = rng.random((60, 3))
    mean, std = gp.predict(Xq)
    sk_mean, sk_std = sk.predict(Xq, return_std=True)
    # sklearn's std includes the WhiteKernel noise; ours is latent.
    sk_latent = np.sqrt(sk_std**2 - H.noise_variance * gp.y_std_**2)
    assert np.allclose(mean, sk_mean, atol=1e-6)
    assert np.allclose(std, sk_latent, atol=1e-6)
    assert gp.log_marginal_likelihood() == pytest.approx(sk.log_marginal_likelihood_value_, abs=1e-6)
    assert np.allclose(gp.predict_mean(Xq), mean)


def test_standardisation_uses_real_data_statistics():
    X, y, _ = _data()
    gp = GaussianProcess(H).fit(X, y, optimize=False)
    assert gp.y_mean_ == pytest.approx(y.mean()) and gp.y_std_ == pytest.approx(y.std())
    flat = GaussianProcess(H).fit(X, np.full(len(y), 4.0), optimize=False)
    assert flat.y_std_ == 1e-6
    assert np.allclose(flat.predict(X[:3])[0], 4.0)


def test_log_marginal_likelihood_and_posterior_gradients():
    X, y, _ = _data(n=25)
    z = (y - y.mean()) / y.std()
    theta = H.theta
    _, g = _log_marginal_likelihood(theta, X, z, grad=True)
    fd = approx_fprime(theta, lambda t: _log_marginal_likelihood(t, X, z)[0], 1e-6)
    assert np.allclose(g, fd, rtol=1e-4, atol=1e-4)
    s = GpFitSettings()
    _, g_post = _neg_log_posterior(theta, X, z, s)
    fd_post = approx_fprime(theta, lambda t: _neg_log_posterior(t, X, z, s)[0], 1e-6)
    assert np.allclose(g_post, fd_post, rtol=1e-4, atol=1e-4)


def test_map_fit_stays_in_bounds_finds_relevant_dimensions_and_beats_its_start():
    rng = np.random.default_rng(3)
    X = rng.random((60, 4))
    y = np.sin(4 * X[:, 0]) + 0.01 * rng.standard_normal(60)  # only x0 matters
    start = GpHyperparameters((0.5,) * 4, 1.0, 0.01)
    gp = GaussianProcess(start).fit(X, y, rng=rng)
    h, s = gp.hyperparameters, gp.settings
    assert all(s.lengthscale_bounds[0] <= v <= s.lengthscale_bounds[1] for v in h.lengthscales)
    assert s.noise_variance_bounds[0] <= h.noise_variance <= s.noise_variance_bounds[1]
    assert s.signal_variance_bounds[0] <= h.signal_variance <= s.signal_variance_bounds[1]
    assert h.lengthscales[0] < min(h.lengthscales[1:])
    assert gp.fit_info_["n_starts"] == 5 and gp.fit_info_["n_fit"] == 60
    z = (y - y.mean()) / y.std()
    assert gp.fit_info_["neg_log_posterior"] <= _neg_log_posterior(start.theta, X, z, s)[0]
    assert np.sqrt(np.mean((gp.predict(X)[0] - y) ** 2)) < 0.05


def test_fit_without_rng_runs_only_the_warm_start_and_is_deterministic():
    X, y, _ = _data()
    a = GaussianProcess().fit(X, y)
    b = GaussianProcess().fit(X, y)
    assert a.fit_info_["n_starts"] == 1 and a.hyperparameters == b.hyperparameters


def test_fit_subset_limits_the_map_but_not_the_posterior():
    X, y, rng = _data(n=50)
    gp = GaussianProcess().fit(X, y, rng=rng, fit_subset=np.arange(20))
    assert gp.fit_info_["n_fit"] == 20 and gp.n_train == 50
    mask = np.zeros(50, dtype=bool)
    mask[::2] = True
    assert GaussianProcess().fit(X, y, fit_subset=mask).fit_info_["n_fit"] == 25
    with pytest.raises(ValueError, match="fit_subset"):
        GaussianProcess().fit(X, y, fit_subset=np.array([0, 99]))


def _reference_posterior(X, y, Xq, h, y_mean, y_std, jitter):
    """Plain-numpy GP conditioning from scratch, original units."""
    k = h.kernel()
    K = k(X) + (h.noise_variance + jitter) * np.eye(len(X))
    Ks = k(X, Xq)
    mean = y_mean + y_std * Ks.T @ np.linalg.solve(K, (y - y_mean) / y_std)
    var = h.signal_variance - np.einsum("ij,ij->j", Ks, np.linalg.solve(K, Ks))
    return mean, y_std * np.sqrt(np.maximum(var, 0))


def test_condition_on_equals_conditioning_from_scratch():
    X, y, rng = _data(n=30)
    gp = GaussianProcess(H).fit(X, y, optimize=False)
    X_new, y_new = rng.random((4, 3)), rng.normal(10, 1, 4)
    fant = gp.condition_on(X_new, y_new)
    X_all, y_all = np.vstack([X, X_new]), np.concatenate([y, y_new])
    Xq = rng.random((25, 3))
    ref_mean, ref_std = _reference_posterior(X_all, y_all, Xq, H, gp.y_mean_, gp.y_std_, gp.jitter_)
    mean, std = fant.predict(Xq)
    assert np.allclose(mean, ref_mean, atol=1e-8) and np.allclose(std, ref_std, atol=1e-8)
    # the factor is the Cholesky factor of the full matrix; stats and the original are unchanged
    K = H.kernel()(X_all) + (H.noise_variance + gp.jitter_) * np.eye(34)
    assert np.allclose(fant.L_, scipy.linalg.cholesky(K, lower=True), atol=1e-10)
    assert (fant.y_mean_, fant.y_std_) == (gp.y_mean_, gp.y_std_)
    assert gp.n_train == 30 and fant.n_train == 34 and fant.hyperparameters == gp.hyperparameters


def test_hallucinating_the_mean_keeps_the_mean_and_shrinks_the_std():
    X, y, rng = _data(n=20)
    gp = GaussianProcess(H).fit(X, y, optimize=False)
    x = rng.random((1, 3))
    fant = gp.condition_on(x, gp.predict_mean(x))
    Xq = np.vstack([x, rng.random((30, 3))])
    m0, s0 = gp.predict(Xq)
    m1, s1 = fant.predict(Xq)
    assert np.allclose(m0, m1, atol=1e-9)
    assert np.all(s1 <= s0 + 1e-12) and s1[0] < 0.5 * s0[0]


def test_predict_with_grad_matches_finite_differences():
    X, y, rng = _data(n=30)
    gp = GaussianProcess(H).fit(X, y, optimize=False)
    P = rng.random((6, 3))
    mean, std, dmean, dstd = gp.predict_with_grad(P)
    m0, s0 = gp.predict(P)
    assert np.allclose(mean, m0) and np.allclose(std, s0)
    h = 1e-6
    for j in range(3):
        Ph = P.copy()
        Ph[:, j] += h
        m1, s1 = gp.predict(Ph)
        assert np.allclose(dmean[:, j], (m1 - m0) / h, rtol=1e-3, atol=1e-3)
        assert np.allclose(dstd[:, j], (s1 - s0) / h, rtol=1e-3, atol=1e-3)


def test_cholesky_jitter_escalates_then_gives_up():
    A = np.ones((5, 5)) - 3e-7 * np.eye(5)  # smallest eigenvalue -3e-7: needs ~1e-6 relative jitter
    L, jitter = cholesky_with_jitter(A)
    assert jitter == pytest.approx(1e-6 * np.mean(np.diag(A)))
    assert np.allclose(L @ L.T, A + jitter * np.eye(5))
    _, j0 = cholesky_with_jitter(np.eye(3))
    assert j0 == pytest.approx(JITTER_LEVELS[0])
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        cholesky_with_jitter(np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(np.linalg.LinAlgError, match="non-finite"):
        cholesky_with_jitter(np.array([[1.0, np.nan], [np.nan, 1.0]]))


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_failing_hyperparameters_fall_back_to_the_last_good_ones():
    X, y, _ = _data(n=15)
    # Lengthscales of 1e-300 overflow the scaled distances: the kernel matrix is not finite.
    bad = GpHyperparameters((1e-300,) * 3, 1.0, 0.01)
    with pytest.raises(np.linalg.LinAlgError):
        GaussianProcess(bad).fit(X, y, optimize=False)  # no good hyperparameters to fall back on
    gp = GaussianProcess(H).fit(X, y, optimize=False)
    gp.set_hyperparameters(bad).fit(X, y, optimize=False)
    assert gp.fit_info_["fallback"] is True and gp.hyperparameters == H
    assert np.all(np.isfinite(gp.predict(X)[1]))


def test_bad_inputs_raise_clear_errors():
    X, y, _ = _data(n=10)
    gp = GaussianProcess()
    with pytest.raises(RuntimeError, match="not fitted"):
        gp.predict(X)
    with pytest.raises(ValueError, match="optimize=False"):
        gp.fit(X, y, optimize=False)
    y_nan = y.copy()
    y_nan[3] = np.nan
    with pytest.raises(ValueError, match="index 3"):
        gp.fit(X, y_nan)
    with pytest.raises(ValueError, match="y must have shape"):
        gp.fit(X, y[:-1])
    with pytest.raises(ValueError, match="X contains"):
        gp.fit(np.where(X > 0.9, np.inf, X), y)
    with pytest.raises(ValueError, match="lengthscales but X has"):
        GaussianProcess(GpHyperparameters((1.0, 1.0), 1.0, 0.1)).fit(X, y, optimize=False)
    gp.fit(X, y)
    with pytest.raises(ValueError, match=r"shape \(m, 3\)"):
        gp.predict(np.ones((2, 4)))
    with pytest.raises(ValueError, match="Generator"):
        gp.fit(X, y, rng=1)


def test_hyperparameters_round_trip_and_validate():
    assert GpHyperparameters.from_dict(H.to_dict()) == H
    assert np.allclose(GpHyperparameters.from_theta(H.theta).theta, H.theta)
    with pytest.raises(ValueError, match="lengthscales"):
        GpHyperparameters((0.0,), 1.0, 0.1)
    with pytest.raises(ValueError, match="noise_variance"):
        GpHyperparameters((1.0,), 1.0, -0.1)
    with pytest.raises(ValueError, match="keys"):
        GpHyperparameters.from_dict({"lengthscales": [1.0]})
