"""Inner optimiser of the acquisition: quasi-random screening, then a gradient polish (docs/algorithm.md §5).

``f`` is vectorised: it maps ``(m, d)`` unit-cube points to ``(m,)`` values (higher is better). The
polish runs L-BFGS-B on all starts at once, on the sum of their values (the starts are independent,
so the sum's gradient separates; BoTorch's ``gen_candidates_scipy`` does the same), with forward
differences evaluated in one batched call of ``f`` per gradient. One call then costs about one
``predict`` of ``n_polish x (d + 1)`` points, which is what keeps ``ask()`` fast.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from scipy.optimize import minimize

from optimizer.space import sobol_points
from optimizer.types import FloatArray

#: Forward-difference step in unit-cube coordinates.
FD_STEP = 1e-6
_VERY_LOW = -1e300


def maximize_acquisition(
    f: Callable[[FloatArray], FloatArray],
    d: int,
    rng: np.random.Generator,
    *,
    fixed: Mapping[int, float] | None = None,
    n_candidates: int = 2048,
    n_polish: int = 10,
    x_seeds: FloatArray | None = None,
    maxiter: int = 100,
    f_grad: Callable[[FloatArray], tuple[FloatArray, FloatArray]] | None = None,
    box: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Maximise ``f`` over the unit cube with some coordinates held fixed.

    Args:
        f: Vectorised objective, ``(m, d) -> (m,)``; non-finite values count as -inf.
        d: Dimension of the points ``f`` takes.
        rng: Source of the Sobol scrambling.
        fixed: ``{dim: value}`` coordinates held constant (the context, e.g. the morphology), values
            in ``[0, 1]``.
        n_candidates: Scrambled-Sobol candidates over the free dimensions.
        n_polish: Best candidates polished by L-BFGS-B (bounds ``[0, 1]``); 0 skips the polish.
        x_seeds: ``(k, d)`` extra candidates (e.g. the best observed points); their fixed coordinates
            are overwritten and they are clipped into the cube.
        maxiter: L-BFGS-B iteration cap.
        f_grad: Optional ``(m, d) -> ((m,), (m, d))`` values and gradients of ``f``; the polish then
            uses them instead of forward differences (about ``d`` times fewer kernel evaluations).
        box: Optional ``(lower (d,), upper (d,))`` sub-box of the unit cube to search (a trust region);
            the screening candidates, the seeds and the polish all stay inside it. Fixed coordinates
            ignore it.

    Returns:
        ``(d,)`` the best point found, in the unit cube, with the fixed coordinates set.

    Raises:
        ValueError: on bad ``d``, ``fixed`` or ``x_seeds``, or if ``f`` returns the wrong shape.
    """
    points, _ = ranked_maxima(
        f,
        d,
        rng,
        fixed=fixed,
        n_candidates=n_candidates,
        n_polish=n_polish,
        x_seeds=x_seeds,
        maxiter=maxiter,
        f_grad=f_grad,
        box=box,
    )
    return points[0]


