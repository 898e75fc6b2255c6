"""A trust region for one robot's controller search (after TuRBO, Eriksson et al., NeurIPS 2019).

The acquisition of :class:`optimizer.engine.ControllerSearch` is maximised inside a box around the
robot's incumbent rather than over the whole controller box. With few trials in 6-11 dimensions a GP's
posterior variance is largest at the corners of the box, far from every observation, so an
unrestricted GP-UCB proposes corners long before the model knows anything about them (on a physical
stand also the most violent controllers). The box:

- is centred on the incumbent (the best own trial, or the model's best guess at this morphology
  before the robot has any);
- has side ``length * w_i`` along controller dimension ``i``, with ``w`` the fitted lengthscales of
  the controller dimensions divided by their geometric mean (long where the model is smooth), clipped
  to the unit cube;
- doubles after ``success_tol`` improvements in a row and halves after ``failure_tol`` trials without
  one (capped at ``length_max``; below ``length_min`` it starts over at ``length_init``).

Units: the unit cube of the controller space. No I/O, numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from optimizer.types import FloatArray

#: Relative improvement over the incumbent that counts as a success (TuRBO's 1e-3).
SUCCESS_MARGIN = 1e-3


@dataclass
class TrustRegion:
    """The mutable state of one robot's trust region.

    Attributes:
        length: Current side length (before the lengthscale weights), unit-cube units.
        length_init: Starting (and restarting) side length.
        length_min: Below this the region starts over at ``length_init``.
        length_max: Cap on the side length.
        success_tol: Improvements in a row that double the length.
        failure_tol: Trials without improvement in a row that halve it.
        best: Best reward told so far (``-inf`` before any).
        n_success: Current run of improvements.
        n_failure: Current run of non-improvements.
    """

    length: float
    length_init: float
    length_min: float
    length_max: float
    success_tol: int
    failure_tol: int
    best: float = -math.inf
    n_success: int = 0
    n_failure: int = 0

    def tell(self, y: float) -> None:
        """Update the length with one new reward of this robot."""
        if not math.isfinite(self.best):
            self.best = float(y)
            return
        if y > self.best + SUCCESS_MARGIN * abs(self.best):
            self.n_success, self.n_failure = self.n_success + 1, 0
        else:
            self.n_success, self.n_failure = 0, self.n_failure + 1
        self.best = max(self.best, float(y))
        if self.n_success >= self.success_tol:
            self.length = min(2.0 * self.length, self.length_max)
            self.n_success = 0
        elif self.n_failure >= self.failure_tol:
            self.length /= 2.0
            self.n_failure = 0
            if self.length < self.length_min:
                self.length = self.length_init

    def box(self, center: FloatArray, lengthscales: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(lower, upper)`` of the region around ``center`` (both ``(d,)``, inside the unit cube).

        Args:
            center: ``(d,)`` incumbent, unit cube.
            lengthscales: ``(d,)`` fitted lengthscales of the same dimensions.
        """
        ls = np.asarray(lengthscales, dtype=float)
        weights = ls / math.exp(float(np.mean(np.log(ls))))
        half = 0.5 * self.length * weights
        c = np.clip(np.asarray(center, dtype=float), 0.0, 1.0)
        return np.clip(c - half, 0.0, 1.0), np.clip(c + half, 0.0, 1.0)
