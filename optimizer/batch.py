"""One batch (a wafer) of distinct points by GP-UCB with hallucinated observations (docs/algorithm.md §3).

GP-BUCB (Desautels et al. 2014): points are chosen one at a time; after each pick the GP is conditioned
on the pick with its own posterior mean as the "observation". The mean is unchanged, the std shrinks
around the pick, so the next pick goes elsewhere. Hyperparameters stay fixed within the batch
(``condition_on``, O(n^2) per pick). ``UcbSettings.paper_compat`` instead refits the hyperparameters on
real + hallucinated data after every pick, as the authors' code does (docs/algorithm.md §3).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from optimizer.acquisition import UcbAcquisition, beta
from optimizer.gp import GaussianProcess
from optimizer.maximize import ranked_maxima
from optimizer.settings import GpFitSettings, UcbSettings
from optimizer.signal import NOISE_VARIANCE_MAX, can_judge, sees_signal
from optimizer.space import sobol_points
from optimizer.types import FloatArray

#: Two points closer than this (max-norm, unit cube) count as the same point.
DUPLICATE_TOL = 1e-6
#: Best observed points added to the acquisition candidates.
N_SEED_POINTS = 5


def propose_batch(
    X: FloatArray,
    y: FloatArray,
    bounds: FloatArray,
    q: int,
    rng: np.random.Generator,
    *,
    pending: FloatArray | None = None,
    ucb: UcbSettings | None = None,
    gp: GaussianProcess | None = None,
    n_candidates: int = 2048,
    n_polish: int = 10,
    no_signal_fallback: bool = True,
) -> FloatArray:
    """``q`` distinct points chosen by GP-BUCB.

    When the fitted model sees no signal (:func:`optimizer.signal.sees_signal`), and
    ``no_signal_fallback`` is on, the batch is instead the first ``q`` points of a scrambled Sobol
    sequence (skipping pending points' near-copies): a flat model's upper confidence bound would only
    send the batch to the corners of the box. With fewer points than that test needs
    (:func:`optimizer.signal.can_judge`: after a single wafer of 5) the paper's model is used as is.

    Args:
        X: ``(n, d)`` observed points, physical units, inside ``bounds`` (``n >= 1``).
        y: ``(n,)`` observed values (higher is better), finite.
        bounds: ``(d, 2)`` rows of ``[low, high]``.
        q: Batch size (>= 1).
        rng: Source of randomness (hyperparameter restarts, Sobol candidates).
        pending: ``(m, d)`` points already chosen but not yet observed (robots still being tuned);
            they are hallucinated first and never proposed again.
        ucb: Exploration schedule; ``t`` is ``n`` (real observations) and ``d`` the dimension.
        gp: A model whose hyperparameters warm-start the fit (and whose fit settings are used); it is
            not modified. Default: a fresh :class:`GaussianProcess`.
        n_candidates: Sobol candidates of the acquisition maximiser.
        n_polish: L-BFGS-B polish starts of the acquisition maximiser.
        no_signal_fallback: Space-filling points when the model sees no signal (see above).

    Returns:
        ``(q, d)`` points, physical units, inside ``bounds``, pairwise distinct and distinct from
        ``pending`` (max-norm distance > 1e-6 of the range).

    Raises:
        ValueError: on bad shapes, non-finite values, points outside ``bounds`` or bad ``q``.
    """
    settings = ucb if ucb is not None else UcbSettings()
    if not isinstance(settings, UcbSettings):
        raise ValueError(f"ucb must be UcbSettings, got {type(settings).__name__}")
    if isinstance(q, bool) or not isinstance(q, int | np.integer) or q < 1:
        raise ValueError(f"q must be a positive integer, got {q!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if gp is not None and not isinstance(gp, GaussianProcess):
        raise ValueError(f"gp must be a GaussianProcess, got {type(gp).__name__}")
    lo, span = _check_bounds(bounds)
    d = lo.size
    U = _to_unit(X, lo, span, "X")
    if U.shape[0] < 1:
        raise ValueError("propose_batch needs at least one observation; use an initial design instead")
    y = np.asarray(y, dtype=float)
    if y.shape != (U.shape[0],):
        raise ValueError(f"y must have shape ({U.shape[0]},) to match X, got {y.shape}")
    if not np.all(np.isfinite(y)):
        i = int(np.argmax(~np.isfinite(y)))
        raise ValueError(f"y[{i}] is {y[i]}; rewards must be finite")
    U_pend = np.zeros((0, d)) if pending is None else _to_unit(pending, lo, span, "pending")

    # Too few points to tell signal from noise (optimizer.signal.can_judge, fewer than 6): the paper's
    # model, whose noise explains at most half of the variance, and no fallback.
    judge = no_signal_fallback and can_judge(int(U.shape[0]))
    default_fit = (
        GpFitSettings(noise_variance_bounds=(1e-6, NOISE_VARIANCE_MAX)) if judge else GpFitSettings()
    )
    fit_settings = gp.settings if gp else default_fit
    model = GaussianProcess(gp.hyperparameters if gp is not None else None, settings=fit_settings)
    model.fit(U, y, rng=rng)
    if judge and not sees_signal(model):
        fill = [p for p in sobol_points(max(64, 4 * q), d, rng) if not _near_any(p, [*U_pend])]
        return np.clip(lo + np.array(fill[:q]) * span, lo, lo + span)
    beta_t = beta(int(U.shape[0]), d, settings)
    seeds = U[np.argsort(-y, kind="stable")[:N_SEED_POINTS]]

    def hallucinate(m: GaussianProcess, P: FloatArray) -> GaussianProcess:
        if P.shape[0] == 0:
            return m
        mu = m.predict_mean(P)
        if not settings.paper_compat:
            return m.condition_on(P, mu)
        assert m.X_train_ is not None and m.y_train_ is not None  # predict_mean above needs a fit
        X_all = np.vstack([m.X_train_, P])
        y_all = np.concatenate([m.y_train_, mu])
        return GaussianProcess(m.hyperparameters, settings=m.settings).fit(X_all, y_all, rng=rng)

    model = hallucinate(model, U_pend)
    taken = [*U_pend]
    picks: list[FloatArray] = []
    for _ in range(q):
        acq = UcbAcquisition(model, beta_t, variance=settings.paper_compat)
        points, _ = ranked_maxima(
            acq,
            d,
            rng,
            n_candidates=n_candidates,
            n_polish=n_polish,
            x_seeds=seeds,
            f_grad=acq.value_and_grad,
        )
        pick = next((p for p in points if not _near_any(p, taken)), None)
        if pick is None:  # every candidate collides: fall back to a fresh uniform point
            pick = next(p for p in rng.random((64, d)) if not _near_any(p, taken))
        picks.append(pick)
        taken.append(pick)
        model = hallucinate(model, pick[None, :])
    return np.clip(lo + np.array(picks) * span, lo, lo + span)


def _near_any(p: FloatArray, others: list[FloatArray]) -> bool:
    return any(float(np.max(np.abs(p - o))) <= DUPLICATE_TOL for o in others)


def _check_bounds(bounds: Any) -> tuple[FloatArray, FloatArray]:
    b = np.asarray(bounds, dtype=float)
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise ValueError(f"bounds must have shape (d, 2), got {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(b[:, 1] <= b[:, 0]):
        raise ValueError(f"bounds must be finite with low < high in every row, got {b.tolist()}")
    return b[:, 0], b[:, 1] - b[:, 0]


def _to_unit(X: Any, lo: FloatArray, span: FloatArray, name: str) -> FloatArray:
    A = np.asarray(X, dtype=float)
    if A.ndim == 1 and A.size == lo.size:
        A = A[None, :]
    if A.ndim != 2 or A.shape[1] != lo.size:
        raise ValueError(f"{name} must have shape (n, {lo.size}), got {np.shape(X)}")
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{name} contains NaN or inf")
    U = (A - lo) / span
    tol = 1e-9
    out = np.argwhere((U < -tol) | (U > 1 + tol))
    if out.size:
        i, j = out[0]
        raise ValueError(
            f"{name}[{i}, {j}] = {A[i, j]:.6g} is outside its bounds [{lo[j]:.6g}, {lo[j] + span[j]:.6g}]"
        )
    return np.clip(U, 0.0, 1.0)