def ranked_maxima(
    f: Callable[[FloatArray], FloatArray],
    d: int,
    rng: np.random.Generator,
    *,
    fixed: Mapping[int, float] | None = None,
    n_candidates: int = 2048,
    n_polish: int = 10,
    x_seeds: FloatArray | None = None,
    maxiter: int = 100,
    f_grad: Callable[[FloatArray], tuple[FloatArray, FloatArray]] | None = None,
    box: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Like :func:`maximize_acquisition`, but return every evaluated point ranked best first.

    The polished points come first, then the remaining screened candidates, each group sorted by
    value; callers that must avoid duplicates (``batch.propose_batch``) walk down this list.

    Returns:
        ``points`` ``(r, d)`` and ``values`` ``(r,)``, best first.
    """
    if isinstance(d, bool) or not isinstance(d, int | np.integer) or d < 1:
        raise ValueError(f"d must be a positive integer, got {d!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    for name, value in (("n_candidates", n_candidates), ("n_polish", n_polish), ("maxiter", maxiter)):
        if (
            isinstance(value, bool)
            or not isinstance(value, int | np.integer)
            or value < (1 if name != "n_polish" else 0)
        ):
            raise ValueError(
                f"{name} must be a {'non-negative' if name == 'n_polish' else 'positive'} integer, got {value!r}"
            )
    fixed_dims, fixed_vals = _check_fixed(fixed, d)
    free = np.setdiff1d(np.arange(d), fixed_dims)
    lower, upper = _check_box(box, d)
    lo, hi = lower[free], upper[free]
    base = np.zeros(d)
    base[fixed_dims] = fixed_vals

    def full(U_free: FloatArray) -> FloatArray:
        P = np.repeat(base[None, :], U_free.shape[0], axis=0)
        P[:, free] = U_free
        return P

    def evaluate(P: FloatArray) -> FloatArray:
        v = np.asarray(f(P), dtype=float)
        if v.shape != (P.shape[0],):
            raise ValueError(
                f"acquisition returned shape {v.shape} for {P.shape[0]} points; expected ({P.shape[0]},)"
            )
        return np.where(np.isfinite(v), v, _VERY_LOW)

    if free.size == 0:
        P = base[None, :]
        return P, evaluate(P)

    cands = lo + (hi - lo) * sobol_points(int(n_candidates), int(free.size), rng)
    if x_seeds is not None:
        seeds = np.asarray(x_seeds, dtype=float)
        if seeds.ndim == 1:
            seeds = seeds[None, :]
        if seeds.ndim != 2 or seeds.shape[1] != d:
            raise ValueError(f"x_seeds must have shape (k, {d}), got {np.shape(x_seeds)}")
        seeds = seeds[np.all(np.isfinite(seeds), axis=1)]
        cands = np.vstack([cands, np.clip(seeds[:, free], lo, hi)])
    values = evaluate(full(cands))
    order = np.argsort(-values, kind="stable")
    n_start = min(n_polish, cands.shape[0])
    if n_start == 0:
        return full(cands[order]), values[order]

    starts, start_vals = cands[order[:n_start]], values[order[:n_start]]
    value_and_grad = None
    if f_grad is not None:

        def value_and_grad(P: FloatArray) -> tuple[FloatArray, FloatArray]:
            v, g = f_grad(P)
            v, g = np.asarray(v, dtype=float), np.asarray(g, dtype=float)
            if v.shape != (P.shape[0],) or g.shape != P.shape:
                raise ValueError(f"f_grad returned shapes {v.shape}, {g.shape} for points of shape {P.shape}")
            ok = np.isfinite(v) & np.all(np.isfinite(g), axis=1)
            return np.where(ok, v, _VERY_LOW), np.where(ok[:, None], g, 0.0)[:, free]

    polished, polished_vals = _polish(evaluate, full, starts, maxiter, value_and_grad, lo, hi)
    better = polished_vals > start_vals  # the joint search may trade one start for another
    polished = np.where(better[:, None], polished, starts)
    polished_vals = np.where(better, polished_vals, start_vals)
    rank = np.argsort(-polished_vals, kind="stable")
    rest = order[n_start:]
    points = np.vstack([full(polished[rank]), full(cands[rest])])
    return points, np.concatenate([polished_vals[rank], values[rest]])


def _polish(
    evaluate: Callable[[FloatArray], FloatArray],
    full: Callable[[FloatArray], FloatArray],
    starts: FloatArray,
    maxiter: int,
    value_and_grad: Callable[[FloatArray], tuple[FloatArray, FloatArray]] | None = None,
    lo: FloatArray | None = None,
    hi: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Joint L-BFGS-B on ``-sum_j f(x_j)`` over ``p`` starts ``(p, k)`` inside ``[lo, hi]`` (default the
    unit cube); returns points and values."""
    p, k = starts.shape
    eye = np.eye(k)
    lo = np.zeros(k) if lo is None else lo
    hi = np.ones(k) if hi is None else hi

    def objective(v: FloatArray) -> tuple[float, FloatArray]:
        X = np.clip(v.reshape(p, k), lo, hi)
        if value_and_grad is not None:
            f0, g = value_and_grad(full(X))
            return -float(f0.sum()), -g.ravel()
        step = np.where(X + FD_STEP > hi, -FD_STEP, FD_STEP)  # stay inside at the upper bound
        pert = X[:, None, :] + step[:, None, :] * eye[None, :, :]  # (p, k, k)
        vals = evaluate(full(np.vstack([X, pert.reshape(p * k, k)])))
        f0, fk = vals[:p], vals[p:].reshape(p, k)
        grad = (fk - f0[:, None]) / step
        return -float(f0.sum()), -grad.ravel()

    res = minimize(
        objective,
        starts.ravel(),
        jac=True,
        method="L-BFGS-B",
        bounds=[(float(a), float(b)) for a, b in zip(np.tile(lo, p), np.tile(hi, p), strict=True)],
        options={"maxiter": maxiter},
    )
    X = np.clip(res.x.reshape(p, k), lo, hi)
    return X, evaluate(full(X))


def _check_fixed(fixed: Mapping[int, float] | None, d: int) -> tuple[np.ndarray, FloatArray]:
    if fixed is None:
        return np.zeros(0, dtype=int), np.zeros(0)
    if not isinstance(fixed, Mapping):
        raise ValueError(f"fixed must be a mapping {{dim: value}}, got {type(fixed).__name__}")
    dims, vals = [], []
    for key, value in fixed.items():
        if isinstance(key, bool) or not isinstance(key, int | np.integer) or not 0 <= key < d:
            raise ValueError(f"fixed dimension {key!r} is not an integer in [0, {d})")
        v = float(value)
        if not np.isfinite(v) or not 0.0 <= v <= 1.0:
            raise ValueError(f"fixed value of dimension {key} is {value!r}; must be in [0, 1]")
        dims.append(int(key))
        vals.append(v)
    return np.array(dims, dtype=int), np.array(vals)


def _check_box(box: tuple[FloatArray, FloatArray] | None, d: int) -> tuple[FloatArray, FloatArray]:
    if box is None:
        return np.zeros(d), np.ones(d)
    try:
        lower, upper = (np.asarray(b, dtype=float) for b in box)
    except (TypeError, ValueError) as exc:
        raise ValueError("box must be a (lower, upper) pair of arrays") from exc
    if lower.shape != (d,) or upper.shape != (d,):
        raise ValueError(f"box bounds must have shape ({d},), got {lower.shape} and {upper.shape}")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ValueError("box bounds must be finite")
    if np.any(lower < 0.0) or np.any(upper > 1.0) or np.any(lower > upper):
        raise ValueError("box must satisfy 0 <= lower <= upper <= 1")
    return lower, upper
