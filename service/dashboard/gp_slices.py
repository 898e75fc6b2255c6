"""Fig. 4 of the paper: slices of the morphology GP's posterior over two leg ratios, the others fixed at
the best morphology's values.

The GP is :class:`optimizer.GaussianProcess` (default fit settings, fixed seed) fitted on (morphology
in the unit cube, best reward) of the campaign's done robots, the pairs the wafer proposals are fitted
on. A MAP fit with restarts takes a second or more on 100 points, so it never runs in a request:
:class:`SliceCache` fits in one background thread, keyed by the campaign's state (its done robots and
their best rewards). A request waits at most ``wait_s`` for a fresh result; otherwise it gets the
campaign's previous slices marked ``stale`` (or ``pending`` the first time), and the next poll picks
the new ones up. Each fit warm-starts from the campaign's previous hyperparameters.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import itertools
import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from optimizer.gp import GaussianProcess, GpHyperparameters
from optimizer.space import Space

log = logging.getLogger(__name__)

#: Grid points per slice axis.
GRID = 25
#: At most this many slices (the paper draws the 3 pairs of its 3 leg ratios).
MAX_SLICES = 3
#: Fewest done robots the GP is fitted on.
MIN_POINTS = 3


def _num(v: float, digits: int = 5) -> float | None:
    """``v`` with ``digits`` significant digits; ``None`` if it is not finite (JSON has no NaN)."""
    return float(f"{v:.{digits}g}") if math.isfinite(v) else None


def _round(a: Any) -> Any:
    """A 1-D or 2-D array as (nested) lists of :func:`_num` values (a smaller JSON)."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1:
        return [_num(v) for v in arr.tolist()]
    return [[_num(v) for v in row] for row in arr.tolist()]


def state_key(
    campaign_id: int,
    morphology_space: Sequence[dict[str, Any]],
    X: Sequence[Sequence[float]],
    y: Sequence[float],
) -> str:
    """A digest of everything the slices depend on."""
    h = hashlib.sha256(repr((campaign_id, list(morphology_space))).encode())
    h.update(np.asarray(X, dtype=float).tobytes())
    h.update(np.asarray(y, dtype=float).tobytes())
    return h.hexdigest()[:32]


def compute_slices(
    morphology_space: Sequence[dict[str, Any]],
    X: Any,
    y: Any,
    *,
    warm_start: GpHyperparameters | None = None,
) -> tuple[dict[str, Any], GpHyperparameters | None]:
    """Fit the morphology GP and evaluate it on the slices through the best morphology.

    Args:
        morphology_space: The campaign's parameter dicts (``name``, ``low``, ``high``, ``unit``).
        X: ``(n, d)`` done robots' morphologies, physical units.
        y: ``(n,)`` their best rewards.
        warm_start: Hyperparameters to start the MAP fit from.

    Returns:
        ``(slices, hyperparameters)``. ``slices`` holds ``available``, ``n``, ``params``, ``best`` (the
        best morphology), ``best_reward`` and ``slices``: for each parameter pair ``x``/``y`` (indices),
        ``fixed`` {index: value}, ``xs``/``ys`` (grid values, physical units), ``mean``/``std``
        ``(GRID, GRID)`` lists indexed ``[iy][ix]``, ``points`` (the robots' projections) and
        ``best``. A one-parameter space gets ``line`` (``xs``, ``mean``, ``std``, ``points``,
        ``values``) instead. ``available`` is False, with a ``reason``, if the fit fails.
    """
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    space = Space.from_dicts(morphology_space)
    d = space.dim
    U = np.atleast_2d(space.to_unit(X)).reshape(-1, d)
    try:
        gp = GaussianProcess(warm_start if warm_start and warm_start.dim == d else None)
        gp.fit(U, y, rng=np.random.default_rng(0))
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        return {"available": False, "reason": f"the GP fit failed: {exc}"}, None
    best_i = int(np.argmax(y))
    best_u = U[best_i]
    params = [
        {"name": p["name"], "low": p["low"], "high": p["high"], "unit": p.get("unit", "")}
        for p in morphology_space
    ]
    lows = np.array([p["low"] for p in params], dtype=float)
    spans = np.array([p["high"] - p["low"] for p in params], dtype=float)
    g = np.linspace(0.0, 1.0, GRID)
    out: dict[str, Any] = {
        "available": True,
        "n": int(y.size),
        "params": params,
        "best": [float(v) for v in X[best_i]],
        "best_reward": float(y[best_i]),
        "slices": [],
    }
    if d == 1:
        mean, std = gp.predict(g[:, None])
        out["line"] = {
            "xs": _round(lows[0] + spans[0] * g),
            "mean": _round(mean),
            "std": _round(std),
            "points": _round(X[:, 0]),
            "values": _round(y),
        }
        return out, gp.hyperparameters
    gx, gy = np.meshgrid(g, g)  # [iy][ix]
    for i, j in itertools.islice(itertools.combinations(range(d), 2), MAX_SLICES):
        Q = np.repeat(best_u[None, :], GRID * GRID, axis=0)
        Q[:, i], Q[:, j] = gx.ravel(), gy.ravel()
        mean, std = gp.predict(Q)
        out["slices"].append(
            {
                "x": i,
                "y": j,
                "fixed": {str(k): float(X[best_i, k]) for k in range(d) if k not in (i, j)},
                "xs": _round(lows[i] + spans[i] * g),
                "ys": _round(lows[j] + spans[j] * g),
                "mean": _round(mean.reshape(GRID, GRID)),
                "std": _round(std.reshape(GRID, GRID)),
                "points": _round(X[:, [i, j]]),
                "best": [float(X[best_i, i]), float(X[best_i, j])],
            }
        )
    return out, gp.hyperparameters


