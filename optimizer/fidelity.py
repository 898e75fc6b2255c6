"""Cross-fidelity GP: simulated and physical rewards in one model (issue 15, docs/algorithm.md §9).

The physical reward is a scaled copy of the simulated one plus an independent residual (the
autoregressive, Kennedy-O'Hagan form of a two-output coregionalisation model), parameterised by the
correlation ``rho`` of the two latent rewards at the same input.

Notation (shapes in brackets):
    n, m, d         training points, query points, input dimension
    X   (n, d)      training inputs, **in the unit cube**
    s   (n,)        fidelity of each point: 0 = simulated (``SIMULATED``), 1 = physical (``PHYSICAL``)
    y   (n,)        training outputs, original units
    n_0, n_1        number of simulated / physical points
    mu_t, sd_t      standardisation of fidelity ``t``: its own mean and (population) std, floored at
                    1e-6, when ``n_t >= 2``; see :func:`fidelity_statistics` otherwise
    z   (n,)        ``(y_i - mu_{s_i}) / sd_{s_i}``
    m_0, m_d        unit-variance Matern-5/2 ARD kernels with lengthscales ``l_0`` (simulated reward)
                    and ``l_d`` (physical residual)
    v_0, v_1        prior variances of the simulated and physical latent rewards (standardised units)
    rho             ``corr(f_0(x), f_1(x))``, in ``(-RHO_MAX, RHO_MAX)``
    f_1             ``rho sqrt(v_1 / v_0) f_0 + delta``,  ``delta ~ GP(0, (1 - rho^2) v_1 m_d)``
    k               ``k((x,0),(x',0)) = v_0 m_0``;  ``k((x,0),(x',1)) = rho sqrt(v_0 v_1) m_0``;
                    ``k((x,1),(x',1)) = v_1 (rho^2 m_0 + (1 - rho^2) m_d)``
    K   (n, n)      ``k`` on the training points ``+ diag(sigma_{n,s_i}^2) + jitter_ I = L_ L_^T``
    alpha_ (n,)     ``K^{-1} z``
    theta (2d + 5,) ``(log l_0, log l_d, log v_0, log v_1, atanh rho, log sigma_{n,0}^2,
                    log sigma_{n,1}^2)``
    mean_t(x*)      ``mu_t + sd_t k((x*,t), (X,s)) alpha_``; std latent (noise-free), as in
                    :mod:`optimizer.gp`

Hyperparameters are the MAP of ``log p(z | theta) + log prior``: the Gamma priors and bounds of
:class:`optimizer.settings.GpFitSettings` on both lengthscale vectors, both signal variances (bounds
only) and both noise variances, and a ``Beta(a, a)`` prior on ``(1 + rho) / 2`` (density
``(1 - rho^2)^(a - 1)``, ``a = correlation_prior``) that pulls ``rho`` to 0 where the data say
nothing. The search is the warm start plus random restarts of :mod:`optimizer.gp` (restarts draw
``rho`` uniformly in ``(-RHO_MAX, RHO_MAX)``), and the Cholesky factor uses its jitter escalation.

At ``rho = 0`` the kernel matrix is block-diagonal and the objective separates, so the physical
posterior and its hyperparameters are those of a :class:`optimizer.gp.GaussianProcess` fitted on the
physical points alone: a simulation that tells nothing about reality costs nothing but the fit time.
With no physical points nothing informs ``rho`` or ``v_1``; the fit sets ``rho = 0`` and ``v_1 = v_0``
and the physical prediction is the prior of the simulated reward (its mean, its prior std): query
``fidelity=SIMULATED`` to use the simulation. With no simulated points ``v_0 = v_1``.

For the controller search (:class:`optimizer.engine.ControllerSearch`): :meth:`CrossFidelityGP.fit`
takes a ``fit_subset`` for the MAP, :meth:`CrossFidelityGP.condition_on` adds trials between refits,
:meth:`CrossFidelityGP.predict_with_grad` serves GP-UCB, :class:`PhysicalPosterior` presents the
physical fidelity as one GP to the search's rules, and :func:`fidelity_codes` reads a caller's
fidelity argument.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from optimizer.gp import (
    _BAD_OBJECTIVE,
    _LOG_2PI,
    Y_STD_FLOOR,
    GpHyperparameters,
    _check_xy,
    _gamma_log_prior,
    _subset_indices,
    best_of_starts,
    cholesky_with_jitter,
)
from optimizer.kernels import Matern52
from optimizer.settings import GpFitSettings
from optimizer.types import FloatArray

#: Fidelity code of a simulated trial.
SIMULATED = 0
#: Fidelity code of a physical trial.
PHYSICAL = 1
#: Bound of ``|rho|`` (``1 - RHO_MAX^2`` of the physical variance always stays with the residual).
RHO_MAX = 0.999
#: Default concentration ``a`` of the ``Beta(a, a)`` prior on ``(1 + rho) / 2``.
CORRELATION_PRIOR = 2.0
#: The names a caller may give a fidelity (:func:`fidelity_codes`), and their codes.
FIDELITY_NAMES = {"simulated": SIMULATED, "physical": PHYSICAL}
_U_MAX = math.atanh(RHO_MAX)


def _positive_tuple(name: str, value: Any) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in np.asarray(value, dtype=float).reshape(-1))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numbers, got {value!r}") from exc
    if not out or not all(math.isfinite(v) and v > 0 for v in out):
        raise ValueError(f"{name} must be a non-empty sequence of finite values > 0, got {out}")
    return out


def _number(name: str, value: Any, *, low: float, allow_low: bool) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if isinstance(value, bool) or not math.isfinite(v) or v < low or (v == low and not allow_low):
        raise ValueError(f"{name} must be finite and {'>=' if allow_low else '>'} {low:g}, got {value!r}")
    return v


@dataclass(frozen=True)
class CrossFidelityHyperparameters:
    """Hyperparameters of :class:`CrossFidelityGP`, unit-cube inputs and standardised outputs.

    Attributes:
        sim_lengthscales: ``l_0`` ``(d,)``, lengthscales of the simulated reward (also carried into
            the physical one through ``rho``).
        residual_lengthscales: ``l_d`` ``(d,)``, lengthscales of the physical residual ``delta``.
        sim_signal_variance: ``v_0``.
        physical_signal_variance: ``v_1`` (total prior variance of the physical reward).
        correlation: ``rho`` in ``[-RHO_MAX, RHO_MAX]``.
        sim_noise_variance: ``sigma_{n,0}^2`` (>= 0).
        physical_noise_variance: ``sigma_{n,1}^2`` (>= 0).
    """

    sim_lengthscales: tuple[float, ...]
    residual_lengthscales: tuple[float, ...]
    sim_signal_variance: float
    physical_signal_variance: float
    correlation: float
    sim_noise_variance: float
    physical_noise_variance: float

    def __post_init__(self) -> None:
        l0 = _positive_tuple("sim_lengthscales", self.sim_lengthscales)
        ld = _positive_tuple("residual_lengthscales", self.residual_lengthscales)
        if len(l0) != len(ld):
            raise ValueError(
                f"sim_lengthscales and residual_lengthscales must have the same length, got {len(l0)} "
                f"and {len(ld)}"
            )
        rho = _number("correlation", self.correlation, low=-math.inf, allow_low=False)
        if abs(rho) > RHO_MAX:
            raise ValueError(f"correlation must be in [-{RHO_MAX}, {RHO_MAX}], got {self.correlation!r}")
        object.__setattr__(self, "sim_lengthscales", l0)
        object.__setattr__(self, "residual_lengthscales", ld)
        object.__setattr__(self, "correlation", rho)
        for name in ("sim_signal_variance", "physical_signal_variance"):
            object.__setattr__(self, name, _number(name, getattr(self, name), low=0.0, allow_low=False))
        for name in ("sim_noise_variance", "physical_noise_variance"):
            object.__setattr__(self, name, _number(name, getattr(self, name), low=0.0, allow_low=True))

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return len(self.sim_lengthscales)

    @property
    def noise_variances(self) -> FloatArray:
        """``(2,)`` noise variances indexed by fidelity."""
        return np.array([self.sim_noise_variance, self.physical_noise_variance])

    @property
    def theta(self) -> FloatArray:
        """``(2d + 5,)`` unconstrained parameters (see the module Notation; noise floored at 1e-300)."""
        return np.array(
            [
                *np.log(self.sim_lengthscales),
                *np.log(self.residual_lengthscales),
                math.log(self.sim_signal_variance),
                math.log(self.physical_signal_variance),
                math.atanh(self.correlation),
                math.log(max(self.sim_noise_variance, 1e-300)),
                math.log(max(self.physical_noise_variance, 1e-300)),
            ]
        )

    @classmethod
    def from_theta(cls, theta: FloatArray) -> CrossFidelityHyperparameters:
        """Inverse of :attr:`theta` (``rho`` clipped to ``[-RHO_MAX, RHO_MAX]``)."""
        t = np.asarray(theta, dtype=float)
        d = (t.size - 5) // 2
        if t.ndim != 1 or t.size != 2 * d + 5 or d < 1:
            raise ValueError(f"theta must have 2d + 5 entries with d >= 1, got shape {t.shape}")
        rho = float(np.clip(np.tanh(t[2 * d + 2]), -RHO_MAX, RHO_MAX))
        v = np.exp(t)
        return cls(
            tuple(v[:d]),
            tuple(v[d : 2 * d]),
            float(v[2 * d]),
            float(v[2 * d + 1]),
            rho,
            float(v[2 * d + 3]),
            float(v[2 * d + 4]),
        )

    def physical_marginal(self) -> GpHyperparameters:
        """The physical reward's prior summarised as one Matern-5/2 (what the search's rules read).

        Signal variance ``v_1`` and noise ``sigma_{n,1}^2`` are exact. The physical kernel is the mix
        ``rho^2 m_0 + (1 - rho^2) m_d`` of two Matern kernels, so no single lengthscale vector is
        exact; the summary takes the geometric mean of ``l_0`` and ``l_d`` weighted by ``rho^2`` and
        ``1 - rho^2`` (exact at ``rho = 0`` and, in the limit, at ``|rho| = 1``). The controller
        search sizes its trust region with it (only the ratios of the lengthscales matter there).
        """
        w = self.correlation**2
        ls = np.exp(w * np.log(self.sim_lengthscales) + (1.0 - w) * np.log(self.residual_lengthscales))
        return GpHyperparameters(tuple(ls), self.physical_signal_variance, self.physical_noise_variance)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping of the fields (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CrossFidelityHyperparameters:
        """Inverse of :meth:`to_dict`; raises ValueError on missing/unknown keys or bad values."""
        if not isinstance(data, Mapping):
            raise ValueError(
                f"CrossFidelityHyperparameters.from_dict expects a mapping, got {type(data).__name__}"
            )
        keys = {f.name for f in dataclasses.fields(cls)}
        if set(data) != keys:
            raise ValueError(f"CrossFidelityHyperparameters keys must be {sorted(keys)}, got {sorted(data)}")
        return cls(**dict(data))


# -- the covariance ---------------------------------------------------------------------------------------
class _Kernel(NamedTuple):
    """The covariance of one hyperparameter vector: two unit-variance Matern kernels and coefficients."""

    m0: Matern52
    md: Matern52
    v0: float
    v1: float
    rho: float

    @classmethod
    def of(cls, h: CrossFidelityHyperparameters) -> _Kernel:
        return cls(
            Matern52(np.array(h.sim_lengthscales), 1.0),
            Matern52(np.array(h.residual_lengthscales), 1.0),
            h.sim_signal_variance,
            h.physical_signal_variance,
            h.correlation,
        )

    @property
    def coefficients(self) -> FloatArray:
        """``C (2, 2)``: the ``m_0`` coefficient of ``k((., t), (., t'))``."""
        c01 = self.rho * math.sqrt(self.v0 * self.v1)
        return np.array([[self.v0, c01], [c01, self.rho**2 * self.v1]])

    @property
    def residual_variance(self) -> float:
        """``(1 - rho^2) v_1``, the variance of ``delta``."""
        return (1.0 - self.rho**2) * self.v1

    def cross(self, XA: FloatArray, sA: np.ndarray, XB: FloatArray, sB: np.ndarray) -> FloatArray:
        """``(a, b)`` covariances ``k((XA_i, sA_i), (XB_j, sB_j))``."""
        K = self.coefficients[sA[:, None], sB[None, :]] * self.m0(XA, XB)
        ia, ib = np.flatnonzero(sA == PHYSICAL), np.flatnonzero(sB == PHYSICAL)
        if ia.size and ib.size:
            K[np.ix_(ia, ib)] += self.residual_variance * self.md(XA[ia], XB[ib])
        return K

    def prior_variance(self, fidelity: int) -> float:
        """``k((x, t), (x, t))``."""
        return self.v0 if fidelity == SIMULATED else self.v1


# -- the model ------------------------------------------------------------------------------------------------
class _Fitted(NamedTuple):
    """What a successful :meth:`CrossFidelityGP.fit` leaves, none of it ``None``."""

    X: FloatArray
    s: np.ndarray
    y: FloatArray
    L: FloatArray
    alpha: FloatArray
    kernel: _Kernel
    hyperparameters: CrossFidelityHyperparameters


def fidelity_statistics(y: FloatArray, s: np.ndarray) -> tuple[FloatArray, FloatArray]:
    """Standardisation ``(mu (2,), sd (2,))`` of each fidelity, indexed by fidelity code.

    A fidelity with ``n_t >= 2`` points uses its own mean and population std (floored at 1e-6), as
    :class:`optimizer.gp.GaussianProcess` does; the two fidelities may be on different scales. With
    ``n_t = 1`` the mean is that point's value and the std is borrowed from the other fidelity; with
    ``n_t = 0`` both are borrowed (a fidelity with no data is predicted on the other one's scale). Where
    nothing can be borrowed (the other fidelity has fewer than 2 points) the std is 1.

    Args:
        y: ``(n,)`` outputs, original units.
        s: ``(n,)`` fidelity codes.
    """
    mu, sd = np.zeros(2), np.ones(2)
    counts = [int(np.sum(s == t)) for t in (SIMULATED, PHYSICAL)]
    for t in (SIMULATED, PHYSICAL):
        yt = y[s == t]
        if counts[t] >= 2:
            mu[t], sd[t] = float(np.mean(yt)), max(float(np.std(yt)), Y_STD_FLOOR)
    for t in (SIMULATED, PHYSICAL):
        o = 1 - t
        if counts[t] == 1:
            mu[t] = float(y[s == t][0])
            sd[t] = sd[o] if counts[o] >= 2 else 1.0
    for t in (SIMULATED, PHYSICAL):
        if counts[t] == 0:
            mu[t], sd[t] = mu[1 - t], sd[1 - t]
    return mu, sd


class CrossFidelityGP:
    """Exact GP over (input, fidelity) that predicts the physical reward (see the module Notation).

    Args:
        hyperparameters: Warm start of :meth:`fit`, or the values of ``fit(..., optimize=False)``;
            ``None`` for the default start (lengthscales 0.5, variances 1, ``rho = 0``, noise 1e-2).
        settings: Bounds, Gamma priors, restarts and iteration cap, applied to both fidelities'
            parameters of the same kind (signal variances share ``signal_variance_bounds``, ...).
        correlation_prior: Concentration ``a >= 1`` of the ``Beta(a, a)`` prior on ``(1 + rho) / 2``
            (1 is flat), or ``None`` for no prior.

    Attributes (after :meth:`fit`):
        X_train_, s_train_, y_train_: Training inputs, fidelity codes, outputs (original units).
        y_mean_, y_std_: ``(2,)`` standardisation per fidelity (:func:`fidelity_statistics`).
        L_: ``(n, n)`` lower Cholesky factor of ``K``; alpha_: ``(n,)`` ``K^{-1} z``.
        jitter_: Absolute jitter added to the diagonal.
        fit_info_: ``n_sim``, ``n_physical``, ``n_fit`` (points the MAP saw), ``n_starts``,
            ``neg_log_posterior``, ``fallback`` (and ``conditioned`` after :meth:`condition_on`).
    """

    def __init__(
        self,
        hyperparameters: CrossFidelityHyperparameters | None = None,
        *,
        settings: GpFitSettings | None = None,
        correlation_prior: float | None = CORRELATION_PRIOR,
    ) -> None:
        if hyperparameters is not None and not isinstance(hyperparameters, CrossFidelityHyperparameters):
            raise ValueError(
                f"hyperparameters must be CrossFidelityHyperparameters, got {type(hyperparameters).__name__}"
            )
        if settings is not None and not isinstance(settings, GpFitSettings):
            raise ValueError(f"settings must be GpFitSettings, got {type(settings).__name__}")
        if correlation_prior is not None:
            correlation_prior = _number("correlation_prior", correlation_prior, low=1.0, allow_low=True)
        self.settings = settings or GpFitSettings()
        self.correlation_prior = correlation_prior
        self._hyper = hyperparameters
        self._last_good: CrossFidelityHyperparameters | None = None
        self.X_train_: FloatArray | None = None
        self.s_train_: np.ndarray | None = None
        self.y_train_: FloatArray | None = None
        self.y_mean_ = np.zeros(2)
        self.y_std_ = np.ones(2)
        self.L_: FloatArray | None = None
        self.alpha_: FloatArray | None = None
        self.jitter_ = 0.0
        self.fit_info_: dict[str, Any] = {}
        self._kernel: _Kernel | None = None

    # -- state ------------------------------------------------------------------------------------------
    @property
    def hyperparameters(self) -> CrossFidelityHyperparameters | None:
        """Current hyperparameters (``None`` before a fit unless given)."""
        return self._hyper

    @property
    def correlation(self) -> float:
        """The (fitted) correlation ``rho`` of simulated and physical rewards at the same input."""
        if self._hyper is None:
            raise RuntimeError("CrossFidelityGP has no hyperparameters yet: call fit(X, s, y) first")
        return self._hyper.correlation

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has succeeded."""
        return self.L_ is not None

    @property
    def n_train(self) -> int:
        """Number of training points of both fidelities, 0 before a fit."""
        return 0 if self.X_train_ is None else int(self.X_train_.shape[0])

    # -- fitting ----------------------------------------------------------------------------------------
    def fit(
        self,
        X: FloatArray,
        s: Any,
        y: FloatArray,
        *,
        rng: np.random.Generator | None = None,
        optimize: bool = True,
        fit_subset: Any = None,
    ) -> CrossFidelityGP:
        """Standardise each fidelity, (optionally) fit the hyperparameters, and factor ``K``.

        Args:
            X: ``(n, d)`` inputs in the unit cube.
            s: ``(n,)`` fidelity codes, each 0 (simulated) or 1 (physical); any numeric or boolean
                array whose values are exactly 0 or 1.
            y: ``(n,)`` outputs, original units; finite.
            rng: Source of the random restarts; ``None`` runs only the warm start.
            optimize: ``False`` keeps the current hyperparameters (they must be set).
            fit_subset: Integer indices (or a boolean mask) of the points the hyperparameter MAP
                sees; default all. The standardisation and the posterior always use all ``n`` points;
                the parameters no data inform (module docstring) are pinned by the subset's counts.

        Returns:
            ``self``.

        Raises:
            ValueError: on bad shapes, non-finite values, fidelity codes other than 0/1, a bad
                ``fit_subset``, ``optimize=False`` without hyperparameters, or hyperparameters of the
                wrong dimension.
            numpy.linalg.LinAlgError: if neither the new nor the last good hyperparameters give a
                positive-definite kernel matrix.
        """
        X, y = _check_xy(X, y)
        fid = _check_fidelity(s, X.shape[0])
        d = X.shape[1]
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator or None, got {type(rng).__name__}")
        mu, sd = fidelity_statistics(y, fid)
        z = (y - mu[fid]) / sd[fid]
        info: dict[str, Any] = {
            "n_sim": int(np.sum(fid == SIMULATED)),
            "n_physical": int(np.sum(fid == PHYSICAL)),
            "n_fit": 0,
            "n_starts": 0,
            "neg_log_posterior": None,
            "fallback": False,
        }
        if optimize:
            idx = _subset_indices(fit_subset, X.shape[0])
            candidate, value, n_starts = self._map_estimate(X[idx], fid[idx], z[idx], rng)
            sub = fid[idx]
            candidate = _pin_unidentified(
                candidate, int(np.sum(sub == SIMULATED)), int(np.sum(sub == PHYSICAL))
            )
            info.update(n_fit=int(idx.size), n_starts=n_starts, neg_log_posterior=value)
        else:
            if self._hyper is None:
                raise ValueError("fit(optimize=False) needs hyperparameters: pass them to the constructor")
            candidate = self._hyper
        if candidate.dim != d:
            raise ValueError(f"hyperparameters have {candidate.dim} lengthscales but X has {d} columns")
        try:
            L, jitter = _factor(X, fid, candidate)
        except np.linalg.LinAlgError:
            if self._last_good is None or self._last_good.dim != d or self._last_good == candidate:
                raise
            candidate = self._last_good
            info["fallback"] = True
            L, jitter = _factor(X, fid, candidate)
        self._hyper = self._last_good = candidate
        self._kernel = _Kernel.of(candidate)
        self.X_train_, self.s_train_, self.y_train_ = X, fid, y
        self.y_mean_, self.y_std_ = mu, sd
        self.L_, self.jitter_ = L, jitter
        self.alpha_ = scipy.linalg.cho_solve((L, True), z, check_finite=False)
        self.fit_info_ = info
        return self

    def _bounds(self, d: int) -> tuple[FloatArray, FloatArray]:
        st = self.settings
        lo = [st.lengthscale_bounds[0]] * (2 * d) + [st.signal_variance_bounds[0]] * 2
        hi = [st.lengthscale_bounds[1]] * (2 * d) + [st.signal_variance_bounds[1]] * 2
        noise_lo, noise_hi = [st.noise_variance_bounds[0]] * 2, [st.noise_variance_bounds[1]] * 2
        return (
            np.array([*np.log(lo), -_U_MAX, *np.log(noise_lo)]),
            np.array([*np.log(hi), _U_MAX, *np.log(noise_hi)]),
        )

    def _map_estimate(
        self, X: FloatArray, s: np.ndarray, z: FloatArray, rng: np.random.Generator | None
    ) -> tuple[CrossFidelityHyperparameters, float, int]:
        """Best of the warm start and ``n_restarts`` random starts, by negative log posterior."""
        d = X.shape[1]
        lo, hi = self._bounds(d)
        if self._hyper is not None and self._hyper.dim == d:
            warm = np.clip(self._hyper.theta, lo, hi)
        else:
            warm = np.clip(
                np.array([math.log(0.5)] * (2 * d) + [0.0, 0.0, 0.0] + [math.log(1e-2)] * 2), lo, hi
            )
        starts = [warm]
        if rng is not None:
            for _ in range(self.settings.n_restarts):
                x0 = rng.uniform(lo, hi)  # log-uniform lengthscales and variances, as optimizer.gp
                x0[2 * d + 2] = math.atanh(rng.uniform(-RHO_MAX, RHO_MAX))  # rho uniform
                starts.append(x0)
        args = (X, s, z, self.settings, self.correlation_prior)
        best, value = best_of_starts(_neg_log_posterior, args, starts, lo, hi, self.settings.maxiter)
        return CrossFidelityHyperparameters.from_theta(best), value, len(starts)

    def log_marginal_likelihood(self, hyperparameters: CrossFidelityHyperparameters | None = None) -> float:
        """``log p(z | theta)`` of the training data (standardised outputs), without the priors.

        Args:
            hyperparameters: Defaults to the fitted ones.
        """
        f = self._fitted()
        h = hyperparameters or f.hyperparameters
        z = (f.y - self.y_mean_[f.s]) / self.y_std_[f.s]
        value, _ = _log_marginal_likelihood(h.theta, f.X, f.s, z)
        return value

    # -- prediction -------------------------------------------------------------------------------------
    def _fitted(self) -> _Fitted:
        if self.L_ is None:
            raise RuntimeError("CrossFidelityGP is not fitted: call fit(X, s, y) first")
        assert self.X_train_ is not None and self.s_train_ is not None and self.y_train_ is not None
        assert self.alpha_ is not None and self._kernel is not None and self._hyper is not None
        return _Fitted(
            self.X_train_, self.s_train_, self.y_train_, self.L_, self.alpha_, self._kernel, self._hyper
        )

    def _check_query(self, X: FloatArray, fidelity: int) -> tuple[FloatArray, np.ndarray, _Fitted]:
        f = self._fitted()
        d = f.X.shape[1]
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and X.size == d:
            X = X[None, :]
        if X.ndim != 2 or X.shape[1] != d:
            raise ValueError(f"query points must have shape (m, {d}), got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("query points must be finite")
        if isinstance(fidelity, bool) or fidelity not in (SIMULATED, PHYSICAL):
            raise ValueError(f"fidelity must be 0 (simulated) or 1 (physical), got {fidelity!r}")
        return X, np.full(X.shape[0], int(fidelity)), f

    def predict(self, X: FloatArray, *, fidelity: int = PHYSICAL) -> tuple[FloatArray, FloatArray]:
        """Posterior mean and latent (noise-free) std of one fidelity, in its original units.

        Args:
            X: ``(m, d)`` query points in the unit cube.
            fidelity: 1 (physical, default) or 0 (simulated).

        Returns:
            ``mean`` ``(m,)`` and ``std`` ``(m,)``.
        """
        X, sq, f = self._check_query(X, fidelity)
        Ks = f.kernel.cross(f.X, f.s, X, sq)
        mean = self.y_mean_[fidelity] + self.y_std_[fidelity] * (Ks.T @ f.alpha)
        V = scipy.linalg.solve_triangular(f.L, Ks, lower=True, check_finite=False)
        var = f.kernel.prior_variance(fidelity) - np.einsum("ij,ij->j", V, V)
        return mean, self.y_std_[fidelity] * np.sqrt(np.maximum(var, 0.0))

    def predict_mean(self, X: FloatArray, *, fidelity: int = PHYSICAL) -> FloatArray:
        """Posterior mean only, ``(m,)``, original units of ``fidelity`` (skips the variance)."""
        X, sq, f = self._check_query(X, fidelity)
        Ks = f.kernel.cross(f.X, f.s, X, sq)
        return self.y_mean_[fidelity] + self.y_std_[fidelity] * (Ks.T @ f.alpha)

    def sample_posterior(
        self, X: FloatArray, rng: np.random.Generator, n_samples: int = 1, *, fidelity: int = PHYSICAL
    ) -> FloatArray:
        """Joint posterior draws of the latent reward of ``fidelity`` at ``X`` (Thompson sampling).

        Args:
            X: ``(m, d)`` query points in the unit cube.
            rng: Source of the normal draws.
            n_samples: Independent draws.
            fidelity: 1 (physical, default) or 0 (simulated).

        Returns:
            ``(n_samples, m)`` function values, original units of ``fidelity``.
        """
        X, sq, f = self._check_query(X, fidelity)
        Ks = f.kernel.cross(f.X, f.s, X, sq)
        mean = self.y_mean_[fidelity] + self.y_std_[fidelity] * (Ks.T @ f.alpha)
        V = scipy.linalg.solve_triangular(f.L, Ks, lower=True, check_finite=False)
        cov = f.kernel.cross(X, sq, X, sq) - V.T @ V
        C, _ = cholesky_with_jitter(0.5 * (cov + cov.T))
        draws = rng.standard_normal((X.shape[0], int(n_samples)))
        return (mean[:, None] + self.y_std_[fidelity] * (C @ draws)).T

    def predict_with_grad(
        self, X: FloatArray, *, fidelity: int = PHYSICAL
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Posterior mean and latent std of one fidelity with their gradients in the query points.

        Args:
            X: ``(m, d)`` query points in the unit cube.
            fidelity: 1 (physical, default) or 0 (simulated).

        Returns:
            ``mean`` ``(m,)``, ``std`` ``(m,)``, ``dmean`` ``(m, d)``, ``dstd`` ``(m, d)``, original units
            of ``fidelity`` (``dstd`` is 0 where the std vanishes), as
            :meth:`optimizer.gp.GaussianProcess.predict_with_grad`.
        """
        X, sq, f = self._check_query(X, fidelity)
        t = int(fidelity)
        Ks = f.kernel.cross(f.X, f.s, X, sq)
        V = scipy.linalg.solve_triangular(f.L, Ks, lower=True, check_finite=False)
        var = np.maximum(f.kernel.prior_variance(t) - np.einsum("ij,ij->j", V, V), 0.0)
        Wk = scipy.linalg.solve_triangular(f.L, V, lower=True, trans="T", check_finite=False)  # K^-1 k

        def contract(C: FloatArray, Xt: FloatArray, ls2: FloatArray) -> FloatArray:
            # sum_i C_ia (X_aj - Xt_ij) / l_j^2, for every query a and dimension j: (m, d)
            return (X * C.sum(axis=0)[:, None] - C.T @ Xt) / ls2

        # dk((x_a, t), (X_i, s_i)) / dx_aj = C_{s_i t} G0_ia (x_aj - X_ij) / l0_j^2
        #                                    + [t, s_i physical] (1 - rho^2) v_1 Gd_ia (x_aj - X_ij) / ld_j^2
        _, G0 = f.kernel.m0.cross_with_grad(f.X, X)
        A = G0 * f.kernel.coefficients[f.s, t][:, None]
        ls0 = f.kernel.m0.lengthscales**2
        dmean = contract(A * f.alpha[:, None], f.X, ls0)
        dvar = -2.0 * contract(A * Wk, f.X, ls0)
        i1 = np.flatnonzero(f.s == PHYSICAL)
        if t == PHYSICAL and i1.size:
            _, Gd = f.kernel.md.cross_with_grad(f.X[i1], X)
            Ad = f.kernel.residual_variance * Gd
            lsd = f.kernel.md.lengthscales**2
            dmean += contract(Ad * f.alpha[i1, None], f.X[i1], lsd)
            dvar += -2.0 * contract(Ad * Wk[i1], f.X[i1], lsd)
        sd = np.sqrt(var)
        with np.errstate(divide="ignore", invalid="ignore"):
            dsd = np.where(sd[:, None] > 1e-12, dvar / (2.0 * sd[:, None]), 0.0)
        scale = self.y_std_[t]
        mean = self.y_mean_[t] + scale * (Ks.T @ f.alpha)
        return mean, scale * sd, scale * dmean, scale * dsd

    # -- incremental data ---------------------------------------------------------------------------------
    def condition_on(
        self, X_new: FloatArray, y_new: FloatArray, *, fidelity: Any = PHYSICAL
    ) -> CrossFidelityGP:
        """A new model that also conditions on ``(X_new, y_new)``, with the same hyperparameters.

        As :meth:`optimizer.gp.GaussianProcess.condition_on`: the Cholesky factor is extended
        block-wise in O(n^2 m) with no refit, and the standardisation of both fidelities is unchanged
        (the controller search adds a robot's new physical trials this way between refits).

        Args:
            X_new: ``(m, d)`` or ``(d,)`` inputs in the unit cube.
            y_new: ``(m,)`` outputs, original units of their fidelity.
            fidelity: One code for all new points (default physical) or ``(m,)`` codes.

        Returns:
            A new fitted :class:`CrossFidelityGP` (``self`` is unchanged).

        Raises:
            ValueError: on bad shapes, non-finite values or fidelity codes other than 0/1.
        """
        f = self._fitted()
        X_new = np.asarray(X_new, dtype=float)
        if X_new.ndim == 1:
            X_new = X_new[None, :]
        X_new, y_new = _check_xy(X_new, np.atleast_1d(np.asarray(y_new, dtype=float)))
        if X_new.shape[1] != f.X.shape[1]:
            raise ValueError(f"X_new must have {f.X.shape[1]} columns, got {X_new.shape[1]}")
        m = X_new.shape[0]
        s_new = _check_fidelity(np.full(m, fidelity) if np.ndim(fidelity) == 0 else fidelity, m)
        k, h = f.kernel, f.hyperparameters
        n = f.X.shape[0]
        B = scipy.linalg.solve_triangular(
            f.L, k.cross(f.X, f.s, X_new, s_new), lower=True, check_finite=False
        )
        S = k.cross(X_new, s_new, X_new, s_new) - B.T @ B
        S[np.diag_indices_from(S)] += h.noise_variances[s_new] + self.jitter_
        X_all, s_all = np.vstack([f.X, X_new]), np.concatenate([f.s, s_new])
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
            # numerically singular new block (a repeated point with tiny noise): refactor everything
            L, jitter = _factor(X_all, s_all, h)
        out = CrossFidelityGP(h, settings=self.settings, correlation_prior=self.correlation_prior)
        out._last_good = self._last_good
        out._kernel = k
        out.X_train_, out.s_train_, out.y_train_ = X_all, s_all, y_all
        out.y_mean_, out.y_std_ = self.y_mean_.copy(), self.y_std_.copy()
        out.L_, out.jitter_ = L, jitter
        z = (y_all - self.y_mean_[s_all]) / self.y_std_[s_all]
        out.alpha_ = scipy.linalg.cho_solve((L, True), z, check_finite=False)
        out.fit_info_ = {**self.fit_info_, "conditioned": self.fit_info_.get("conditioned", 0) + m}
        return out


class PhysicalPosterior:
    """The physical fidelity of a fitted :class:`CrossFidelityGP`, seen as one GP of the physical reward.

    It has what the controller search's rules read of a :class:`optimizer.gp.GaussianProcess`
    (:class:`optimizer.types.PosteriorModel`): predictions, gradients and joint draws of the physical
    reward; the physical training points; the physical standardisation; and the physical marginal as
    :class:`optimizer.gp.GpHyperparameters` (:meth:`CrossFidelityHyperparameters.physical_marginal`).
    So the no-signal test, the trust region, the Thompson draws, GP-UCB and the near-duplicate rule
    run on the physical posterior unchanged.

    Args:
        model: A fitted :class:`CrossFidelityGP`.

    Attributes:
        model: The cross-fidelity model.
        X_train_, y_train_: ``(n_1, d)``, ``(n_1,)`` the physical training points and rewards.
        X_simulated_, y_simulated_: ``(n_0, d)``, ``(n_0,)`` the simulated ones.
        y_mean_, y_std_: Standardisation of the physical fidelity (floats).
    """

    def __init__(self, model: CrossFidelityGP) -> None:
        if not isinstance(model, CrossFidelityGP):
            raise ValueError(f"model must be a CrossFidelityGP, got {type(model).__name__}")
        f = model._fitted()
        self.model = model
        phys = f.s == PHYSICAL
        self.X_train_: FloatArray = f.X[phys]
        self.y_train_: FloatArray = f.y[phys]
        self.X_simulated_: FloatArray = f.X[~phys]
        self.y_simulated_: FloatArray = f.y[~phys]
        self.y_mean_ = float(model.y_mean_[PHYSICAL])
        self.y_std_ = float(model.y_std_[PHYSICAL])
        self._marginal = f.hyperparameters.physical_marginal()

    @property
    def n_train(self) -> int:
        """Physical training points."""
        return int(self.y_train_.size)

    @property
    def hyperparameters(self) -> GpHyperparameters:
        """The physical marginal (:meth:`CrossFidelityHyperparameters.physical_marginal`)."""
        return self._marginal

    @property
    def correlation(self) -> float:
        """The model's fitted ``rho``."""
        return self.model.correlation

    def predict(self, X: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Physical posterior mean and latent std ``(m,)``, ``(m,)`` (:meth:`CrossFidelityGP.predict`)."""
        return self.model.predict(X, fidelity=PHYSICAL)

    def predict_mean(self, X: FloatArray) -> FloatArray:
        """Physical posterior mean ``(m,)``."""
        return self.model.predict_mean(X, fidelity=PHYSICAL)

    def predict_with_grad(self, X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Physical mean, std and their gradients (:meth:`CrossFidelityGP.predict_with_grad`)."""
        return self.model.predict_with_grad(X, fidelity=PHYSICAL)

    def sample_posterior(self, X: FloatArray, rng: np.random.Generator, n_samples: int = 1) -> FloatArray:
        """Joint draws ``(n_samples, m)`` of the physical reward (:meth:`CrossFidelityGP.sample_posterior`)."""
        return self.model.sample_posterior(X, rng, n_samples, fidelity=PHYSICAL)


# -- the objective ------------------------------------------------------------------------------------------
def _pin_unidentified(
    h: CrossFidelityHyperparameters, n_sim: int, n_physical: int
) -> CrossFidelityHyperparameters:
    """Set the parameters no data inform to fixed values (the objective is flat in them).

    Without physical points ``rho`` and ``v_1`` leave the likelihood; they become ``rho = 0`` (the
    mode of the correlation prior) and ``v_1 = v_0``, so the physical prediction is the simulated
    prior, not whatever a random restart left. Without simulated points ``v_0`` becomes ``v_1``.
    """
    if n_physical == 0:
        return dataclasses.replace(h, correlation=0.0, physical_signal_variance=h.sim_signal_variance)
    if n_sim == 0:
        return dataclasses.replace(h, sim_signal_variance=h.physical_signal_variance)
    return h


def _factor(X: FloatArray, s: np.ndarray, h: CrossFidelityHyperparameters) -> tuple[FloatArray, float]:
    K = _Kernel.of(h).cross(X, s, X, s)
    K[np.diag_indices_from(K)] += h.noise_variances[s]
    return cholesky_with_jitter(K)


def _log_marginal_likelihood(
    theta: FloatArray, X: FloatArray, s: np.ndarray, z: FloatArray, *, grad: bool = False
) -> tuple[float, FloatArray | None]:
    """``log p(z | theta)`` and optionally its ``(2d + 5,)`` gradient in ``theta``.

    Raises:
        numpy.linalg.LinAlgError: if the kernel matrix cannot be factored.
    """
    n, d = X.shape
    t = np.asarray(theta, dtype=float)
    m0 = Matern52(np.exp(t[:d]), 1.0)
    md = Matern52(np.exp(t[d : 2 * d]), 1.0)
    v0, v1 = float(np.exp(t[2 * d])), float(np.exp(t[2 * d + 1]))
    rho = float(np.tanh(t[2 * d + 2]))
    noise = np.exp(t[2 * d + 3 :])
    kern = _Kernel(m0, md, v0, v1, rho)
    i1 = np.flatnonzero(s == PHYSICAL)
    M0, cache0 = m0.gram(X)
    S0 = kern.coefficients[s[:, None], s[None, :]]
    K = S0 * M0
    blk = np.ix_(i1, i1)
    if i1.size:
        Md, cached = md.gram(X[i1])
        K[blk] += kern.residual_variance * Md
    K[np.diag_indices_from(K)] += noise[s]
    L, _ = cholesky_with_jitter(K)
    alpha = scipy.linalg.cho_solve((L, True), z, check_finite=False)
    value = -0.5 * float(z @ alpha) - float(np.log(np.diag(L)).sum()) - 0.5 * n * _LOG_2PI
    if not grad:
        return value, None
    K_inv = scipy.linalg.cho_solve((L, True), np.eye(n), check_finite=False)
    W = np.outer(alpha, alpha) - K_inv  # d lml / d theta_j = tr(W dK/dtheta_j) / 2  (GPML eq. 5.9)
    g = np.zeros(t.size)
    tr0 = m0.grad_traces(cache0, W * S0)  # lengthscales of m_0 through S0 * M0
    g[:d] = 0.5 * tr0[:d]
    P = W * M0
    is1 = s == PHYSICAL
    p00 = float(P[np.ix_(~is1, ~is1)].sum())
    p01 = float(P[np.ix_(~is1, is1)].sum()) * 2.0  # both off-diagonal blocks
    p11 = float(P[blk].sum())
    q = 0.0
    if i1.size:
        W11 = W[blk]
        trd = md.grad_traces(cached, W11 * kern.residual_variance)
        g[d : 2 * d] = 0.5 * trd[:d]
        q = float((W11 * Md).sum())
    c01 = rho * math.sqrt(v0 * v1)
    # d/dlog v0: C00 = v0, C01 = c01 / 2;  d/dlog v1: C01 = c01 / 2, C11 = rho^2 v1, residual (1-rho^2) v1
    g[2 * d] = 0.5 * (v0 * p00 + 0.5 * c01 * p01)
    g[2 * d + 1] = 0.5 * (0.5 * c01 * p01 + rho**2 * v1 * p11 + (1.0 - rho**2) * v1 * q)
    # d/du with rho = tanh(u): drho/du = 1 - rho^2
    g[2 * d + 2] = 0.5 * (1.0 - rho**2) * (math.sqrt(v0 * v1) * p01 + 2.0 * rho * v1 * (p11 - q))
    dW = np.diag(W)
    g[2 * d + 3] = 0.5 * noise[0] * float(dW[~is1].sum())
    g[2 * d + 4] = 0.5 * noise[1] * float(dW[is1].sum())
    return value, g


def _neg_log_posterior(
    theta: FloatArray,
    X: FloatArray,
    s: np.ndarray,
    z: FloatArray,
    settings: GpFitSettings,
    correlation_prior: float | None,
) -> tuple[float, FloatArray]:
    """Negative (log marginal likelihood + log priors) and its gradient, for L-BFGS-B."""
    try:
        lml, g = _log_marginal_likelihood(theta, X, s, z, grad=True)
    except np.linalg.LinAlgError:
        return _BAD_OBJECTIVE, np.zeros_like(theta)
    assert g is not None
    d = X.shape[1]
    lp_ls, g_ls = _gamma_log_prior(theta[: 2 * d], settings.lengthscale_prior)
    lp_n, g_n = _gamma_log_prior(theta[2 * d + 3 :], settings.noise_prior)
    g = g.copy()
    g[: 2 * d] += g_ls
    g[2 * d + 3 :] += g_n
    value = lml + lp_ls + lp_n
    if correlation_prior is not None:
        # (a - 1) log(1 - rho^2), rho = tanh(u): derivative -2 (a - 1) rho
        rho = math.tanh(float(theta[2 * d + 2]))
        value += (correlation_prior - 1.0) * math.log(max(1.0 - rho**2, 1e-300))
        g[2 * d + 2] += -2.0 * (correlation_prior - 1.0) * rho
    if not np.isfinite(value) or not np.all(np.isfinite(g)):
        return _BAD_OBJECTIVE, np.zeros_like(theta)
    return -value, -g


# -- input checks -------------------------------------------------------------------------------------------
def _check_fidelity(s: Any, n: int) -> np.ndarray:
    """``s`` as an ``(n,)`` integer array of 0/1 codes; raises ValueError otherwise."""
    try:
        arr = np.asarray(s, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            "fidelity codes s must be a numeric array of 0 (simulated) and 1 (physical)"
        ) from exc
    if arr.shape != (n,):
        raise ValueError(f"fidelity codes s must have shape ({n},) to match X and y, got {arr.shape}")
    bad = ~((arr == SIMULATED) | (arr == PHYSICAL))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            f"fidelity codes must be 0 (simulated) or 1 (physical), got {np.asarray(s).reshape(-1)[i]!r} "
            f"at index {i}"
        )
    return arr.astype(np.intp)


def fidelity_codes(fidelity: Any, n: int) -> np.ndarray:
    """A caller's fidelity argument as ``(n,)`` codes (0 simulated, 1 physical).

    Args:
        fidelity: One value for all ``n`` trials, or a sequence of ``n`` values; each value is a name
            of :data:`FIDELITY_NAMES` (``"simulated"``, ``"physical"``) or the integer code
            :data:`SIMULATED` / :data:`PHYSICAL` (booleans are refused).
        n: Number of trials.

    Returns:
        ``(n,)`` integer codes.

    Raises:
        ValueError: on an unknown value or a sequence of another length than ``n``.
    """
    scalar = isinstance(fidelity, str) or np.ndim(fidelity) == 0
    values = [fidelity] * n if scalar else list(np.asarray(fidelity, dtype=object).reshape(-1))
    if not scalar and (np.ndim(fidelity) != 1 or len(values) != n):
        raise ValueError(
            f"fidelity must be one value or a sequence of one per trial ({n}), got shape {np.shape(fidelity)}"
        )
    codes = np.empty(n, dtype=np.intp)
    for i, v in enumerate(values):
        if isinstance(v, str) and v in FIDELITY_NAMES:
            codes[i] = FIDELITY_NAMES[v]
        elif isinstance(v, int | np.integer) and not isinstance(v, bool) and int(v) in (SIMULATED, PHYSICAL):
            codes[i] = int(v)
        else:
            where = "" if scalar else f" for trial #{i}"
            raise ValueError(
                f"fidelity must be 'simulated' or 'physical' (or the codes SIMULATED = {SIMULATED}, "
                f"PHYSICAL = {PHYSICAL}), got {v!r}{where}"
            )
    return codes
