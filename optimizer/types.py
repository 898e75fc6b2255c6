"""Array aliases and the model interface shared by the optimizer modules."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from optimizer.gp import GpHyperparameters

#: A float64 array of any shape.
FloatArray = npt.NDArray[np.float64]

#: A trial's fidelity by name (``optimizer.fidelity.FIDELITY_NAMES``).
FidelityName = Literal["simulated", "physical"]
#: What ``ControllerSearch.tell`` takes as ``fidelity``: a name or a code (``optimizer.fidelity.SIMULATED``
#: = 0, ``PHYSICAL`` = 1) for all the trials told, or one per trial.
FidelityLike = FidelityName | int | Sequence[FidelityName | int] | npt.NDArray[Any]


class PosteriorModel(Protocol):
    """What the controller search's proposal rules read of a fitted model of the physical reward.

    Met by :class:`optimizer.gp.GaussianProcess` and by :class:`optimizer.fidelity.PhysicalPosterior`
    (the physical fidelity of a cross-fidelity model). Inputs are in the unit cube, outputs in the
    reward's units.
    """

    @property
    def X_train_(self) -> FloatArray | None:
        """``(n, d)`` training inputs of the reward modelled."""

    @property
    def y_train_(self) -> FloatArray | None:
        """``(n,)`` their rewards."""

    @property
    def y_mean_(self) -> float:
        """Standardisation mean."""

    @property
    def y_std_(self) -> float:
        """Standardisation std."""

    @property
    def n_train(self) -> int:
        """Training points of the reward modelled."""

    @property
    def hyperparameters(self) -> GpHyperparameters | None:
        """Lengthscales, signal and noise variance (standardised units)."""

    def predict(self, X: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Posterior mean and latent std."""

    def predict_mean(self, X: FloatArray) -> FloatArray:
        """Posterior mean."""

    def predict_with_grad(self, X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Mean, std and their gradients in the points."""

    def sample_posterior(self, X: FloatArray, rng: np.random.Generator, n_samples: int = 1) -> FloatArray:
        """Joint posterior draws ``(n_samples, m)``."""