class ModelCache:
    """Display models per campaign state, fitted in one background thread (the GP slices here, the
    learned sim-to-physical correlation in :mod:`service.dashboard.correlation`).

    A fit is a ``compute(warm_start) -> (result, hyperparameters)`` callable; each campaign's next fit
    warm-starts from the hyperparameters of its previous one.

    Args:
        size: States kept (least recently used dropped first).
        name: Name prefix of the fitting thread.
    """

    def __init__(self, size: int = 64, *, name: str = "gp-slices") -> None:
        self.size = size
        self.name = name
        self._lock = threading.Lock()
        self._results: OrderedDict[str, dict[str, Any]] = OrderedDict()
        self._latest: dict[int, dict[str, Any]] = {}
        self._hyper: dict[int, Any] = {}
        self._running: dict[str, concurrent.futures.Future[dict[str, Any]]] = {}
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self.fits = 0

    def _executor(self) -> concurrent.futures.ThreadPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=self.name)
        return self._pool

    def lookup_fit(
        self,
        campaign_id: int,
        key: str,
        compute: Callable[[Any], tuple[dict[str, Any], Any]],
        *,
        wait_s: float = 0.0,
    ) -> dict[str, Any]:
        """The result of state ``key``, or the campaign's latest one marked ``stale`` while it is fitted.

        Returns:
            ``compute``'s result plus ``state`` (the key) and ``fresh`` (False while the current state
            is being fitted; then ``pending`` is True).
        """
        with self._lock:
            done = self._results.get(key)
            if done is not None:
                self._results.move_to_end(key)
                return done
            future = self._running.get(key)
            if future is None:
                future = self._executor().submit(self._fit, campaign_id, key, compute)
                self._running[key] = future
        if wait_s > 0:
            try:
                return future.result(timeout=wait_s)
            except concurrent.futures.TimeoutError:
                pass
        with self._lock:
            latest = self._latest.get(campaign_id)
        if latest is not None:
            return {**latest, "fresh": False, "pending": True}
        return {"available": False, "fresh": False, "pending": True, "reason": "fitting the model…"}

    def _fit(
        self, campaign_id: int, key: str, compute: Callable[[Any], tuple[dict[str, Any], Any]]
    ) -> dict[str, Any]:
        try:
            with self._lock:
                warm = self._hyper.get(campaign_id)
            result, hyper = compute(warm)
        except Exception as exc:  # a display model must never take the page down
            log.exception("%s of campaign %d failed", self.name, campaign_id)
            result, hyper = {"available": False, "reason": f"the GP fit failed: {exc}"}, None
        result = {**result, "state": key, "fresh": True}
        with self._lock:
            self.fits += 1
            self._results[key] = result
            while len(self._results) > self.size:
                self._results.popitem(last=False)
            self._latest[campaign_id] = result
            if hyper is not None:
                self._hyper[campaign_id] = hyper
            self._running.pop(key, None)
        return result

    def is_fresh(self, key: str) -> bool:
        """Whether the result of state ``key`` is computed."""
        with self._lock:
            return key in self._results

    def stored(self, key: str) -> dict[str, Any] | None:
        """The computed result of state ``key``, if it is."""
        with self._lock:
            done = self._results.get(key)
            if done is not None:
                self._results.move_to_end(key)
            return done

    def wait(self, timeout_s: float = 60.0) -> bool:
        """Wait until no fit is running (tests and benchmarks). Returns False on timeout."""
        with self._lock:
            futures = list(self._running.values())
        _done, pending = concurrent.futures.wait(futures, timeout=timeout_s)
        return not pending

    def clear(self) -> None:
        """Forget every result (tests and benchmarks)."""
        self.wait()
        with self._lock:
            self._results.clear()
            self._latest.clear()
            self._hyper.clear()
            self.fits = 0


class SliceCache(ModelCache):
    """The GP slices per campaign state (:func:`compute_slices` in the background thread)."""

    def lookup(
        self,
        campaign_id: int,
        morphology_space: Sequence[dict[str, Any]],
        X: Sequence[Sequence[float]],
        y: Sequence[float],
        *,
        wait_s: float = 0.0,
    ) -> dict[str, Any]:
        """The slices of this campaign state, or the latest ones marked ``stale`` while they are fitted.

        Returns:
            A :func:`compute_slices` result, plus ``state`` (the key) and ``fresh`` (False while the
            current state is being fitted; then ``pending`` is True). Below :data:`MIN_POINTS` robots:
            ``available`` False with a ``reason``.
        """
        n = len(y)
        if n < MIN_POINTS:
            return {
                "available": False,
                "fresh": True,
                "reason": f"the model is drawn once {MIN_POINTS} robots are tuned ({n} so far)",
            }
        key = state_key(campaign_id, morphology_space, X, y)
        space, X_arr, y_arr = list(morphology_space), np.asarray(X), np.asarray(y)

        def compute(warm: Any) -> tuple[dict[str, Any], Any]:
            return compute_slices(space, X_arr, y_arr, warm_start=warm)

        return self.lookup_fit(campaign_id, key, compute, wait_s=wait_s)


#: The process-wide cache.
SLICES = SliceCache()
