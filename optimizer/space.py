"""Named box search spaces with units, unit-cube scaling and initial designs.

The optimizer works in the unit cube ``[0, 1]^d``; a :class:`Space` maps physical parameter vectors
(the units of its :class:`Param` entries) to and from it. The paper's two spaces (docs/algorithm.md §1)
are :data:`PAPER_MORPHOLOGY_SPACE` and :data:`PAPER_CONTROLLER_SPACE`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from optimizer.types import FloatArray

#: Slack allowed outside a bound, relative to the parameter's range: a value within it is clipped onto
#: the bound, a value beyond it is refused (docs/algorithm.md §1). Round trips through the unit cube
#: (``low + u * (high - low)``) and JSON may overshoot a bound by an ulp. The service and the workers
#: check through :meth:`Space.validate`; ``sim.params.BOUNDS_RTOL`` is the same value (sim imports
#: nothing of ours), and tests/optimizer/test_bounds_tolerance.py holds the two checks to the same answers.
BOUNDS_RTOL = 1e-9


@dataclass(frozen=True)
class Param:
    """One box-bounded real parameter.

    Attributes:
        name: Identifier, unique within a space (e.g. ``"cpg_freq"``).
        low: Lower bound, in ``unit``.
        high: Upper bound, in ``unit``; strictly greater than ``low``.
        unit: Free-text unit (``"rad/s"``, ``"ratio"``, ``""`` when dimensionless).
    """

    name: str
    low: float
    high: float
    unit: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"parameter name must be a non-empty string, got {self.name!r}")
        for label in ("low", "high"):
            value = getattr(self, label)
            if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
                raise ValueError(f"parameter {self.name!r}: {label} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"parameter {self.name!r}: {label} must be finite, got {value!r}")
            object.__setattr__(self, label, float(value))
        if not self.low < self.high:
            raise ValueError(f"parameter {self.name!r}: low ({self.low}) must be < high ({self.high})")
        if not isinstance(self.unit, str):
            raise ValueError(f"parameter {self.name!r}: unit must be a string, got {self.unit!r}")

    @property
    def span(self) -> float:
        """Width of the range, ``high - low``, in ``unit``."""
        return self.high - self.low

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: ``{"name", "low", "high", "unit"}``."""
        return {"name": self.name, "low": self.low, "high": self.high, "unit": self.unit}


