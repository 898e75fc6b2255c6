"""Bounded training set of the contextual controller GP (docs/algorithm.md §4, ``ControllerSearchSettings``).

A campaign accumulates up to ~5,000 controller trials; an exact GP on all of them is too slow to refit
between trials, so each robot's model uses at most ``max_points`` of them, picked by relevance to the
robot being tuned:

1. all of the robot's own trials (if there are more than the cap: the best half, then the latest);
2. trials of the nearest morphologies (Euclidean distance in the unit cube), ``nearest_fraction`` of
   the cap: they carry the local shape of the reward around this morphology;
3. the campaign's best trials, ``best_fraction`` of the cap: they tell the model where good
   controllers are;
4. a uniform random fill of the rest: global coverage, so the morphology lengthscales stay learnable.

The hyperparameter MAP sees at most ``fit_max_points`` of the selected points: the own trials, then a
random subset of the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optimizer.types import FloatArray


@dataclass(frozen=True, eq=False)
class TrainingSelection:
    """Indices chosen by :func:`select_training_set`.

    Attributes:
        own: Indices into the robot's own trials.
        shared: Indices into the shared (other robots') trials.
        fit_subset: Indices into the concatenation ``[own, shared]`` used for the hyperparameter MAP.
    """

    own: np.ndarray
    shared: np.ndarray
    fit_subset: np.ndarray

    @property
    def size(self) -> int:
        """Number of selected points."""
        return int(self.own.size + self.shared.size)


def select_training_set(
    *,
    own_y: FloatArray,
    shared_context: FloatArray,
    shared_y: FloatArray,
    context: FloatArray,
    max_points: int,
    fit_max_points: int,
    nearest_fraction: float,
    best_fraction: float,
    rng: np.random.Generator,
) -> TrainingSelection:
    """Pick at most ``max_points`` trials for the GP (rules in the module docstring).

    Args:
        own_y: ``(n_own,)`` rewards of the robot's own trials (in telling order).
        shared_context: ``(m, c)`` unit-cube contexts (morphologies) of the shared trials.
        shared_y: ``(m,)`` rewards of the shared trials.
        context: ``(c,)`` unit-cube context of this robot.
        max_points: Cap on the selection.
        fit_max_points: Cap on ``fit_subset``.
        nearest_fraction: Share of the cap for the nearest morphologies' trials.
        best_fraction: Share of the cap for the best shared trials.
        rng: Source of the random fill and of the fit subset.

    Returns:
        The selection; ``own`` and ``shared`` are sorted ascending.
    """
    own_y = np.asarray(own_y, dtype=float)
    shared_y = np.asarray(shared_y, dtype=float)
    n_own, m = own_y.size, shared_y.size
    if n_own <= max_points:
        own = np.arange(n_own)
    else:
        best = np.argsort(-own_y, kind="stable")[: max_points // 2]
        latest = np.setdiff1d(np.arange(n_own), best)[-(max_points - best.size) :]
        own = np.union1d(best, latest)
    room = max_points - own.size
    if m <= room:
        shared = np.arange(m)
    else:
        taken = np.zeros(m, dtype=bool)
        dist = np.linalg.norm(
            np.asarray(shared_context, dtype=float) - np.asarray(context, dtype=float), axis=1
        )
        n_near = min(room, round(nearest_fraction * max_points))
        taken[np.argsort(dist, kind="stable")[:n_near]] = True
        n_best = min(room - n_near, round(best_fraction * max_points))
        if n_best > 0:
            rest = np.flatnonzero(~taken)
            taken[rest[np.argsort(-shared_y[rest], kind="stable")[:n_best]]] = True
        n_fill = room - int(taken.sum())
        if n_fill > 0:
            rest = np.flatnonzero(~taken)
            taken[rng.choice(rest, size=n_fill, replace=False)] = True
        shared = np.flatnonzero(taken)
    n_sel = own.size + shared.size
    if n_sel <= fit_max_points:
        fit = np.arange(n_sel)
    else:
        k_own = min(own.size, fit_max_points)
        others = np.arange(own.size, n_sel)
        n_pick = fit_max_points - k_own
        pick = rng.choice(others, size=n_pick, replace=False) if n_pick > 0 else np.zeros(0, dtype=int)
        fit = np.sort(np.concatenate([np.arange(k_own), pick.astype(int)]))
    return TrainingSelection(own=own, shared=shared, fit_subset=fit.astype(int))
