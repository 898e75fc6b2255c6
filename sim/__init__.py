"""The simulated hexapod microrobot (PyBullet) driven by the authors' CPG controller.

Public API (imported lazily, so ``import sim.cpg`` does not load PyBullet):

- :class:`SimEvaluator`, :func:`evaluate`, :class:`RolloutResult` (:mod:`sim.rollout`);
- :class:`SimConfig` (:mod:`sim.config`);
- :class:`Morphology`, :data:`MORPHOLOGY_PARAMS` (:mod:`sim.morphology`);
- :class:`CpgParams`, :class:`Cpg`, :data:`CONTROLLER_PARAMS` (:mod:`sim.cpg`);
- :class:`Evaluator`, :class:`EvaluationResult` (:mod:`sim.evaluator`);
- :func:`render_snapshot`, :func:`render_gif` (:mod:`sim.render`).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SimEvaluator": "sim.rollout",
    "RolloutResult": "sim.rollout",
    "evaluate": "sim.rollout",
    "SimConfig": "sim.config",
    "Morphology": "sim.morphology",
    "MORPHOLOGY_PARAMS": "sim.morphology",
    "CpgParams": "sim.cpg",
    "Cpg": "sim.cpg",
    "CONTROLLER_PARAMS": "sim.cpg",
    "Evaluator": "sim.evaluator",
    "EvaluationResult": "sim.evaluator",
    "render_snapshot": "sim.render",
    "render_gif": "sim.render",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
