"""The paper's spaces exist twice: in ``optimizer`` (used by the service's defaults, the workers and the
benchmark) and in ``sim`` (which may import nothing of ours). They must agree parameter by parameter."""

from __future__ import annotations

import pytest

from optimizer import PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE
from service.schemas import PAPER_CONTROLLER_SPEC, PAPER_MORPHOLOGY_SPEC
from sim.cpg import CONTROLLER_PARAMS
from sim.morphology import MORPHOLOGY_PARAMS


@pytest.mark.parametrize(
    ("optimizer_space", "sim_params", "service_spec"),
    [
        (PAPER_MORPHOLOGY_SPACE, MORPHOLOGY_PARAMS, PAPER_MORPHOLOGY_SPEC),
        (PAPER_CONTROLLER_SPACE, CONTROLLER_PARAMS, PAPER_CONTROLLER_SPEC),
    ],
    ids=["morphology", "controller"],
)
def test_optimizer_sim_and_service_agree_on_the_paper_spaces(
    optimizer_space, sim_params, service_spec
) -> None:
    expected = [(p.name, p.low, p.high, p.unit) for p in optimizer_space.params]
    assert [(p.name, p.low, p.high, p.unit) for p in sim_params] == expected
    assert [(p.name, p.low, p.high, p.unit) for p in service_spec] == expected
