"""Matern-5/2 ARD kernel with a signal variance, parameterised in log space.

    k(x, x') = sigma_f^2 (1 + sqrt(5) r + 5/3 r^2) exp(-sqrt(5) r),
    r^2 = sum_i (x_i - x'_i)^2 / l_i^2

``theta = (log l_1, ..., log l_d, log sigma_f^2)``; the gradients below are with respect to ``theta``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optimizer.types import FloatArray

_SQRT5 = float(np.sqrt(5.0))


@dataclass(frozen=True, eq=False)
class Matern52:
    """Matern-5/2 ARD kernel.

    Attributes:
        lengthscales: ``(d,)`` positive lengthscales, input units.
        signal_variance: ``sigma_f^2 > 0``, output units squared.
    """

    lengthscales: FloatArray
    signal_variance: float

    def __post_init__(self) -> None:
        ls = np.array(self.lengthscales, dtype=float).reshape(-1)
        if ls.size == 0 or not np.all(np.isfinite(ls)) or np.any(ls <= 0):
            raise ValueError(f"lengthscales must be a non-empty vector of finite values > 0, got {ls}")
        sv = float(self.signal_variance)
        if not np.isfinite(sv) or sv <= 0:
            raise ValueError(f"signal_variance must be finite and > 0, got {self.signal_variance!r}")
        ls.setflags(write=False)
        object.__setattr__(self, "lengthscales", ls)
        object.__setattr__(self, "signal_variance", sv)

    @property
    def dim(self) -> int:
        """Input dimension ``d``."""
        return int(self.lengthscales.size)

    @property
    def theta(self) -> FloatArray:
        """``(d + 1,)`` log parameters ``(log l, log sigma_f^2)``."""
        return np.append(np.log(self.lengthscales), np.log(self.signal_variance))

    @classmethod
    def from_theta(cls, theta: FloatArray) -> Matern52:
        """Kernel from ``(d + 1,)`` log parameters."""
        theta = np.asarray(theta, dtype=float)
        return cls(np.exp(theta[:-1]), float(np.exp(theta[-1])))

    def _check(self, X: FloatArray, name: str) -> FloatArray:
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.dim:
            raise ValueError(f"{name} must have shape (n, {self.dim}), got {X.shape}")
        return X

    def scaled_sqdist(self, X: FloatArray, Y: FloatArray | None = None) -> FloatArray:
        """``(n, m)`` matrix of ``r^2`` between rows of ``X`` and ``Y`` (``Y = X`` when omitted)."""
        Xs = self._check(X, "X") / self.lengthscales
        Ys = Xs if Y is None else self._check(Y, "Y") / self.lengthscales
        # |a - b|^2 = |a|^2 + |b|^2 - 2 a.b, clipped at 0 against rounding.
        r2 = (Xs * Xs).sum(1)[:, None] + (Ys * Ys).sum(1)[None, :] - 2.0 * (Xs @ Ys.T)
        np.maximum(r2, 0.0, out=r2)
        if Y is None:
            np.fill_diagonal(r2, 0.0)
        return r2

    def __call__(self, X: FloatArray, Y: FloatArray | None = None) -> FloatArray:
        """Kernel matrix.

        Args:
            X: ``(n, d)`` inputs.
            Y: ``(m, d)`` inputs, or ``None`` for ``Y = X``.

        Returns:
            ``(n, m)`` (or ``(n, n)``) covariances.
        """
        return self.from_sqdist(self.scaled_sqdist(X, Y))

    def from_sqdist(self, r2: FloatArray) -> FloatArray:
        """Kernel values from scaled squared distances ``r2`` (any shape)."""
        r = np.sqrt(r2)
        return self.signal_variance * (1.0 + _SQRT5 * r + (5.0 / 3.0) * r2) * np.exp(-_SQRT5 * r)

    def cross_with_grad(self, X: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Cross-covariances and the factor of their gradient in the query points.

        ``dk(X_i, P_a)/dP_aj = G_ia (P_aj - X_ij) / l_j^2`` with
        ``G = -(5/3) sigma_f^2 (1 + sqrt5 r) exp(-sqrt5 r)``.

        Args:
            X: ``(n, d)`` training inputs.
            P: ``(m, d)`` query points.

        Returns:
            ``K`` ``(n, m)`` and ``G`` ``(n, m)``.
        """
        r2 = self.scaled_sqdist(X, P)
        r = np.sqrt(r2)
        e = np.exp(-_SQRT5 * r)
        K = self.signal_variance * (1.0 + _SQRT5 * r + (5.0 / 3.0) * r2) * e
        G = -(5.0 / 3.0) * self.signal_variance * (1.0 + _SQRT5 * r) * e
        return K, G

    def diag(self, X: FloatArray) -> FloatArray:
        """``(n,)`` prior variances ``k(x, x) = sigma_f^2``."""
        X = self._check(X, "X")
        return np.full(X.shape[0], self.signal_variance)

    def gram(self, X: FloatArray) -> tuple[FloatArray, _GramCache]:
        """Kernel matrix of ``X`` with the pieces :meth:`grad_traces` needs.

        Args:
            X: ``(n, d)`` inputs.

        Returns:
            ``K`` ``(n, n)`` and an opaque cache for :meth:`grad_traces`.
        """
        X = self._check(X, "X")
        r2 = self.scaled_sqdist(X)
        r = np.sqrt(r2)
        e = np.exp(-_SQRT5 * r)
        K = self.signal_variance * (1.0 + _SQRT5 * r + (5.0 / 3.0) * r2) * e
        # dk/dlog l_i = sigma_f^2 (5/3) (1 + sqrt5 r) exp(-sqrt5 r) (x_i - x'_i)^2 / l_i^2 = common * D_i
        common = self.signal_variance * (5.0 / 3.0) * (1.0 + _SQRT5 * r) * e
        return K, _GramCache(X / self.lengthscales, K, common)

    def grad_traces(self, cache: _GramCache, W: FloatArray) -> FloatArray:
        """``tr(W dK/dtheta_j)`` for every log parameter, without forming ``dK/dtheta_j``.

        For symmetric ``W`` and ``dK/dlog l_i = C * D_i`` with ``D_i[a, b] = (xs_ai - xs_bi)^2``,
        ``sum(W * C * D_i) = 2 sum_a xs_ai^2 s_a - 2 xs_i . (W C) xs_i`` with ``s = (W * C) 1``, which is
        one ``(n, n) x (n, d)`` product instead of ``d`` elementwise ``(n, n)`` passes.

        Args:
            cache: From :meth:`gram` on the same inputs.
            W: ``(n, n)`` symmetric matrix.

        Returns:
            ``(d + 1,)``: lengthscale traces, then the signal-variance trace ``tr(W K)``.
        """
        WC = W * cache.common
        xs = cache.xs
        s = WC.sum(axis=1)
        ls = 2.0 * (xs * xs * s[:, None]).sum(axis=0) - 2.0 * (xs * (WC @ xs)).sum(axis=0)
        return np.append(ls, float((W * cache.K).sum()))


@dataclass(frozen=True, eq=False)
class _GramCache:
    """Intermediates of :meth:`Matern52.gram`: scaled inputs ``(n, d)``, ``K`` and ``C`` ``(n, n)``."""

    xs: FloatArray
    K: FloatArray
    common: FloatArray
