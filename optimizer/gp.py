"""Exact Gaussian-process regression with a Matern-5/2 ARD kernel, MAP hyperparameters (docs/algorithm.md §5).

Notation (shapes in brackets):
    n               number of training points; m number of query points; d input dimension
    X   (n, d)      training inputs, **in the unit cube** (callers scale with ``Space.to_unit``)
    y   (n,)        training outputs, original units
    y_mean_, y_std_ mean and (population) std of the real observations, std floored at 1e-6
    z   (n,)        standardised outputs ``(y - y_mean_) / y_std_``
    theta (d + 2,)  ``(log l_1..l_d, log sigma_f^2, log sigma_n^2)``; variances in standardised units
    k               sigma_f^2 Matern-5/2 ARD (``optimizer.kernels.Matern52``)
    K   (n, n)      ``k(X, X) + (sigma_n^2 + jitter_) I = L_ L_^T``
    alpha_ (n,)     ``K^{-1} z``
    mean(x*)        ``y_mean_ + y_std_ * k(x*, X) alpha_``                       (GPML Alg. 2.1, line 4)
    std(x*)         ``y_std_ * sqrt(sigma_f^2 - |L_^{-1} k(X, x*)|^2)``, latent (noise-free)  (line 5-6)

Hyperparameters are the MAP of ``log p(z | theta) + log prior`` (Gamma priors on the lengthscale and
noise *values*), found by L-BFGS-B in log space inside the bounds of ``GpFitSettings``, from a warm start
plus log-uniform random restarts. Cholesky failures are retried with a jitter of 1e-8 x mean(diag K),
escalated x10 up to 1e-4 x mean(diag K); if the chosen hyperparameters still fail, the last good ones
are used.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg
from scipy.optimize import minimize

from optimizer.kernels import Matern52
from optimizer.settings import GpFitSettings
from optimizer.types import FloatArray

#: Floor of the output standard deviation used for standardisation.
Y_STD_FLOOR = 1e-6
#: Jitter levels, relative to mean(diag K): 1e-8, 1e-7, ..., 1e-4.
JITTER_LEVELS = tuple(10.0**k for k in range(-8, -3))
_LOG_2PI = math.log(2.0 * math.pi)
#: Objective value returned where the Cholesky fails inside the hyperparameter search.
_BAD_OBJECTIVE = 1e25


@dataclass(frozen=True)
class GpHyperparameters:
    """Kernel and noise hyperparameters, in unit-cube input and standardised output units.

    Attributes:
        lengthscales: ``(d,)`` ARD lengthscales.
        signal_variance: ``sigma_f^2``.
        noise_variance: ``sigma_n^2`` (may be 0 when set by hand; the fit keeps it inside its bounds).
    """

    lengthscales: tuple[float, ...]
    signal_variance: float
    noise_variance: float

    def __post_init__(self) -> None:
        try:
            ls = tuple(float(v) for v in np.asarray(self.lengthscales, dtype=float).reshape(-1))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"lengthscales must be numbers, got {self.lengthscales!r}") from exc
        if not ls or not all(math.isfinite(v) and v > 0 for v in ls):
            raise ValueError(f"lengthscales must be a non-empty sequence of finite values > 0, got {ls}")
        sv, nv = float(self.signal_variance), float(self.noise_variance)
        if not (math.isfinite(sv) and sv > 0):
            raise ValueError(f"signal_variance must be finite and > 0, got {self.signal_variance!r}")
        if not (math.isfinite(nv) and nv >= 0):
            raise ValueError(f"noise_variance must be finite and >= 0, got {self.noise_variance!r}")
        object.__setattr__(self, "lengthscales", ls)
        object.__setattr__(self, "signal_variance", sv)
        object.__setattr__(self, "noise_variance", nv)

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return len(self.lengthscales)

    @property
    def theta(self) -> FloatArray:
        """``(d + 2,)`` log parameters (noise variance floored at 1e-300 before the log)."""
        return np.log(
            np.array(
                [*self.lengthscales, self.signal_variance, max(self.noise_variance, 1e-300)], dtype=float
            )
        )

    @classmethod
    def from_theta(cls, theta: FloatArray) -> GpHyperparameters:
        """Inverse of :attr:`theta`."""
        v = np.exp(np.asarray(theta, dtype=float))
        return cls(tuple(v[:-2]), float(v[-2]), float(v[-1]))

    def kernel(self) -> Matern52:
        """The kernel these hyperparameters define."""
        return Matern52(np.array(self.lengthscales), self.signal_variance)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping ``{"lengthscales": [...], "signal_variance", "noise_variance"}``."""
        return {
            "lengthscales": list(self.lengthscales),
            "signal_variance": self.signal_variance,
            "noise_variance": self.noise_variance,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GpHyperparameters:
        """Inverse of :meth:`to_dict`; raises ValueError on missing/unknown keys or bad values."""
        if not isinstance(data, Mapping):
            raise ValueError(f"GpHyperparameters.from_dict expects a mapping, got {type(data).__name__}")
        keys = {f.name for f in dataclasses.fields(cls)}
        if set(data) != keys:
            raise ValueError(f"GpHyperparameters keys must be {sorted(keys)}, got {sorted(data)}")
        return cls(tuple(data["lengthscales"]), data["signal_variance"], data["noise_variance"])


def cholesky_with_jitter(K: FloatArray) -> tuple[FloatArray, float]:
    """Lower Cholesky factor of ``K + jitter I``, escalating the jitter on failure.

    Args:
        K: ``(n, n)`` symmetric matrix (modified copies only; ``K`` is left unchanged).

    Returns:
        ``L`` ``(n, n)`` lower-triangular and the absolute jitter that was added.

    Raises:
        numpy.linalg.LinAlgError: if ``K`` is not finite or no jitter level up to 1e-4 x mean(diag K)
            makes it positive definite.
    """
    if not np.all(np.isfinite(K)):
        raise np.linalg.LinAlgError("kernel matrix has non-finite entries")
    scale = float(np.mean(np.diag(K))) if K.size else 1.0
    scale = scale if scale > 0 else 1.0
    for level in JITTER_LEVELS:
        jitter = level * scale
        Kj = K.copy()
        Kj[np.diag_indices_from(Kj)] += jitter
        try:
            L = scipy.linalg.cholesky(Kj, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            continue
        if np.all(np.isfinite(np.diag(L))):
            return L, jitter
    raise np.linalg.LinAlgError(
        f"kernel matrix ({K.shape[0]}x{K.shape[0]}) is not positive definite even with jitter "
        f"{JITTER_LEVELS[-1]:g} x mean(diag K)"
    )


class _Fitted(NamedTuple):
    """What a successful :meth:`GaussianProcess.fit` leaves, none of it ``None``."""

    X: FloatArray
    y: FloatArray
    L: FloatArray
    alpha: FloatArray
    kernel: Matern52
    hyperparameters: GpHyperparameters


class GaussianProcess:
    """GP regression on unit-cube inputs with standardised outputs (see the module Notation).

    Args:
        hyperparameters: Initial hyperparameters (the warm start of :meth:`fit`, or the values used
            by ``fit(..., optimize=False)``); ``None`` for the default start.
        settings: Bounds, priors, restarts and iteration cap of the hyperparameter fit.

    Attributes (after :meth:`fit`):
        X_train_: ``(n, d)`` training inputs (unit cube).
        y_train_: ``(n,)`` training outputs, original units.
        y_mean_, y_std_: Standardisation statistics (floats).
        L_: ``(n, n)`` lower Cholesky factor of ``K``.
        alpha_: ``(n,)`` ``K^{-1} z``.
        jitter_: Absolute jitter added to the diagonal.
        fit_info_: Dict with ``n_fit`` (points the MAP saw), ``n_starts``, ``neg_log_posterior`` and
            ``fallback`` (True when the last good hyperparameters had to be used).
    """

    def __init__(
        self, hyperparameters: GpHyperparameters | None = None, *, settings: GpFitSettings | None = None
    ) -> None:
        if hyperparameters is not None and not isinstance(hyperparameters, GpHyperparameters):
            raise ValueError(
                f"hyperparameters must be GpHyperparameters, got {type(hyperparameters).__name__}"
            )
        if settings is not None and not isinstance(settings, GpFitSettings):
            raise ValueError(f"settings must be GpFitSettings, got {type(settings).__name__}")
        self.settings = settings or GpFitSettings()
        self._hyper = hyperparameters
        self._last_good: GpHyperparameters | None = None
        self.X_train_: FloatArray | None = None
        self.y_train_: FloatArray | None = None
        self.y_mean_ = 0.0
        self.y_std_ = 1.0
        self.L_: FloatArray | None = None
        self.alpha_: FloatArray | None = None
        self.jitter_ = 0.0
        self.fit_info_: dict[str, Any] = {}
        self._kernel: Matern52 | None = None

    # -- state ------------------------------------------------------------------------------------------
    @property
    def hyperparameters(self) -> GpHyperparameters | None:
        """Current hyperparameters (``None`` before a fit unless given)."""
        return self._hyper

    def set_hyperparameters(self, hyperparameters: GpHyperparameters) -> GaussianProcess:
        """Replace the hyperparameters; takes effect at the next :meth:`fit` (e.g. ``optimize=False``).

        Returns:
            ``self``.
        """
        if not isinstance(hyperparameters, GpHyperparameters):
            raise ValueError(
                f"hyperparameters must be GpHyperparameters, got {type(hyperparameters).__name__}"
            )
        self._hyper = hyperparameters
        return self

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has succeeded."""
        return self.L_ is not None

    @property
    def n_train(self) -> int:
        """Number of training points (real and hallucinated), 0 before a fit."""
        return 0 if self.X_train_ is None else int(self.X_train_.shape[0])

    @property
    def dim(self) -> int | None:
        """Input dimension, once known."""
        if self.X_train_ is not None:
            return int(self.X_train_.shape[1])
        return None if self._hyper is None else self._hyper.dim

    # -- fitting ----------------------------------------------------------------------------------------
    def fit(
        self,
        X: FloatArray,
        y: FloatArray,
        *,
        rng: np.random.Generator | None = None,
        optimize: bool = True,
        fit_subset: FloatArray | None = None,
    ) -> GaussianProcess:
        """Standardise ``y``, (optionally) fit the hyperparameters, and factor the kernel matrix.

        Args:
            X: ``(n, d)`` inputs in the unit cube (values slightly outside are accepted; the GP is
                defined everywhere, the bounds only matter to the callers' search).
            y: ``(n,)`` outputs, original units; finite.
            rng: Source of the random restarts; ``None`` runs only the warm start.
            optimize: ``False`` keeps the current hyperparameters (they must be set).
            fit_subset: Integer indices (or a boolean mask) of the points the hyperparameter MAP
                sees; default all. The posterior always conditions on all ``n`` points.

        Returns:
            ``self``.

        Raises:
            ValueError: on bad shapes, non-finite values, ``optimize=False`` without hyperparameters,
                or hyperparameters of the wrong dimension.
            numpy.linalg.LinAlgError: if neither the new nor the last good hyperparameters give a
                positive-definite kernel matrix.
        """
        X, y = _check_xy(X, y)
        n, d = X.shape
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator or None, got {type(rng).__name__}")
        y_mean = float(np.mean(y))
        y_std = max(float(np.std(y)), Y_STD_FLOOR)
        z = (y - y_mean) / y_std
        info: dict[str, Any] = {"n_fit": 0, "n_starts": 0, "neg_log_posterior": None, "fallback": False}
        if optimize:
            idx = _subset_indices(fit_subset, n)
            candidate, value, n_starts = self._map_estimate(X[idx], z[idx], rng)
            info.update(n_fit=int(idx.size), n_starts=n_starts, neg_log_posterior=value)
        else:
            if self._hyper is None:
                raise ValueError(
                    "fit(optimize=False) needs hyperparameters: pass them or call set_hyperparameters"
                )
            candidate = self._hyper
        if candidate.dim != d:
            raise ValueError(f"hyperparameters have {candidate.dim} lengthscales but X has {d} columns")
        try:
            L, jitter = self._factor(X, candidate)
        except np.linalg.LinAlgError:
            if self._last_good is None or self._last_good.dim != d or self._last_good == candidate:
                raise
            candidate = self._last_good
            info["fallback"] = True
            L, jitter = self._factor(X, candidate)
        self._hyper = self._last_good = candidate
        self._kernel = candidate.kernel()
        self.X_train_, self.y_train_ = X, y
        self.y_mean_, self.y_std_ = y_mean, y_std
        self.L_, self.jitter_ = L, jitter
        self.alpha_ = scipy.linalg.cho_solve((L, True), z, check_finite=False)
        self.fit_info_ = info
        return self

    def _factor(self, X: FloatArray, h: GpHyperparameters) -> tuple[FloatArray, float]:
        K = h.kernel()(X)
        K[np.diag_indices_from(K)] += h.noise_variance
        return cholesky_with_jitter(K)

    def _map_estimate(
        self, X: FloatArray, z: FloatArray, rng: np.random.Generator | None
    ) -> tuple[GpHyperparameters, float, int]:
        """Best of the warm start and ``n_restarts`` log-uniform starts, by negative log posterior."""
        d = X.shape[1]
        s = self.settings
        lo = np.log(
            np.array(
                [s.lengthscale_bounds[0]] * d + [s.signal_variance_bounds[0], s.noise_variance_bounds[0]]
            )
        )
        hi = np.log(
            np.array(
                [s.lengthscale_bounds[1]] * d + [s.signal_variance_bounds[1], s.noise_variance_bounds[1]]
            )
        )
        if self._hyper is not None and self._hyper.dim == d:
            warm = np.clip(self._hyper.theta, lo, hi)
        else:
            warm = np.clip(np.log(np.array([0.5] * d + [1.0, 1e-2])), lo, hi)
        starts = [warm]
        if rng is not None:
            starts += [rng.uniform(lo, hi) for _ in range(s.n_restarts)]
        best_theta, best_value = best_of_starts(_neg_log_posterior, (X, z, s), starts, lo, hi, s.maxiter)
        return GpHyperparameters.from_theta(best_theta), best_value, len(starts)

    def log_marginal_likelihood(self, hyperparameters: GpHyperparameters | None = None) -> float:
        """``log p(z | theta)`` of the training data (standardised outputs), without the priors.

        Args:
            hyperparameters: Defaults to the fitted ones.
        """
        fitted = self._fitted()
        h = hyperparameters or fitted.hyperparameters
        z = (fitted.y - self.y_mean_) / self.y_std_
        value, _ = _log_marginal_likelihood(h.theta, fitted.X, z)
        return value

    # -- prediction -------------------------------------------------------------------------------------
    def _fitted(self) -> _Fitted:
        """The fitted state; raises ``RuntimeError`` before a fit."""
        if self.L_ is None:
            raise RuntimeError("GaussianProcess is not fitted: call fit(X, y) first")
        assert self.X_train_ is not None and self.y_train_ is not None and self.alpha_ is not None
        assert self._kernel is not None and self._hyper is not None
        return _Fitted(self.X_train_, self.y_train_, self.L_, self.alpha_, self._kernel, self._hyper)

    def _check_query(self, X: FloatArray) -> tuple[FloatArray, _Fitted]:
        """``X`` as an ``(m, d)`` float array (a ``(d,)`` point becomes one row), and the fitted state."""
        fitted = self._fitted()
        d = fitted.X.shape[1]
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and X.size == d:
            X = X[None, :]
        if X.ndim != 2 or X.shape[1] != d:
            raise ValueError(f"query points must have shape (m, {d}), got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("query points must be finite")
        return X, fitted

    def predict(self, X: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Posterior mean and latent (noise-free) standard deviation, original output units.

        Args:
            X: ``(m, d)`` query points in the unit cube.

        Returns:
            ``mean`` ``(m,)`` and ``std`` ``(m,)``.
        """
        X, f = self._check_query(X)
        Ks = f.kernel(f.X, X)
        mean = self.y_mean_ + self.y_std_ * (Ks.T @ f.alpha)
        V = scipy.linalg.solve_triangular(f.L, Ks, lower=True, check_finite=False)
        var = f.kernel.signal_variance - np.einsum("ij,ij->j", V, V)
        return mean, self.y_std_ * np.sqrt(np.maximum(var, 0.0))

    def predict_with_grad(self, X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Posterior mean and latent std with their gradients in the query points (original units).

        Args:
            X: ``(m, d)`` query points in the unit cube.

        Returns:
            ``mean`` ``(m,)``, ``std`` ``(m,)``, ``dmean`` ``(m, d)``, ``dstd`` ``(m, d)`` (``dstd`` is 0
            where the std vanishes).
        """
        X, f = self._check_query(X)
        Xt, ls2 = f.X, f.kernel.lengthscales**2
        Ks, G = f.kernel.cross_with_grad(Xt, X)
        mean = self.y_mean_ + self.y_std_ * (Ks.T @ f.alpha)
        V = scipy.linalg.solve_triangular(f.L, Ks, lower=True, check_finite=False)
        var = np.maximum(f.kernel.signal_variance - np.einsum("ij,ij->j", V, V), 0.0)
        Wk = scipy.linalg.solve_triangular(f.L, V, lower=True, trans="T", check_finite=False)  # K^-1 k

        def contract(C: FloatArray) -> FloatArray:
            # sum_i C_ia (X_aj - Xt_ij) / l_j^2, for every query a and dimension j: (m, d)
            return (X * C.sum(axis=0)[:, None] - C.T @ Xt) / ls2

        dmean = self.y_std_ * contract(G * f.alpha[:, None])
        dvar = -2.0 * contract(G * Wk)
        sd = np.sqrt(var)
        with np.errstate(divide="ignore", invalid="ignore"):
            dsd = np.where(sd[:, None] > 1e-12, dvar / (2.0 * sd[:, None]), 0.0)
        return mean, self.y_std_ * sd, dmean, self.y_std_ * dsd

    def predict_mean(self, X: FloatArray) -> FloatArray:
        """Posterior mean only, ``(m,)``, original units (skips the O(n^2 m) variance)."""
        X, f = self._check_query(X)
        return self.y_mean_ + self.y_std_ * (f.kernel(f.X, X).T @ f.alpha)

    def sample_posterior(self, X: FloatArray, rng: np.random.Generator, n_samples: int = 1) -> FloatArray:
        """Joint draws of the latent function at ``X`` from the posterior (Thompson sampling).

        Args:
            X: ``(m, d)`` query points in the unit cube (``m`` up to a few thousand: the ``(m, m)``
                posterior covariance is factored).
            rng: Source of the normal draws.
            n_samples: Independent draws.

        Returns:
            ``(n_samples, m)`` function values, original output units.
        """
        X, f = self._check_query(X)
        Ks = f.kernel(f.X, X)
        mean = self.y_mean_ + self.y_std_ * (Ks.T @ f.alpha)
        V = scipy.linalg.solve_triangular(f.L, Ks, lower=True, check_finite=False)
        cov = f.kernel(X) - V.T @ V
        C, _ = cholesky_with_jitter(0.5 * (cov + cov.T))
        draws = rng.standard_normal((X.shape[0], int(n_samples)))
        return (mean[:, None] + self.y_std_ * (C @ draws)).T

    # -- fantasies / incremental data ---------------------------------------------------------------------
    def condition_on(self, X_new: FloatArray, y_new: FloatArray) -> GaussianProcess:
        """A new GP that also conditions on ``(X_new, y_new)``, with the same hyperparameters.

        The Cholesky factor is extended block-wise in O(n^2 m), with no refit; the standardisation
        statistics are unchanged. Used both for hallucinated observations (``y_new = mean``) and to add
        real observations between refits.

        Args:
            X_new: ``(m, d)`` or ``(d,)`` inputs in the unit cube.
            y_new: ``(m,)`` outputs, original units.

        Returns:
            A new fitted :class:`GaussianProcess` (``self`` is unchanged).
        """
        f = self._fitted()
        X_new = np.asarray(X_new, dtype=float)
        if X_new.ndim == 1:
            X_new = X_new[None, :]
        X_new, y_new = _check_xy(X_new, np.atleast_1d(np.asarray(y_new, dtype=float)))
        if X_new.shape[1] != f.X.shape[1]:
            raise ValueError(f"X_new must have {f.X.shape[1]} columns, got {X_new.shape[1]}")
        k = f.kernel
        n, m = self.n_train, X_new.shape[0]
        B = scipy.linalg.solve_triangular(f.L, k(f.X, X_new), lower=True, check_finite=False)
        S = k(X_new) - B.T @ B
        S[np.diag_indices_from(S)] += f.hyperparameters.noise_variance + self.jitter_
        X_all = np.vstack([f.X, X_new])
        y_all = np.concatenate([f.y, y_new])
        try:
            C = scipy.linalg.cholesky(S, lower=True, check_finite=False)
            if not np.all(np.isfinite(np.diag(C))):
                raise np.linalg.LinAlgError("non-finite Schur complement factor")
            L = np.zeros((n + m, n + m))
            L[:n, :n] = f.L
            L[n:, :n] = B.T
            L[n:, n:] = C
            jitter = self.jitter_
        except np.linalg.LinAlgError:
            # The new block is numerically singular (e.g. a repeated point with tiny noise):
            # refactor everything, letting the jitter escalate.
            L, jitter = self._factor(X_all, f.hyperparameters)
        out = GaussianProcess(f.hyperparameters, settings=self.settings)
        out._last_good = self._last_good
        out._kernel = k
        out.X_train_, out.y_train_ = X_all, y_all
        out.y_mean_, out.y_std_ = self.y_mean_, self.y_std_
        out.L_, out.jitter_ = L, jitter
        z = (y_all - self.y_mean_) / self.y_std_
        out.alpha_ = scipy.linalg.cho_solve((L, True), z, check_finite=False)
        out.fit_info_ = {**self.fit_info_, "conditioned": self.fit_info_.get("conditioned", 0) + m}
        return out


# -- the objective ------------------------------------------------------------------------------------------
def best_of_starts(
    fun: Callable[..., tuple[float, FloatArray]],
    args: tuple[Any, ...],
    starts: Sequence[FloatArray],
    lo: FloatArray,
    hi: FloatArray,
    maxiter: int,
) -> tuple[FloatArray, float]:
    """L-BFGS-B from every start inside ``[lo, hi]``; the best end point by objective value.

    Shared by the hyperparameter fits of this module and :mod:`optimizer.fidelity`.

    Args:
        fun: Objective returning ``(value, gradient)``, called as ``fun(theta, *args)``.
        args: Extra arguments of ``fun``.
        starts: Start points (the first is the warm start and the result when no start improves).
        lo, hi: Bounds of every coordinate.
        maxiter: Iteration cap per start.

    Returns:
        The best point (clipped to the bounds) and its value (``inf`` if no start gave a finite one).
    """
    best_theta, best_value = starts[0], math.inf
    for x0 in starts:
        res = minimize(
            fun,
            x0,
            args=args,
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(lo, hi)),
            options={"maxiter": maxiter},
        )
        if np.isfinite(res.fun) and res.fun < best_value:
            best_theta, best_value = np.clip(res.x, lo, hi), float(res.fun)
    return best_theta, best_value


def _log_marginal_likelihood(
    theta: FloatArray, X: FloatArray, z: FloatArray, *, grad: bool = False
) -> tuple[float, FloatArray | None]:
    """``log p(z | theta)`` and optionally its ``(d + 2,)`` gradient in ``theta``.

    Raises:
        numpy.linalg.LinAlgError: if the kernel matrix cannot be factored.
    """
    n = X.shape[0]
    kern = Matern52.from_theta(theta[:-1])
    noise = float(np.exp(theta[-1]))
    Kf, cache = kern.gram(X)
    K = Kf.copy()
    K[np.diag_indices_from(K)] += noise
    L, _ = cholesky_with_jitter(K)
    alpha = scipy.linalg.cho_solve((L, True), z, check_finite=False)
    # GPML Alg. 2.1 line 7: -z.alpha/2 - sum log L_ii - n/2 log 2 pi
    value = -0.5 * float(z @ alpha) - float(np.log(np.diag(L)).sum()) - 0.5 * n * _LOG_2PI
    if not grad:
        return value, None
    K_inv = scipy.linalg.cho_solve((L, True), np.eye(n), check_finite=False)
    W = np.outer(alpha, alpha) - K_inv  # d lml / d theta_j = tr(W dK/dtheta_j) / 2  (GPML eq. 5.9)
    g = np.empty(theta.size)
    g[:-1] = 0.5 * kern.grad_traces(cache, W)
    g[-1] = 0.5 * noise * float(np.trace(W))
    return value, g


def _gamma_log_prior(log_v: FloatArray, prior: tuple[float, float] | None) -> tuple[float, FloatArray]:
    """Gamma(a, b) log density of ``v = exp(log_v)`` (up to a constant) and its derivative in ``log_v``."""
    if prior is None:
        return 0.0, np.zeros_like(log_v)
    a, b = prior
    v = np.exp(log_v)
    return float(((a - 1.0) * log_v - b * v).sum()), (a - 1.0) - b * v


def _neg_log_posterior(
    theta: FloatArray, X: FloatArray, z: FloatArray, settings: GpFitSettings
) -> tuple[float, FloatArray]:
    """Negative (log marginal likelihood + log priors) and its gradient, for L-BFGS-B."""
    try:
        lml, g = _log_marginal_likelihood(theta, X, z, grad=True)
    except np.linalg.LinAlgError:
        return _BAD_OBJECTIVE, np.zeros_like(theta)
    assert g is not None
    d = X.shape[1]
    lp_ls, g_ls = _gamma_log_prior(theta[:d], settings.lengthscale_prior)
    lp_n, g_n = _gamma_log_prior(theta[-1:], settings.noise_prior)
    g = g.copy()
    g[:d] += g_ls
    g[-1:] += g_n
    value = lml + lp_ls + lp_n
    if not np.isfinite(value) or not np.all(np.isfinite(g)):
        return _BAD_OBJECTIVE, np.zeros_like(theta)
    return -value, -g


# -- input checks -------------------------------------------------------------------------------------------
def _check_xy(X: Any, y: Any) -> tuple[FloatArray, FloatArray]:
    try:
        X = np.asarray(X, dtype=float)
        y = np.asarray(y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError("X and y must be numeric arrays") from exc
    if X.ndim != 2 or X.shape[0] < 1 or X.shape[1] < 1:
        raise ValueError(f"X must have shape (n, d) with n, d >= 1, got {X.shape}")
    if y.ndim != 1 or y.shape[0] != X.shape[0]:
        raise ValueError(f"y must have shape ({X.shape[0]},) to match X, got {y.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("X contains NaN or inf")
    if not np.all(np.isfinite(y)):
        i = int(np.argmax(~np.isfinite(y)))
        raise ValueError(f"y contains a non-finite value ({y[i]}) at index {i}")
    return X, y


def _subset_indices(fit_subset: Any, n: int) -> np.ndarray:
    if fit_subset is None:
        return np.arange(n)
    idx = np.asarray(fit_subset)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise ValueError(f"boolean fit_subset must have shape ({n},), got {idx.shape}")
        idx = np.flatnonzero(idx)
    elif not np.issubdtype(idx.dtype, np.integer) or idx.ndim != 1:
        raise ValueError("fit_subset must be a 1-d array of integer indices or a boolean mask")
    if idx.size == 0 or idx.min() < 0 or idx.max() >= n:
        raise ValueError(f"fit_subset must be non-empty with indices in [0, {n}), got {idx.size} indices")
    return idx
