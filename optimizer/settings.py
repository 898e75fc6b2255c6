"""Frozen settings records of the optimizer (all defaults docs/algorithm.md §3-§5 describe live here).

Each record validates itself on construction and round-trips through ``to_dict``/``from_dict``
(JSON-ready, unknown keys rejected), so a run is reproducible from ``(settings, seed)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_T = TypeVar("_T", bound="DataclassInstance")


def _from_dict(cls: type[_T], data: Mapping[str, Any]) -> _T:
    if not isinstance(data, Mapping):
        raise ValueError(f"{cls.__name__}.from_dict expects a mapping, got {type(data).__name__}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}; known keys are {sorted(fields)}")
    return cls(**dict(data))


def _positive(name: str, value: Any, *, integer: bool = False, allow_zero: bool = False) -> None:
    kinds = (int,) if integer else (int, float)
    ok = isinstance(value, kinds) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        kind = "integer" if integer else "number"
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite {kind} {bound}, got {value!r}")


@dataclass(frozen=True)
class UcbSettings:
    """GP-UCB exploration schedule (docs/algorithm.md §5).

    Attributes:
        beta_schedule: ``"brochu"``: ``beta_t = nu * 2 log(t^(d/2+2) pi^2 / (3 delta))``;
            ``"constant"``: ``sqrt(beta) = sqrt_beta``.
        nu: Scale of the Brochu schedule (0.1 gives sqrt(beta) of about 1.5-3).
        delta: Confidence parameter of the Brochu schedule, in (0, 1).
        sqrt_beta: The constant ``sqrt(beta)`` of the ``"constant"`` schedule.
        paper_compat: Reproduce the authors' code (docs/algorithm.md §5): Brochu schedule with ``nu = 0.01`` (the
            ``nu`` and ``beta_schedule`` fields are then ignored), the *variance* multiplied instead of
            the standard deviation, and hyperparameters refitted after every hallucinated point.
            (The authors' GPy variance also included the noise: with a variance multiplier that only
            adds a constant, so the latent variance used here gives the same argmax.)
    """

    beta_schedule: Literal["brochu", "constant"] = "brochu"
    nu: float = 0.1
    delta: float = 0.1
    sqrt_beta: float = 2.0
    paper_compat: bool = False

    def __post_init__(self) -> None:
        if self.beta_schedule not in ("brochu", "constant"):
            raise ValueError(f"beta_schedule must be 'brochu' or 'constant', got {self.beta_schedule!r}")
        _positive("nu", self.nu)
        _positive("sqrt_beta", self.sqrt_beta, allow_zero=True)
        if not (
            isinstance(self.delta, int | float) and not isinstance(self.delta, bool) and 0 < self.delta < 1
        ):
            raise ValueError(f"delta must be in (0, 1), got {self.delta!r}")
        if not isinstance(self.paper_compat, bool):
            raise ValueError(f"paper_compat must be a bool, got {self.paper_compat!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready field mapping."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> UcbSettings:
        """Inverse of :meth:`to_dict`; raises ValueError on unknown keys or bad values."""
        return _from_dict(cls, data)


@dataclass(frozen=True)
class GpFitSettings:
    """Hyperparameter fit of :class:`optimizer.gp.GaussianProcess` (docs/algorithm.md §5).

    Bounds are on the *values* (the optimiser works on their logs); the signal and noise variances are
    in standardised output units, lengthscales in unit-cube input units.

    Attributes:
        lengthscale_bounds: ``(low, high)`` for every ARD lengthscale.
        signal_variance_bounds: ``(low, high)`` for ``sigma_f^2``.
        noise_variance_bounds: ``(low, high)`` for ``sigma_n^2``.
        lengthscale_prior: Gamma ``(concentration, rate)`` on each lengthscale, or ``None``.
        noise_prior: Gamma ``(concentration, rate)`` on ``sigma_n^2``, or ``None``.
        n_restarts: Log-uniform random starts in addition to the warm start.
        maxiter: L-BFGS-B iteration cap per start.
    """

    lengthscale_bounds: tuple[float, float] = (0.01, 10.0)
    signal_variance_bounds: tuple[float, float] = (0.05, 20.0)
    noise_variance_bounds: tuple[float, float] = (1e-6, 0.5)
    lengthscale_prior: tuple[float, float] | None = (3.0, 6.0)
    noise_prior: tuple[float, float] | None = (1.1, 0.05)
    n_restarts: int = 4
    maxiter: int = 200

    def __post_init__(self) -> None:
        for name in ("lengthscale_bounds", "signal_variance_bounds", "noise_variance_bounds"):
            pair = tuple(getattr(self, name))
            if len(pair) != 2 or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in pair
            ):
                raise ValueError(f"{name} must be a (low, high) pair of numbers, got {getattr(self, name)!r}")
            if not (0 < pair[0] < pair[1] < math.inf):
                raise ValueError(f"{name} must satisfy 0 < low < high < inf, got {pair}")
            object.__setattr__(self, name, (float(pair[0]), float(pair[1])))
        for name in ("lengthscale_prior", "noise_prior"):
            prior = getattr(self, name)
            if prior is None:
                continue
            prior = tuple(prior)
            if len(prior) != 2 or not all(isinstance(v, int | float) and v > 0 for v in prior):
                raise ValueError(
                    f"{name} must be None or a Gamma (concentration, rate) pair > 0, got {prior!r}"
                )
            object.__setattr__(self, name, (float(prior[0]), float(prior[1])))
        _positive("n_restarts", self.n_restarts, integer=True, allow_zero=True)
        _positive("maxiter", self.maxiter, integer=True)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready field mapping (tuples become lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GpFitSettings:
        """Inverse of :meth:`to_dict`; raises ValueError on unknown keys or bad values."""
        return _from_dict(cls, data)


@dataclass(frozen=True)
class ControllerSearchSettings:
    """Bounded training set and refit schedule of :class:`optimizer.engine.ControllerSearch`.

    A campaign reaches 21 wafers x 5 robots x 50 trials = 5,250 trials; an exact GP on all of them
    costs minutes per refit, so the contextual model uses at most ``max_points`` of them, chosen at
    every refit in this order: all of the robot's own trials, the trials of the nearest morphologies
    (``nearest_fraction`` of the cap), the best trials of the campaign (``best_fraction``), then a
    uniform random fill. Hyperparameters are optimised on at most ``fit_max_points`` of those (own
    trials first, then a random subset), and the posterior conditions on all of them.

    Attributes:
        max_points: Cap on the GP's training set (posterior), points.
        fit_max_points: Cap on the points the hyperparameter MAP sees.
        nearest_fraction: Share of ``max_points`` for trials of the nearest morphologies.
        best_fraction: Share of ``max_points`` for the campaign's best trials.
        refit_every: Own trials between hyperparameter refits (0: only at robot start); in between,
            new own trials are added by an O(n^2) Cholesky extension.
        n_restarts_start: Random restarts of the refit at robot start (plus the warm start).
        n_restarts_refit: Random restarts of the periodic refits (plus the warm start).
        maxiter: L-BFGS-B iterations per start of the hyperparameter fit.
        n_candidates: Scrambled-Sobol candidates of the acquisition maximiser.
        n_polish: L-BFGS-B polish starts of the acquisition maximiser.
        n_seed_points: Best observed points at the current morphology added as candidates.
        acquisition: ``"ucb"``: maximise GP-UCB (the paper's rule); ``"thompson"``: take the best of
            ``n_thompson_candidates`` scrambled-Sobol points (inside the trust region) under one joint
            draw from the posterior, which does not reward a point for its variance alone.
        n_thompson_candidates: Candidates of the Thompson draw.
        face_share: Extra Thompson candidates, as a share of ``n_thompson_candidates``, on the faces
            of the controller box the trust region reaches: copies of the best known points and of the
            region's Sobol points, each coordinate within ``face_snap_distance`` of such a face set
            onto it with probability ``face_snap_prob`` (0 disables). Sobol points never lie exactly
            on a face, yet the best controllers often do (a gain at its limit); a copy moves by at most
            ``face_snap_distance`` per coordinate, so it is no farther from the data than its original
            and the draw prefers it only where the model's trend points at the face.
        face_snap_distance: Coordinates at most this far from a face (unit cube) may be set onto it.
        face_snap_prob: Probability that such a coordinate of a face candidate is set onto its face.
        trust_region: Maximise the acquisition inside a trust region around the robot's incumbent
            (:mod:`optimizer.trust_region`) instead of the whole box.
        tr_length_init: Starting side length of the trust region, unit-cube units. 0.4 rather than
            TuRBO's 0.8: with a dozen trials per robot in 6-8 controller dimensions a region of 0.8
            halves at most once, so the robot's search stayed nearly global; on the suite's
            ``multimodal`` family 0.4 took the median regret after wafers 1 / 2 from 0.649 / 0.540
            to 0.556 / 0.443 (docs/robust-search.md).
        tr_length_min: Below this side length the region starts over at ``tr_length_init``.
        tr_length_max: Cap on the side length.
        tr_success_tol: Improvements in a row that double the region.
        tr_failure_tol: Trials without improvement in a row that halve it (0: ``max(4, d_c)``).
        duplicate_radius: A proposal closer than this (Euclidean, unit cube of the controller) to one
            of the robot's own trials is replaced by the best candidate farther away, unless the model
            predicts it beats the incumbent by more than the noise (0 disables the rule).
        no_signal_fallback: When the model sees no signal (its fitted noise explains at least as much
            as the kernel, and the best reward is no outlier), propose the next point of a
            space-filling sequence over the whole box instead of maximising the acquisition.
        noise_variance_max: Upper bound of the fitted noise variance, standardised units (1 = all of
            the rewards' variance): above 1 a flat, noisy landscape can be fitted as noise.
        max_simulated_points: Cap on the simulated trials in a cross-fidelity model (docs/algorithm.md
            §9), on top of the ``max_points`` physical ones; chosen by the same rules (the robot's own
            simulated trials, then the nearest morphologies', the best, a random fill).
        fit_max_simulated_points: Cap on the simulated trials the hyperparameter MAP sees (the robot's
            own first, then a random subset), on top of the ``fit_max_points`` physical ones.
        simulated_starts: A robot with simulated trials of its own starts its physical trials from
            them: its first ``simulated_starts`` physical trials are its best simulated controllers
            (best first, skipping any within ``duplicate_radius`` of a physical trial); they count
            toward ``n_init``, so the random start fills the rest (0: no such starts). One by default:
            on the test objectives of tests/optimizer/test_multifidelity_search.py one start cut the
            physical trials to a near-optimum from 8.3 to 6.3 (mean of 6 seeds; 17.0 physical-only)
            when reality follows the simulation, and three starts raised the regret of a misleading
            simulation from 0.020 to 0.113 (one: 0.032; physical-only 0.026).
    """

    max_points: int = 600
    fit_max_points: int = 300
    nearest_fraction: float = 0.5
    best_fraction: float = 0.1
    refit_every: int = 5
    n_restarts_start: int = 4
    n_restarts_refit: int = 1
    maxiter: int = 200
    n_candidates: int = 2048
    n_polish: int = 10
    n_seed_points: int = 5
    acquisition: Literal["ucb", "thompson"] = "thompson"
    n_thompson_candidates: int = 512
    face_share: float = 0.25
    face_snap_distance: float = 0.1
    face_snap_prob: float = 0.5
    trust_region: bool = True
    tr_length_init: float = 0.4
    tr_length_min: float = 2.0**-7
    tr_length_max: float = 1.6
    tr_success_tol: int = 3
    tr_failure_tol: int = 0
    duplicate_radius: float = 0.05
    no_signal_fallback: bool = True
    noise_variance_max: float = 1.5  # optimizer.signal.NOISE_VARIANCE_MAX
    max_simulated_points: int = 300
    fit_max_simulated_points: int = 100
    simulated_starts: int = 1

    def __post_init__(self) -> None:
        _positive("max_points", self.max_points, integer=True)
        _positive("fit_max_points", self.fit_max_points, integer=True)
        if self.fit_max_points > self.max_points:
            raise ValueError(
                f"fit_max_points ({self.fit_max_points}) must not exceed max_points ({self.max_points})"
            )
        _positive("max_simulated_points", self.max_simulated_points, integer=True)
        _positive("fit_max_simulated_points", self.fit_max_simulated_points, integer=True)
        _positive("simulated_starts", self.simulated_starts, integer=True, allow_zero=True)
        if self.fit_max_simulated_points > self.max_simulated_points:
            raise ValueError(
                f"fit_max_simulated_points ({self.fit_max_simulated_points}) must not exceed "
                f"max_simulated_points ({self.max_simulated_points})"
            )
        for name in ("nearest_fraction", "best_fraction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        if self.nearest_fraction + self.best_fraction > 1:
            raise ValueError(
                f"nearest_fraction + best_fraction must be <= 1, got {self.nearest_fraction + self.best_fraction}"
            )
        _positive("refit_every", self.refit_every, integer=True, allow_zero=True)
        _positive("n_restarts_start", self.n_restarts_start, integer=True, allow_zero=True)
        _positive("n_restarts_refit", self.n_restarts_refit, integer=True, allow_zero=True)
        _positive("maxiter", self.maxiter, integer=True)
        _positive("n_candidates", self.n_candidates, integer=True)
        _positive("n_polish", self.n_polish, integer=True, allow_zero=True)
        _positive("n_seed_points", self.n_seed_points, integer=True, allow_zero=True)
        if self.acquisition not in ("ucb", "thompson"):
            raise ValueError(f"acquisition must be 'ucb' or 'thompson', got {self.acquisition!r}")
        _positive("n_thompson_candidates", self.n_thompson_candidates, integer=True)
        _positive("face_share", self.face_share, allow_zero=True)
        _positive("face_snap_prob", self.face_snap_prob, allow_zero=True)
        _positive("face_snap_distance", self.face_snap_distance, allow_zero=True)
        if self.face_share > 4 or self.face_snap_prob > 1:
            raise ValueError(
                f"face_share must be in [0, 4] and face_snap_prob in [0, 1], got {self.face_share}, "
                f"{self.face_snap_prob}"
            )
        if not isinstance(self.trust_region, bool):
            raise ValueError(f"trust_region must be a bool, got {self.trust_region!r}")
        for name in ("tr_length_init", "tr_length_min", "tr_length_max"):
            _positive(name, getattr(self, name))
        if not self.tr_length_min <= self.tr_length_init <= self.tr_length_max:
            raise ValueError(
                "trust-region lengths must satisfy tr_length_min <= tr_length_init <= tr_length_max, got "
                f"{self.tr_length_min}, {self.tr_length_init}, {self.tr_length_max}"
            )
        _positive("tr_success_tol", self.tr_success_tol, integer=True)
        _positive("tr_failure_tol", self.tr_failure_tol, integer=True, allow_zero=True)
        _positive("duplicate_radius", self.duplicate_radius, allow_zero=True)
        if not isinstance(self.no_signal_fallback, bool):
            raise ValueError(f"no_signal_fallback must be a bool, got {self.no_signal_fallback!r}")
        _positive("noise_variance_max", self.noise_variance_max)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready field mapping."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ControllerSearchSettings:
        """Inverse of :meth:`to_dict`; raises ValueError on unknown keys or bad values."""
        return _from_dict(cls, data)
