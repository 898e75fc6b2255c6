"""The optimizer's and the simulator's bounds checks share one tolerance (docs/algorithm.md §1).

``sim`` may import nothing of ours, so ``sim.params`` keeps its own copy of ``BOUNDS_RTOL``; these tests
hold the two checks to the same answer (accept and clip, or refuse) at and around every bound.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from optimizer.space import BOUNDS_RTOL, Param, Space
from sim.cpg import CONTROLLER_PARAMS
from sim.morphology import MORPHOLOGY_PARAMS
from sim.params import BOUNDS_RTOL as SIM_BOUNDS_RTOL
from sim.params import Param as SimParam
from sim.params import validate_vector

SIM_PARAMS = (*MORPHOLOGY_PARAMS, *CONTROLLER_PARAMS)


def _optimizer(param: SimParam, value: float) -> float | None:
    """The optimizer's answer for one value: the (clipped) value, or ``None`` if refused."""
    try:
        return float(Space((Param(param.name, param.low, param.high, param.unit),)).validate([value])[0])
    except ValueError:
        return None


def _sim(param: SimParam, value: float) -> float | None:
    """The simulator's answer for one value: the (clipped) value, or ``None`` if refused."""
    try:
        return validate_vector([value], [param], "vector")[0]
    except ValueError:
        return None


def _boundary_values(param: SimParam) -> list[float]:
    """Values at, just inside, within the slack of and beyond each bound, and their JSON round trips."""
    tol = BOUNDS_RTOL * (param.high - param.low)
    values = []
    for bound, outward in ((param.low, -1.0), (param.high, 1.0)):
        values += [
            bound,
            math.nextafter(bound, -outward * math.inf),
            math.nextafter(bound, outward * math.inf),
        ]
        values += [bound + outward * k * tol for k in (0.5, 0.999, 1.0, 1.001, 2.0, 1e3)]
        values.append(bound - outward * 0.5 * tol)
    values += [param.low + u * (param.high - param.low) for u in (0.0, 1.0, 1.0 + 1e-12, -1e-12)]
    values += [json.loads(json.dumps(v)) for v in values]
    values += [math.nan, math.inf, -math.inf]
    return values


def test_the_two_tolerances_are_one_value() -> None:
    assert SIM_BOUNDS_RTOL == BOUNDS_RTOL == 1e-9


@pytest.mark.parametrize("param", SIM_PARAMS, ids=[p.name for p in SIM_PARAMS])
def test_optimizer_and_sim_accept_and_refuse_the_same_boundary_values(param: SimParam) -> None:
    values = _boundary_values(param)
    rng = np.random.default_rng(0)
    tol = BOUNDS_RTOL * (param.high - param.low)
    values += list(rng.choice([param.low, param.high], 200) + rng.uniform(-3.0, 3.0, 200) * tol)
    answers = [(v, _optimizer(param, v), _sim(param, v)) for v in values]
    assert [a for a in answers if a[1] != a[2]] == []
    # Both sides of each bound occur: the slack clips, beyond it both refuse.
    assert any(o is None for _, o, _ in answers) and any(o is not None for _, o, _ in answers)
    assert (
        _sim(param, param.high + 0.5 * tol) == param.high and _sim(param, param.low - 0.5 * tol) == param.low
    )
    assert _sim(param, param.high + 2.0 * tol) is None and _sim(param, param.low - 2.0 * tol) is None