@dataclass(frozen=True)
class Space:
    """An ordered box of named parameters.

    Points are ``(d,)`` vectors or ``(n, d)`` arrays whose columns follow ``params`` order.

    Attributes:
        params: The parameters, in column order.
    """

    params: tuple[Param, ...]

    def __post_init__(self) -> None:
        params = tuple(self.params) if isinstance(self.params, list | tuple) else self.params
        if not isinstance(params, tuple) or not params:
            raise ValueError("a Space needs a non-empty tuple of Param")
        for p in params:
            if not isinstance(p, Param):
                raise ValueError(f"Space entries must be Param, got {type(p).__name__}")
        names = [p.name for p in params]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"duplicate parameter names in Space: {duplicates}")
        object.__setattr__(self, "params", params)

    # -- description -----------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names in column order."""
        return tuple(p.name for p in self.params)

    @property
    def dim(self) -> int:
        """Number of parameters ``d``."""
        return len(self.params)

    @property
    def bounds(self) -> FloatArray:
        """``(d, 2)`` array of ``[low, high]`` rows, physical units (a fresh copy)."""
        return np.array([[p.low, p.high] for p in self.params], dtype=float)

    def concat(self, other: Space) -> Space:
        """The product space ``[self, other]`` (columns of ``self`` first).

        Raises:
            ValueError: if a name appears in both spaces.
        """
        if not isinstance(other, Space):
            raise ValueError(f"can only concat another Space, got {type(other).__name__}")
        return Space(self.params + other.params)

    # -- (de)serialisation -------------------------------------------------------------------------------
    def to_dicts(self) -> list[dict[str, Any]]:
        """JSON-ready list of ``{"name", "low", "high", "unit"}``, in column order."""
        return [p.to_dict() for p in self.params]

    @classmethod
    def from_dicts(cls, items: Iterable[Mapping[str, Any]]) -> Space:
        """Build a space from :meth:`to_dicts` output.

        Raises:
            ValueError: on a missing or unknown key, or an invalid parameter.
        """
        if isinstance(items, Mapping | str | bytes):
            raise ValueError("Space.from_dicts expects a list of parameter mappings")
        params = []
        for i, item in enumerate(items):
            if not isinstance(item, Mapping):
                raise ValueError(f"parameter #{i} must be a mapping, got {type(item).__name__}")
            unknown = set(item) - {"name", "low", "high", "unit"}
            missing = {"name", "low", "high"} - set(item)
            if unknown or missing:
                raise ValueError(
                    f"parameter #{i}: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}"
                )
            params.append(Param(item["name"], item["low"], item["high"], item.get("unit", "")))
        return cls(tuple(params))

    # -- checks and scaling --------------------------------------------------------------------------------
    def _as_points(self, X: Any, what: str) -> tuple[FloatArray, bool]:
        """``X`` as an ``(n, d)`` float array plus whether it was a single ``(d,)`` vector."""
        try:
            arr = np.asarray(X, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{what} must be numeric, got {X!r:.80}") from exc
        single = arr.ndim == 1
        if single:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != self.dim:
            raise ValueError(
                f"{what} must have shape ({self.dim},) or (n, {self.dim}) for parameters {list(self.names)}, "
                f"got shape {np.shape(X)}"
            )
        return arr, single

    def validate(self, X: Any) -> FloatArray:
        """Check that ``X`` is a finite point (or points) inside the box.

        Args:
            X: ``(d,)`` or ``(n, d)`` physical values.

        Returns:
            ``X`` as a float array of the same shape (points on the boundary within a relative
            ``BOUNDS_RTOL`` of the range are clipped onto it).

        Raises:
            ValueError: naming the first offending parameter, its value and bounds, if a value is
                NaN/inf or outside ``[low, high]``; or if the shape is wrong.
        """
        arr, single = self._as_points(X, "point")
        bounds = self.bounds
        tol = BOUNDS_RTOL * (bounds[:, 1] - bounds[:, 0])
        for j, p in enumerate(self.params):
            col = arr[:, j]
            bad = ~np.isfinite(col)
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(f"parameter {p.name!r} of point #{i} is {col[i]} (must be finite)")
            out = (col < p.low - tol[j]) | (col > p.high + tol[j])
            if out.any():
                i = int(np.argmax(out))
                raise ValueError(
                    f"parameter {p.name!r} of point #{i} is {col[i]:.6g}{' ' + p.unit if p.unit else ''}, "
                    f"outside its bounds [{p.low:.6g}, {p.high:.6g}]"
                )
        arr = np.clip(arr, bounds[:, 0], bounds[:, 1])
        return arr[0] if single else arr

    def to_unit(self, X: Any) -> FloatArray:
        """Affine map of physical values to the unit cube (no bounds check; see :meth:`validate`).

        Args:
            X: ``(d,)`` or ``(n, d)`` physical values.

        Returns:
            Same shape, ``(X - low) / (high - low)``.
        """
        arr, single = self._as_points(X, "point")
        b = self.bounds
        U = (arr - b[:, 0]) / (b[:, 1] - b[:, 0])
        return U[0] if single else U

    def from_unit(self, U: Any) -> FloatArray:
        """Inverse of :meth:`to_unit`: ``low + U * (high - low)``, same shape as ``U``."""
        arr, single = self._as_points(U, "unit-cube point")
        b = self.bounds
        X = b[:, 0] + arr * (b[:, 1] - b[:, 0])
        return X[0] if single else X

    def sample_uniform(self, n: int, rng: np.random.Generator) -> FloatArray:
        """``(n, d)`` points drawn uniformly in the box, physical units."""
        return self.from_unit(initial_design(n, self.dim, rng, kind="random"))


def initial_design(
    n: int, d: int, rng: np.random.Generator, kind: Literal["sobol", "random"] = "sobol"
) -> FloatArray:
    """A space-filling (or uniform random) set of points in the unit cube.

    Args:
        n: Number of points (>= 1).
        d: Dimension (>= 1).
        rng: Source of randomness (the Sobol scrambling, or the uniform draws).
        kind: ``"sobol"`` for the first ``n`` points of a scrambled Sobol sequence, ``"random"`` for
            i.i.d. uniform points (the authors' code).

    Returns:
        ``(n, d)`` array in ``[0, 1]^d``.

    Raises:
        ValueError: on a non-positive ``n`` or ``d`` or an unknown ``kind``.
    """
    _check_count(n, "n")
    _check_count(d, "d")
    _check_rng(rng)
    if kind == "random":
        return rng.random((n, d))
    if kind != "sobol":
        raise ValueError(f"initial design kind must be 'sobol' or 'random', got {kind!r}")
    return sobol_points(n, d, rng)


def sobol_points(n: int, d: int, rng: np.random.Generator) -> FloatArray:
    """The first ``n`` points ``(n, d)`` of a Sobol sequence scrambled with ``rng``."""
    from scipy.stats import qmc  # lazily: scipy.stats costs ~0.5 s at import, and workers start often

    try:
        sampler = qmc.Sobol(d, scramble=True, rng=rng)
    except TypeError:  # scipy < 1.15 names the argument `seed`
        sampler = qmc.Sobol(d, scramble=True, seed=rng)
    with warnings.catch_warnings():
        # Taking the first n points of a scrambled sequence is fine for a design or a candidate set;
        # scipy warns when n is not a power of two because the balance properties are then not exact.
        warnings.simplefilter("ignore", UserWarning)
        return sampler.random(n)


def _check_count(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


#: Morphology: the three leg-pair length scales of the hexapod (docs/algorithm.md §1).
PAPER_MORPHOLOGY_SPACE = Space(
    (
        Param("leg_scale_front", 0.7, 1.4, "ratio"),
        Param("leg_scale_mid", 0.7, 1.4, "ratio"),
        Param("leg_scale_rear", 0.7, 1.4, "ratio"),
    )
)

#: Controller: the eight CPG parameters, in the order of the authors' code (docs/algorithm.md §1).
PAPER_CONTROLLER_SPACE = Space(
    (
        Param("cpg_freq", 1.0, 45.0, "rad/s"),
        Param("phase_offset", -math.pi, math.pi, "rad"),
        Param("amp_vert", 0.0, 0.4, "m of stroke"),
        Param("amp_horiz", 0.0, 0.4, "m of stroke"),
        Param("offset_vert", 0.0, 0.4, "m of stroke"),
        Param("offset_horiz", 0.0, 0.4, "m of stroke"),
        Param("gain_left", 0.5, 1.0, "factor"),
        Param("gain_right", 0.5, 1.0, "factor"),
    )
)
