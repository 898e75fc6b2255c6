"""The simulated hexapod as a trial evaluator (one PyBullet DIRECT client per instance)."""

from __future__ import annotations

import threading
import time
from typing import Any

from service.schemas import Provenance
from sim.cpg import CONTROLLER_PARAMS
from sim.morphology import MORPHOLOGY_PARAMS
from workers.evaluators.base import EvaluationFailed, TrialAborted, TrialOutcome, TrialSpec, finite_metrics

#: The simulator's own parameter orders (a campaign's named values are put in this order).
_SIM_MORPHOLOGY = tuple(p.name for p in MORPHOLOGY_PARAMS)
_SIM_CONTROLLER = tuple(p.name for p in CONTROLLER_PARAMS)


def _in_sim_order(values: dict[str, float], names: tuple[str, ...], what: str) -> list[float]:
    """Reorder a named vector into the simulator's parameter order."""
    if set(values) != set(names):
        raise EvaluationFailed(
            f"the simulator needs the {what} parameters {list(names)}; the campaign has {sorted(values)}"
        )
    return [values[n] for n in names]


class SimTrialEvaluator:
    """Runs trials on :class:`sim.rollout.SimEvaluator`.

    Args:
        n_control_steps: Control steps per episode (``None``: the simulator's default, 401).
        config: A ready :class:`sim.config.SimConfig` (overrides ``n_control_steps``).
    """

    def __init__(self, *, n_control_steps: int | None = None, config: Any = None) -> None:
        # sim.world serialises its process-wide stdout/stderr redirect around the connect itself.
        from sim.config import SimConfig
        from sim.rollout import SimEvaluator

        if config is None:
            config = SimConfig() if n_control_steps is None else SimConfig(n_control_steps=n_control_steps)
        self.config = config
        self._sim = SimEvaluator(config)

    def evaluate(self, trial: TrialSpec, *, cancel: threading.Event) -> TrialOutcome:
        """Simulate one episode; the result carries the config hash as provenance.

        The metrics are every number of the :class:`sim.rollout.RolloutResult` but the reward and the
        wall time: displacement, final height, falls, saturation and the episode's credibility figures
        (airborne fraction, joint power, slip, no-slip ratio, peak pitch and roll; see
        :mod:`sim.credibility`), so a stored trial can be audited without re-simulating it.
        """
        if cancel.is_set():
            raise TrialAborted("cancelled before the episode started")
        morphology = _in_sim_order(trial.named_morphology(), _SIM_MORPHOLOGY, "morphology")
        controller = _in_sim_order(trial.named_controller(), _SIM_CONTROLLER, "controller")
        started = time.perf_counter()
        try:
            result = self._sim.evaluate(morphology, controller)
        except ValueError as exc:
            raise EvaluationFailed(f"simulator rejected the trial: {exc}") from exc
        provenance = dict(result.provenance)
        return TrialOutcome(
            reward=float(result.reward),
            provenance=Provenance(
                kind="sim", config_hash=str(provenance.get("config_hash", ""))[:200] or None
            ),
            metrics=finite_metrics(result.to_dict(), skip=("reward", "wall_s")),
            wall_s=float(getattr(result, "wall_s", time.perf_counter() - started)),
        )

    def close(self) -> None:
        """Disconnect the physics client."""
        self._sim.close()
