"""Hierarchical test functions of the benchmark suite (``fabloop bench suite``, issue 16).

Each family is a function ``f(m, c)`` of a morphology ``m`` in ``[0, 1]^d_m`` and a controller ``c``
in ``[0, 1]^d_c``, to be maximised, written so that its maximum value ``f*`` and its maximiser
``(m*, c*)`` are known in closed form. An *instance* of a family draws its constants (optimum
location, rotation, scales) from ``numpy.random.default_rng([family index, instance])``; the suite uses
the run seed as the instance, so the median over seeds is also a median over instances.

Families (joint vector ``z = [m, c]``, ``d = d_m + d_c``, ``q(z) = (z - z*)^T A (z - z*)`` with ``A``
a random rotation of positive scales):

``smooth`` (2 + 4)
    ``exp(-q)``: one smooth hill; the rotation couples morphology and controller.
``multimodal`` (3 + 6)
    ``mean_i h(t_i)`` with ``t = R (z - z*)`` and ``h(t) = exp(-t^2 / 0.245) (0.6 + 0.4 cos(5 pi t))``:
    rings of local maxima around the global one (each ``h <= 1``, equal to 1 only at ``t = 0``).
``sparse`` (3 + 6)
    a narrow Gaussian spike (sd 0.07) on a weak broad hill (height 0.15, sd 0.45): a flat
    landscape with one small target.
``moving`` (3 + 6)
    ``exp(-|m - m*|^2 / 0.245) exp(-|c - c*(m)|^2 / 0.045)`` with ``c*(m) = 0.5 + 0.3 sin(2 pi W m + phi)``:
    the best controller moves with the morphology.
``noisy`` (3 + 8)
    ``exp(-q)`` observed with Gaussian noise of sd 0.1 (regret is measured on the noise-free value).
``bound`` (2 + 6)
    ``exp(-q)`` with half of the coordinates of ``z*`` (at least one of ``m*`` and two of ``c*``) on
    a bound of the box.
``interior`` (3 + 8)
    ``g + 0.6 h (1 - g)`` with ``g = exp(-q)``, ``z*`` inside ``[0.25, 0.75]^d`` and the corner trap
    ``h = mean_i (2 z_i - 1)^8`` (1 at every corner): corners score 0.6, the optimum 1 is inside.

For every family ``f* = 1``. ``tests/bench/test_suite_functions.py`` checks by dense random
sampling and local optimisation that no point beats ``f*``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

FloatArray = np.ndarray

#: Family name -> (index used in the instance seed, d_m, d_c).
FAMILIES: dict[str, tuple[int, int, int]] = {
    "smooth": (0, 2, 4),
    "multimodal": (1, 3, 6),
    "sparse": (2, 3, 6),
    "moving": (3, 3, 6),
    "noisy": (4, 3, 8),
    "bound": (5, 2, 6),
    "interior": (6, 3, 8),
}
#: Observation noise (sd) of the noisy family.
NOISE_SD = 0.1
#: Uniform points used to estimate the median of a function over the box (the regret's scale).
N_MEDIAN_POINTS = 20_000


@dataclass(frozen=True, eq=False)
class TestFunction:
    """One instance of a family.

    Attributes:
        family: Family name (a key of :data:`FAMILIES`).
        instance: Instance number (the run seed).
        d_m: Morphology dimension.
        d_c: Controller dimension.
        f_star: The maximum value of the noise-free function over the box.
        m_star: ``(d_m,)`` the morphology of the maximum.
        c_star: ``(d_c,)`` the controller of the maximum.
        noise_sd: Standard deviation of the observation noise (0 for a noise-free family).
        fn: Vectorised noise-free function ``(n, d_m), (n, d_c) -> (n,)``.
    """

    __test__ = False  # not a pytest class

    family: str
    instance: int
    d_m: int
    d_c: int
    f_star: float
    m_star: FloatArray
    c_star: FloatArray
    noise_sd: float
    fn: Callable[[FloatArray, FloatArray], FloatArray]

    @property
    def optimum_on_bound(self) -> bool:
        """Whether some coordinate of the maximiser sits on a bound of the box."""
        z = np.concatenate([self.m_star, self.c_star])
        return bool(np.any((z <= 1e-12) | (z >= 1 - 1e-12)))

    def value(self, m: FloatArray, c: FloatArray) -> FloatArray:
        """Noise-free value(s): ``m`` ``(d_m,)`` or ``(n, d_m)``, ``c`` likewise; a float or ``(n,)``."""
        M, C = np.atleast_2d(np.asarray(m, dtype=float)), np.atleast_2d(np.asarray(c, dtype=float))
        out = self.fn(M, C)
        return out if np.ndim(m) > 1 or np.ndim(c) > 1 else out[0]

    def observe(self, m: FloatArray, c: FloatArray, rng: np.random.Generator) -> float:
        """One noisy observation at ``(m, c)`` (noise drawn from ``rng`` only when ``noise_sd > 0``)."""
        f = float(self.value(m, c))
        return f + float(rng.normal(0.0, self.noise_sd)) if self.noise_sd > 0 else f

    def median_value(self) -> float:
        """Median of the noise-free function over uniform points of the box (a fixed sample per instance)."""
        rng = np.random.default_rng([FAMILIES[self.family][0], self.instance, 7])
        Z = rng.random((N_MEDIAN_POINTS, self.d_m + self.d_c))
        return float(np.median(self.fn(Z[:, : self.d_m], Z[:, self.d_m :])))


def _rotation(rng: np.random.Generator, d: int) -> FloatArray:
    """A uniformly random ``d x d`` orthogonal matrix."""
    Q, R = np.linalg.qr(rng.normal(size=(d, d)))
    return Q * np.sign(np.diag(R))


def _quadratic(rng: np.random.Generator, d: int, scale: float) -> FloatArray:
    """``R diag(lambda) R^T`` with log-uniform ``lambda`` in ``scale * [0.5, 2]``."""
    R = _rotation(rng, d)
    lam = scale * np.exp(rng.uniform(np.log(0.5), np.log(2.0), d))
    return (R * lam) @ R.T


def _bowl(A: FloatArray, z_star: FloatArray) -> Callable[[FloatArray], FloatArray]:
    def q(Z: FloatArray) -> FloatArray:
        D = Z - z_star
        return np.einsum("ni,ij,nj->n", D, A, D)

    return q


def _joint(d_m: int, g: Callable[[FloatArray], FloatArray]) -> Callable[[FloatArray, FloatArray], FloatArray]:
    def fn(M: FloatArray, C: FloatArray) -> FloatArray:
        return g(np.hstack([M, C]))

    return fn


def make_function(family: str, instance: int) -> TestFunction:
    """The instance ``instance`` of ``family``.

    Raises:
        ValueError: on an unknown family.
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")
    index, d_m, d_c = FAMILIES[family]
    d = d_m + d_c
    rng = np.random.default_rng([index, int(instance)])
    noise = 0.0
    if family in ("smooth", "noisy", "bound", "interior"):
        lo, hi = (0.25, 0.75) if family == "interior" else (0.2, 0.8)
        z_star = rng.uniform(lo, hi, d)
        if family == "bound":
            on = np.zeros(d, dtype=bool)
            on[rng.choice(d_m)] = True
            on[d_m + rng.choice(d_c, 2, replace=False)] = True
            rest = np.flatnonzero(~on)
            on[rng.choice(rest, d // 2 - 3, replace=False)] = True
            z_star[on] = rng.integers(0, 2, int(on.sum())).astype(float)
        q = _bowl(
            _quadratic(rng, d, {"smooth": 2.0, "noisy": 1.5, "bound": 1.2, "interior": 2.0}[family]), z_star
        )
        if family == "interior":

            def g(Z: FloatArray) -> FloatArray:
                base = np.exp(-q(Z))
                trap = np.mean((2.0 * Z - 1.0) ** 8, axis=1)
                return base + 0.6 * trap * (1.0 - base)

        else:

            def g(Z: FloatArray) -> FloatArray:
                return np.exp(-q(Z))

        noise = NOISE_SD if family == "noisy" else 0.0
        fn = _joint(d_m, g)
    elif family == "multimodal":
        z_star = rng.uniform(0.2, 0.8, d)
        R = _rotation(rng, d)

        def g(Z: FloatArray) -> FloatArray:
            T = (Z - z_star) @ R.T
            return np.mean(np.exp(-(T**2) / 0.245) * (0.6 + 0.4 * np.cos(5.0 * np.pi * T)), axis=1)

        fn = _joint(d_m, g)
    elif family == "sparse":
        z_star = rng.uniform(0.2, 0.8, d)

        def g(Z: FloatArray) -> FloatArray:
            r2 = np.sum((Z - z_star) ** 2, axis=1)
            return (np.exp(-r2 / (2 * 0.07**2)) + 0.15 * np.exp(-r2 / (2 * 0.45**2))) / 1.15

        fn = _joint(d_m, g)
    else:  # moving
        m_star = rng.uniform(0.2, 0.8, d_m)
        W = rng.normal(size=(d_c, d_m))
        W /= np.linalg.norm(W, axis=1, keepdims=True)
        phi = rng.uniform(0, 2 * np.pi, d_c)

        def c_of(M: FloatArray) -> FloatArray:
            return 0.5 + 0.3 * np.sin(2 * np.pi * M @ W.T + phi)

        def fn(M: FloatArray, C: FloatArray) -> FloatArray:
            return np.exp(-np.sum((M - m_star) ** 2, axis=1) / 0.245) * np.exp(
                -np.sum((C - c_of(M)) ** 2, axis=1) / 0.045
            )

        z_star = np.concatenate([m_star, c_of(m_star[None, :])[0]])
    return TestFunction(
        family=family,
        instance=int(instance),
        d_m=d_m,
        d_c=d_c,
        f_star=1.0,
        m_star=z_star[:d_m].copy(),
        c_star=z_star[d_m:].copy(),
        noise_sd=noise,
        fn=fn,
    )
