"""Named, bounded parameter vectors: the one place sim inputs are checked.

Both the morphology (3 leg scales) and the controller (8 CPG parameters) arrive as plain sequences of
floats from the optimizer, the CLI or a worker. :func:`validate_vector` turns such a sequence into a
tuple of floats or raises a :class:`ValueError` that names the offending parameter and its bounds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

#: Slack allowed outside a bound, relative to the parameter's range: a value within it is clipped onto
#: the bound, a value beyond it is refused (docs/algorithm.md §1). Round trips through the unit cube
#: (``low + u * (high - low)``) and JSON may overshoot a bound by an ulp. The same value as
#: ``optimizer.space.BOUNDS_RTOL``, which sim may not import; tests/optimizer/test_bounds_tolerance.py
#: holds the two checks to the same answers.
BOUNDS_RTOL = 1e-9


class Param(NamedTuple):
    """One box-bounded real parameter.

    Attributes:
        name: Identifier, e.g. ``"cpg_freq"``.
        low: Lower bound, in ``unit``.
        high: Upper bound, in ``unit``.
        unit: Free-text unit (``"rad/s"``, ``"ratio"``; ``""`` when dimensionless).
    """

    name: str
    low: float
    high: float
    unit: str = ""

    def describe(self) -> str:
        """Human-readable ``name in [low, high] unit`` used in error messages."""
        unit = f" {self.unit}" if self.unit else ""
        return f"{self.name} in [{self.low:.6g}, {self.high:.6g}]{unit}"


def validate_vector(values: Sequence[float], params: Sequence[Param], what: str) -> tuple[float, ...]:
    """Check a parameter vector against named bounds.

    Args:
        values: ``(d,)`` numbers in ``params`` order (any sequence or 1-D array of real numbers).
        params: The ``d`` parameters the vector must match.
        what: Name of the vector for messages (``"morphology"``, ``"controller"``).

    Returns:
        The values as a tuple of Python floats, values within ``BOUNDS_RTOL`` of a bound clipped onto it.

    Raises:
        ValueError: Wrong number of values, a value that is not a finite real number, or a value outside
            its parameter's bounds; the message names the parameter and its bounds.
    """
    if isinstance(values, str | bytes):
        raise ValueError(f"{what} must be a sequence of {len(params)} numbers, got a string {values!r}")
    try:
        items = list(values)
    except TypeError:
        raise ValueError(f"{what} must be a sequence of {len(params)} numbers, got {values!r}") from None
    names = ", ".join(p.name for p in params)
    if len(items) != len(params):
        raise ValueError(f"{what} needs {len(params)} values ({names}), got {len(items)}")
    out: list[float] = []
    for param, raw in zip(params, items, strict=True):
        if isinstance(raw, bool):
            raise ValueError(f"{what}: {param.name} must be a number, got {raw!r} ({param.describe()})")
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise ValueError(
                f"{what}: {param.name} must be a number, got {raw!r} ({param.describe()})"
            ) from None
        if not math.isfinite(value):
            raise ValueError(f"{what}: {param.name} must be finite, got {value} ({param.describe()})")
        slack = BOUNDS_RTOL * (param.high - param.low)
        if value < param.low - slack or value > param.high + slack:
            raise ValueError(f"{what}: {param.name}={value:.6g} is out of bounds ({param.describe()})")
        out.append(min(max(value, param.low), param.high))
    return tuple(out)
