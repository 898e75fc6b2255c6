"""The evaluator seam: what turns a (morphology, controller) pair into a reward.

:class:`~sim.rollout.SimEvaluator` is the simulated implementation. The workers add real-robot
evaluators (an operator at a test stand, a driver program) that satisfy the same protocol, so the
controller search never knows which one it is talking to. Rewards are on one scale: the ``forward``
distance ``dx - 0.1 |dy|`` in metres (docs/algorithm.md §2).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class EvaluationResult(Protocol):
    """The outcome of one evaluation.

    Attributes:
        reward: The reward, m (higher is better).
        provenance: Where it came from, at least ``{"kind": "sim" | "real" | ...}``; the simulator adds
            its ``config_hash``.
    """

    @property
    def reward(self) -> float: ...

    @property
    def provenance(self) -> Mapping[str, Any]: ...

    def to_dict(self) -> dict[str, Any]:
        """Every figure of the result as a JSON-ready dict (includes ``reward``)."""
        ...


@runtime_checkable
class Evaluator(Protocol):
    """Anything that evaluates a (morphology, controller) pair.

    ``morphology`` is the 3 leg scales in ``MORPHOLOGY_PARAMS`` order and ``controller`` the 8 CPG
    parameters in ``CONTROLLER_PARAMS`` order. Implementations raise :class:`ValueError` for values out
    of bounds (naming the parameter).
    """

    def evaluate(self, morphology: Sequence[float], controller: Sequence[float]) -> EvaluationResult: ...
