"""GP-UCB acquisition and its exploration schedule (docs/algorithm.md §5).

Pure functions of posterior moments: the model lives in ``gp.py`` and the inner optimiser in
``maximize.py``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from optimizer.settings import UcbSettings
from optimizer.types import FloatArray

#: The authors' ``nu`` (docs/algorithm.md §5), used when ``UcbSettings.paper_compat`` is set.
PAPER_NU = 0.01


def beta(t: int, d: int, settings: UcbSettings) -> float:
    """The GP-UCB exploration weight ``beta_t`` (the acquisition multiplies ``sqrt(beta_t)``).

    ``"brochu"`` (Brochu, Cora & de Freitas 2010, as in the authors' code):
    ``beta_t = nu * 2 log(t^(d/2 + 2) pi^2 / (3 delta))``; ``"constant"``: ``beta = sqrt_beta^2``;
    ``paper_compat``: Brochu with ``nu = 0.01``.

    Args:
        t: Number of real observations in the GP (>= 1).
        d: Dimension being optimised (3 for the wafer, 8 for the controller).
        settings: The schedule.

    Returns:
        ``beta_t >= 0``.

    Raises:
        ValueError: if ``t < 1`` or ``d < 1``.
    """
    if not isinstance(settings, UcbSettings):
        raise ValueError(f"settings must be UcbSettings, got {type(settings).__name__}")
    for name, value in (("t", t), ("d", d)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if settings.beta_schedule == "constant" and not settings.paper_compat:
        return float(settings.sqrt_beta) ** 2
    nu = PAPER_NU if settings.paper_compat else settings.nu
    # log(t^(d/2+2) pi^2 / (3 delta)), expanded so large t cannot overflow.
    tau = 2.0 * ((d / 2.0 + 2.0) * math.log(t) + math.log(math.pi**2 / (3.0 * settings.delta)))
    return max(nu * tau, 0.0)


def ucb(mean: FloatArray, std: FloatArray, beta_t: float, *, variance: bool = False) -> FloatArray:
    """Upper confidence bound ``mean + sqrt(beta_t) * std`` (or ``* std^2`` with ``variance``).

    Args:
        mean: ``(m,)`` posterior means.
        std: ``(m,)`` posterior (latent) standard deviations, same units as ``mean``.
        beta_t: Exploration weight from :func:`beta`.
        variance: Multiply the variance instead of the std, as the authors' code does
            (``UcbSettings.paper_compat``).

    Returns:
        ``(m,)`` acquisition values (higher is better).
    """
    mean = np.asarray(mean, dtype=float)
    std = np.asarray(std, dtype=float)
    if mean.shape != std.shape:
        raise ValueError(f"mean and std must have the same shape, got {mean.shape} and {std.shape}")
    if not math.isfinite(beta_t) or beta_t < 0:
        raise ValueError(f"beta_t must be finite and >= 0, got {beta_t!r}")
    spread = std * std if variance else std
    return mean + math.sqrt(beta_t) * spread


class UcbAcquisition:
    """Vectorised GP-UCB on a fitted GP, for ``maximize_acquisition(acq, d, rng, f_grad=acq.value_and_grad)``.

    Values are divided by the GP's output std ``y_std_`` (a positive constant: the argmax is the same,
    and the polish sees well-scaled gradients whatever the reward units).

    Args:
        model: A fitted ``optimizer.gp.GaussianProcess`` (anything with ``predict``,
            ``predict_with_grad`` and ``y_std_``).
        beta_t: Exploration weight from :func:`beta`.
        variance: Multiply the variance (``UcbSettings.paper_compat``).
    """

    def __init__(self, model: Any, beta_t: float, *, variance: bool = False) -> None:
        if not math.isfinite(beta_t) or beta_t < 0:
            raise ValueError(f"beta_t must be finite and >= 0, got {beta_t!r}")
        self.model = model
        self.beta_t = float(beta_t)
        self.variance = variance
        self._scale = float(model.y_std_)

    def __call__(self, X: FloatArray) -> FloatArray:
        """``(m,)`` acquisition values of ``(m, d)`` unit-cube points."""
        mean, std = self.model.predict(X)
        return ucb(mean, std, self.beta_t, variance=self.variance) / self._scale

    def value_and_grad(self, X: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Values ``(m,)`` and gradients ``(m, d)`` in the points."""
        mean, std, dmean, dstd = self.model.predict_with_grad(X)
        k = math.sqrt(self.beta_t)
        if self.variance:
            value, grad = mean + k * std * std, dmean + (2.0 * k * std)[:, None] * dstd
        else:
            value, grad = mean + k * std, dmean + k * dstd
        return value / self._scale, grad / self._scale
