"""Stand-ins for the real robot: the simulator with other physics and a noisy measurement (issue 15).

There is no real hexapod here, so a multi-fidelity search is measured against "realities": the same
PyBullet robot with physics the search never sees (friction, actuator limits, masses) and a reward
read with noise, as a stand's distance measurement would be. Each setting below is a named, documented
perturbation of :class:`~sim.config.SimConfig`, with a gap that grows from ``none`` to ``large``:

=========== =============================================================================================
``none``     The simulator itself, noise-free (the sanity case: simulated and physical rewards equal).
``mild``     Friction 0.8 -> 0.7, torque limit 2.5 -> 2.3 N·m, body 5 % heavier; reward noise sd 0.2 m.
``moderate`` Friction 0.8 -> 0.6, torque limit 2.5 -> 2.0 N·m, joint speed limit 6 -> 5 rad/s, servo
             time constant 0.03 -> 0.045 s, body 15 % heavier; reward noise sd 0.5 m.
``large``    Friction 0.8 -> 0.4, torque limit 2.5 -> 1.6 N·m, joint speed limit 6 -> 4 rad/s, servo
             time constant 0.03 -> 0.07 s, body 35 % heavier; reward noise sd 1.0 m.
=========== =============================================================================================

(Friction is that of the ground, the feet and the body alike. The nominal gaits walk 25-40 m in an
episode, so 0.5 m of noise is 1-2 % of a good reward.) The noise is drawn from a generator seeded per
evaluation by the caller, so a benchmark run is reproducible. ``fabloop sim evaluate --reality NAME``
runs one episode in a reality, which is how the ``command`` evaluator can play a stand
(docs/runbook.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim.config import SimConfig
from sim.rollout import RolloutResult, SimEvaluator


@dataclass(frozen=True)
class Reality:
    """A perturbation of the simulator standing in for the real robot.

    Attributes:
        name: Its name (``REALITIES`` key).
        config_changes: Fields of :class:`SimConfig` to change.
        body_mass_factor: Factor on the body's mass (``HexapodGeometry.body_mass_kg``).
        reward_noise_sd_m: Standard deviation of the Gaussian noise added to each reward, m.
    """

    name: str
    config_changes: dict[str, Any] = field(default_factory=dict)
    body_mass_factor: float = 1.0
    reward_noise_sd_m: float = 0.0

    def config(self, base: SimConfig | None = None) -> SimConfig:
        """The simulator settings of this reality, from ``base`` (the default settings)."""
        base = base if base is not None else SimConfig()
        geometry = dataclasses.replace(
            base.geometry, body_mass_kg=base.geometry.body_mass_kg * self.body_mass_factor
        )
        return base.replace(geometry=geometry, **self.config_changes)


def _friction(mu: float) -> dict[str, float]:
    return {"ground_friction": mu, "foot_friction": mu, "body_friction": mu}


#: The named realities, from no gap to a large one (see the module docstring).
REALITIES: dict[str, Reality] = {
    "none": Reality("none"),
    "mild": Reality(
        "mild",
        {**_friction(0.7), "joint_torque_limit_nm": 2.3},
        body_mass_factor=1.05,
        reward_noise_sd_m=0.2,
    ),
    "moderate": Reality(
        "moderate",
        {
            **_friction(0.6),
            "joint_torque_limit_nm": 2.0,
            "joint_speed_limit_rad_s": 5.0,
            "actuator_time_constant_s": 0.045,
        },
        body_mass_factor=1.15,
        reward_noise_sd_m=0.5,
    ),
    "large": Reality(
        "large",
        {
            **_friction(0.4),
            "joint_torque_limit_nm": 1.6,
            "joint_speed_limit_rad_s": 4.0,
            "actuator_time_constant_s": 0.07,
        },
        body_mass_factor=1.35,
        reward_noise_sd_m=1.0,
    ),
}


def reality(name: str) -> Reality:
    """The reality called ``name``.

    Raises:
        ValueError: for an unknown name (the known ones listed).
    """
    try:
        return REALITIES[name]
    except KeyError:
        raise ValueError(f"unknown reality {name!r}; one of {', '.join(REALITIES)}") from None


class RealityEvaluator:
    """Evaluates (morphology, controller) pairs in a reality: the perturbed simulator plus reward noise.

    Args:
        which: The reality (or its name).
        base: Simulator settings the reality perturbs (default ``SimConfig()``).
    """

    def __init__(self, which: Reality | str, base: SimConfig | None = None) -> None:
        self.reality = reality(which) if isinstance(which, str) else which
        self._sim = SimEvaluator(self.reality.config(base))

    def evaluate(
        self, morphology: Sequence[float], controller: Sequence[float], *, rng: np.random.Generator
    ) -> RolloutResult:
        """One episode; its reward carries the reality's measurement noise (:meth:`noise`, from ``rng``)."""
        result = self.evaluate_noise_free(morphology, controller)
        return dataclasses.replace(result, reward=float(result.reward + self.noise(rng)))

    def evaluate_noise_free(self, morphology: Sequence[float], controller: Sequence[float]) -> RolloutResult:
        """One episode of the perturbed physics, its reward as it is (no measurement noise)."""
        return self._sim.evaluate(morphology, controller)

    def noise(self, rng: np.random.Generator) -> float:
        """One draw of the measurement noise, m (0 without drawing when the reality has none)."""
        sd = self.reality.reward_noise_sd_m
        return float(sd * rng.standard_normal()) if sd > 0.0 else 0.0

    def close(self) -> None:
        """Release the simulator."""
        self._sim.close()

    def __enter__(self) -> RealityEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
