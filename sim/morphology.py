"""Hexapod morphology: the 3 leg-scale parameters and the robot's geometry (no simulator import).

The paper's morphology is the length of the front, middle and rear leg pairs relative to a nominal leg
(docs/algorithm.md §1); each factor scales both legs of its pair. The nominal robot follows the
proportions decoded from the authors' V-REP scene (docs/algorithm.md §7), scaled like the scene (×100 of
the microrobot): a 0.9 × 0.9 × 0.1 m body of 1.84 kg with six 0.37 m legs.

Each leg is two links on two actuated revolute joints that stand in for the scene's prismatic-driven
linkage (docs/algorithm.md §7)::

    body --swing (about the body z axis)--> hip link --lift (about the yawed x axis)--> leg link

At zero lift the leg points down and splays outward by ``leg_splay_rad``; positive lift rotates it
further outward (the foot rises), positive swing yaws it forward.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import astuple, dataclass

from sim.cpg import LEG_NAMES
from sim.params import Param, validate_vector

#: The 3 morphology parameters (docs/algorithm.md §1): leg-length ratios of the front, middle and rear pairs.
MORPHOLOGY_PARAMS: tuple[Param, ...] = (
    Param("leg_scale_front", 0.7, 1.4, "ratio"),
    Param("leg_scale_mid", 0.7, 1.4, "ratio"),
    Param("leg_scale_rear", 0.7, 1.4, "ratio"),
)

#: Which morphology parameter scales each leg, in motor order (FL, ML, RL, RR, MR, FR).
LEG_PAIR_INDEX: tuple[int, ...] = (0, 1, 2, 2, 1, 0)
#: +1 for the left legs (body +y), -1 for the right legs, in motor order.
LEG_SIDE: tuple[int, ...] = (1, 1, 1, -1, -1, -1)


@dataclass(frozen=True)
class Morphology:
    """Leg-length ratios of the three leg pairs, validated on construction.

    Attributes:
        leg_scale_front: Front pair length / nominal length, in [0.7, 1.4].
        leg_scale_mid: Middle pair length / nominal length, in [0.7, 1.4].
        leg_scale_rear: Rear pair length / nominal length, in [0.7, 1.4].
    """

    leg_scale_front: float = 1.0
    leg_scale_mid: float = 1.0
    leg_scale_rear: float = 1.0

    def __post_init__(self) -> None:
        checked = validate_vector(astuple(self), MORPHOLOGY_PARAMS, "morphology")
        for param, value in zip(MORPHOLOGY_PARAMS, checked, strict=True):
            object.__setattr__(self, param.name, value)

    @classmethod
    def from_sequence(cls, values: Sequence[float]) -> Morphology:
        """Build from 3 numbers in ``MORPHOLOGY_PARAMS`` order.

        Raises:
            ValueError: Wrong count, a non-finite value or one outside [0.7, 1.4] (the message names the
                parameter and its bounds).
        """
        return cls(*validate_vector(values, MORPHOLOGY_PARAMS, "morphology"))

    def as_tuple(self) -> tuple[float, ...]:
        """The 3 values in ``MORPHOLOGY_PARAMS`` order."""
        return astuple(self)

    def leg_scales(self) -> tuple[float, ...]:
        """``(6,)`` scale of each leg in motor order (FL, ML, RL, RR, MR, FR)."""
        scales = self.as_tuple()
        return tuple(scales[k] for k in LEG_PAIR_INDEX)


@dataclass(frozen=True)
class HexapodGeometry:
    """Nominal geometry and masses of the hexapod (docs/algorithm.md §7), SI units.

    The body holds about 90 % of the mass, as in the scene (its inertia, partly non-physical in the
    scene file, is recomputed from the shapes here). Leg mass scales with leg length (a uniform rod), so
    a longer leg is heavier as well as taller.

    Attributes:
        body_size_m: Body box extents (x forward, y left, z up), m.
        body_mass_kg: Body mass, kg.
        hip_x_m: Longitudinal hip positions of the front, middle and rear pairs in the body frame, m.
        hip_y_m: Lateral hip distance from the centre line (the body's side faces), m.
        hip_z_m: Hip height above the body centre, m.
        leg_length_m: Nominal leg length L0 (pivot to foot tip), m; scaled by the morphology.
        leg_radius_m: Leg capsule radius (the foot is the capsule's end cap), m.
        leg_splay_rad: Outward tilt of the leg from vertical at zero lift, rad. It gives the swing joint
            a lever (foot reach ``L sin(splay)``), so a longer leg strides further as well as standing
            taller.
        leg_mass_kg: Mass of a nominal-length leg link, kg.
        hip_mass_kg: Mass of the small hip link between the two joints, kg.
        hip_radius_m: Radius of the hip link's sphere (it only carries inertia), m.
    """

    body_size_m: tuple[float, float, float] = (0.9, 0.9, 0.1)
    body_mass_kg: float = 1.84
    hip_x_m: tuple[float, float, float] = (0.44, 0.0, -0.40)
    hip_y_m: float = 0.45
    hip_z_m: float = 0.0
    leg_length_m: float = 0.37
    leg_radius_m: float = 0.02
    leg_splay_rad: float = 0.5236
    leg_mass_kg: float = 0.03
    hip_mass_kg: float = 0.01
    hip_radius_m: float = 0.03

    def __post_init__(self) -> None:
        positive = (
            "body_mass_kg",
            "hip_y_m",
            "leg_length_m",
            "leg_radius_m",
            "leg_mass_kg",
            "hip_mass_kg",
            "hip_radius_m",
        )
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"HexapodGeometry.{name} must be > 0, got {getattr(self, name)!r}")
        if len(self.body_size_m) != 3 or min(self.body_size_m) <= 0.0:
            raise ValueError(
                f"HexapodGeometry.body_size_m must be 3 positive extents, got {self.body_size_m!r}"
            )
        if len(self.hip_x_m) != 3:
            raise ValueError(f"HexapodGeometry.hip_x_m must hold 3 positions, got {self.hip_x_m!r}")
        if not 0.0 <= self.leg_splay_rad < 1.2:
            raise ValueError(f"HexapodGeometry.leg_splay_rad must be in [0, 1.2), got {self.leg_splay_rad!r}")
        if 2.0 * self.leg_radius_m >= 0.7 * self.leg_length_m:
            raise ValueError("HexapodGeometry.leg_radius_m is too large for the shortest leg")

    def nominal_mass_kg(self) -> float:
        """Total mass of the nominal (all scales 1) robot, kg."""
        return self.body_mass_kg + 6.0 * (self.leg_mass_kg + self.hip_mass_kg)


@dataclass(frozen=True)
class LegSpec:
    """One leg of a built robot.

    Attributes:
        name: Leg name in motor order (``"front_left"``, ...).
        side: +1 for a left leg, -1 for a right leg.
        hip_xyz_m: Pivot of both joints in the body frame, m.
        length_m: Pivot-to-foot-tip length, m.
        mass_kg: Leg link mass, kg.
    """

    name: str
    side: int
    hip_xyz_m: tuple[float, float, float]
    length_m: float
    mass_kg: float


def leg_layout(morphology: Morphology, geometry: HexapodGeometry) -> tuple[LegSpec, ...]:
    """The six legs of ``morphology`` on the ``geometry`` body, in motor order.

    Returns:
        ``(6,)`` leg specs (FL, ML, RL, RR, MR, FR).
    """
    legs = []
    for name, pair, side, scale in zip(
        LEG_NAMES, LEG_PAIR_INDEX, LEG_SIDE, morphology.leg_scales(), strict=True
    ):
        legs.append(
            LegSpec(
                name=name,
                side=side,
                hip_xyz_m=(geometry.hip_x_m[pair], side * geometry.hip_y_m, geometry.hip_z_m),
                length_m=geometry.leg_length_m * scale,
                mass_kg=geometry.leg_mass_kg * scale,
            )
        )
    return tuple(legs)
