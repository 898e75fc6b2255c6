"""Whether a fitted GP can tell points apart, or sees only noise (the robust search's fallback switch).

With few observations of a flat or sparse objective, a GP fitted by MAP either explains the rewards
as noise (fitted noise variance at least the kernel variance) or over-fits them; in both cases its
posterior variance, largest at the corners of the box, is all an upper-confidence bound has to go
on. :func:`sees_signal` says when the model is not worth maximising: then the callers propose
space-filling points instead (``ControllerSearchSettings.no_signal_fallback``, ``propose_batch``).

Signal means either of:

- the fitted kernel variance exceeds the fitted noise variance;
- the best observation is an outlier for iid Gaussian noise: its standardised value is above the
  ``1 - NO_SIGNAL_TAIL / n`` normal quantile (so pure noise passes the test about one time in ten).
  A single lucky hit on a narrow optimum is then followed up rather than explained away.

The fit must be allowed to call everything noise: :data:`NOISE_VARIANCE_MAX` is the upper bound of the
noise variance the robust fits use (standardised units, 1 = all of the rewards' variance).
"""

from __future__ import annotations

import math

import numpy as np

from optimizer.types import PosteriorModel

#: Chance that pure noise counts as signal through its best observation.
NO_SIGNAL_TAIL = 0.1
#: Upper bound of the fitted noise variance in the robust fits, standardised output units.
NOISE_VARIANCE_MAX = 1.5


def can_judge(n: int) -> bool:
    """Whether ``n`` observations can ever pass the outlier test of :func:`sees_signal`.

    Standardised by their own mean and (population) standard deviation, ``n`` values are never more
    than ``sqrt(n - 1)`` above their mean, which stays below the ``1 - NO_SIGNAL_TAIL / n`` quantile up
    to ``n = 5`` (2.00 against 2.05). With so few points a "no signal" verdict is the MAP's prior
    talking, not the data: the wafer level then keeps the paper's model (``propose_batch``).
    """
    return n >= 2 and math.sqrt(n - 1) > _normal_quantile(1.0 - NO_SIGNAL_TAIL / n)


def sees_signal(model: PosteriorModel) -> bool:
    """Whether the fitted ``model`` sees more than noise (see the module docstring).

    ``model`` is a :class:`optimizer.gp.GaussianProcess` or the physical view of a cross-fidelity
    model (:class:`optimizer.fidelity.PhysicalPosterior`: its physical variance and noise, its
    physical trials); a model without training points of the reward sees nothing.
    """
    h = model.hyperparameters
    if h is None or model.y_train_ is None or model.n_train == 0:
        return False
    if h.signal_variance > h.noise_variance:
        return True
    n = model.n_train
    z_best = (float(np.max(model.y_train_)) - model.y_mean_) / model.y_std_
    return bool(z_best > _normal_quantile(1.0 - NO_SIGNAL_TAIL / n))


def _normal_quantile(p: float) -> float:
    from scipy.special import ndtri

    return float(ndtri(p))
