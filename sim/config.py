"""Every physics and episode setting of the simulator, in one frozen, hashable record.

A result is reproducible from ``(morphology, controller, SimConfig)``: the same three give a
bit-identical :class:`~sim.rollout.RolloutResult` (on the same pybullet build). Distances depend
strongly on the physics settings (changing the time step alone moves them by tens of percent), so
:meth:`SimConfig.config_hash` goes with every result.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

from sim.cpg import STROKE_POLARITIES
from sim.morphology import HexapodGeometry

RewardMode = Literal["forward", "paper_code"]
StrokePolarity = Literal["power_stroke", "literal"]
REWARD_MODES: tuple[str, ...] = ("forward", "paper_code")


@dataclass(frozen=True)
class SimConfig:
    """Settings of one simulated episode (docs/algorithm.md §2, §7). SI units in the field names.

    Timing follows the source: the CPG and the motor targets change once per 50 ms control step, the
    physics advances ``substeps = control_period_s / time_step_s`` (12) fixed steps in between, and an
    episode is 401 control steps (20.05 s) after a short settle.

    Actuation (docs/algorithm.md §7). A raw CPG target ``-gain * cmd`` is a position of the scene's
    prismatic actuator, whose stroke is [-0.1, 0] m; it is clipped to the stroke, ``s = clip(gain * cmd,
    0, stroke_m) / stroke_m``, and mapped linearly onto the two revolute joints of the leg (lift range
    ``lift_max_rad``, swing range ``±swing_max_rad``). The direction of that map was not decoded from the
    scene. ``stroke_polarity = "power_stroke"`` (our choice) makes a larger stroke push the foot down and
    back: the encoding's slow ramp of the command is then the stance (power) stroke and its quick drop
    to ``min`` (a steep ramp, :meth:`sim.cpg.Cpg.encode`) a release that lifts the foot and returns it
    forward, so the body stays at standing height. ``"literal"`` is the map read literally (a larger
    stroke raises the foot and swings it forward): the drop then slams the supporting tripod down every
    half cycle. How much a tiny change of the controller moves the distance is measured by ``fabloop bench
    sim --landscape``, not stated here.

    Actuators. Each joint is a servo of the class a 2 kg robot with 0.37 m legs would carry (a
    standard hobby/robot servo: about 60 rpm no-load, 25 kg·cm stall). Three settings, none of which
    depends on the physics time step:

    - ``joint_speed_limit_rad_s = 6``: the no-load speed of such a servo (0.17 s per 60°). A full
      0.7 rad swing then takes about 0.12 s, more than two control steps, so the encoding's drops
      become ramps. Without a limit PyBullet's motor moved the legs at ``gain * error / time_step``,
      about 50 rad/s here, and the best gaits found were skimming hops on that speed (1.5 kW peak on a
      2 kg robot, airborne three quarters of the time); 12 rad/s still allowed them.
    - ``joint_torque_limit_nm = 2.5``: the static torque that holds the nominal robot on one tripod,
      ``M g L0 / 3`` (2.07 kg, 0.37 m), and about the stall torque of that servo class.
    - ``actuator_time_constant_s = 0.03``: below the speed limit the joint approaches its target as a
      first-order servo, rate ``error / time_constant`` (a position loop of about 5 Hz bandwidth). The
      PyBullet gain is derived from it (:attr:`position_gain`), so halving the time step refines the
      integration without making the actuator faster.

    Contact. Foot, body and ground friction are all 0.8 (Bullet multiplies the two coefficients of a
    contact, giving 0.64); restitution 0. Feet are the leg capsules' end caps, with Bullet's friction
    anchors (``foot_friction_anchor``): a foot in static contact stays where it touched down, where
    Bullet's velocity-level friction alone let a standing robot creep by up to 36 cm in an episode.
    The settle (``settle_s = 1.5``) is long enough for a robot balanced on one long leg pair to tip onto
    its others before the start pose is taken: a robot commanded to stand then moves less than 1 cm
    in an episode on every corner of the morphology box (``tests/sim/test_sim_rollout.py``).
    Self-collision is off (the legs of the real robot cannot touch each other).

    Solver. ``solver_iterations = 20`` (PyBullet's default is 50). How far results move under a finer
    solve or step is measured, not assumed: ``fabloop sim audit`` re-simulates robots at twice the
    iterations and half the time step and flags those that move by more than 25 %.
    ``deterministic_overlapping_pairs`` keeps the broadphase order independent of memory layout, so
    episodes are bit-identical across processes.

    Attributes:
        time_step_s: Physics step, s.
        control_period_s: CPG and motor-target period, s (the source's 50 ms V-REP step).
        n_control_steps: Control steps per episode (the source's ``max_steps = 401``).
        settle_s: Time the robot stands on its first commanded targets before the start pose is
            recorded, s (lets the contacts settle, and a robot tip onto its feet, so that neither
            counts as walking).
        reward_mode: ``"forward"``: ``dx - lateral_penalty * |dy|`` (walk towards +x, the initial
            heading). ``"paper_code"``: ``|(x_start - x_end) + lateral_penalty * |dy||``, exactly the
            authors' 2019 code (it rewards walking backwards as much as forwards).
        lateral_penalty: Weight of the lateral drift ``|dy|`` in the reward.
        gravity_m_s2: Gravitational acceleration, m/s².
        ground_friction: Lateral friction coefficient of the ground plane.
        foot_friction: Lateral friction coefficient of the leg links (the feet).
        foot_friction_anchor: Bullet friction anchors on the feet (static contacts do not drift).
        body_friction: Lateral friction coefficient of the body box (belly drag when it touches down).
        stroke_m: Actuator stroke, m: raw targets are clipped to [0, stroke_m].
        stroke_polarity: ``"power_stroke"`` (default) or ``"literal"``, see above and
            :func:`sim.cpg.stroke_to_angles`.
        lift_max_rad: Lift range, rad (0 = foot at its lowest).
        swing_max_rad: Swing half-range, rad: the swing angle spans [-swing_max_rad, +swing_max_rad].
        joint_speed_limit_rad_s: Largest joint speed the motors reach, rad/s.
        joint_torque_limit_nm: Largest joint torque, N·m.
        actuator_time_constant_s: Time constant of the servo's approach to its target below the speed
            limit, s (at least one time step).
        solver_iterations: Constraint-solver iterations per physics step.
        deterministic_overlapping_pairs: Sort broadphase pairs (PyBullet
            ``deterministicOverlappingPairs``).
        fall_tilt_rad: The robot has fallen over when its body's up axis tilts more than this from the
            vertical at any control step, rad.
        geometry: Nominal body and leg geometry and masses.
    """

    time_step_s: float = 1.0 / 240.0
    control_period_s: float = 0.05
    n_control_steps: int = 401
    settle_s: float = 1.5
    reward_mode: RewardMode = "forward"
    lateral_penalty: float = 0.1
    gravity_m_s2: float = 9.81
    ground_friction: float = 0.8
    foot_friction: float = 0.8
    body_friction: float = 0.8
    foot_friction_anchor: bool = True
    stroke_m: float = 0.1
    stroke_polarity: StrokePolarity = "power_stroke"
    lift_max_rad: float = 0.5
    swing_max_rad: float = 0.35
    joint_speed_limit_rad_s: float = 6.0
    joint_torque_limit_nm: float = 2.5
    actuator_time_constant_s: float = 0.03
    solver_iterations: int = 20
    deterministic_overlapping_pairs: bool = True
    fall_tilt_rad: float = 1.0
    geometry: HexapodGeometry = field(default_factory=HexapodGeometry)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"SimConfig.{f.name} must be finite, got {value!r}")
        positive = (
            "time_step_s",
            "control_period_s",
            "gravity_m_s2",
            "stroke_m",
            "lift_max_rad",
            "swing_max_rad",
            "joint_speed_limit_rad_s",
            "joint_torque_limit_nm",
            "actuator_time_constant_s",
            "fall_tilt_rad",
        )
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(self, name)!r}")
        non_negative = (
            "settle_s",
            "lateral_penalty",
            "ground_friction",
            "foot_friction",
            "body_friction",
        )
        for name in non_negative:
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"SimConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.stroke_polarity not in STROKE_POLARITIES:
            raise ValueError(
                f"SimConfig.stroke_polarity must be one of {STROKE_POLARITIES}, got {self.stroke_polarity!r}"
            )
        if self.reward_mode not in REWARD_MODES:
            raise ValueError(f"SimConfig.reward_mode must be one of {REWARD_MODES}, got {self.reward_mode!r}")
        if not isinstance(self.n_control_steps, int) or self.n_control_steps < 1:
            raise ValueError(f"SimConfig.n_control_steps must be an int >= 1, got {self.n_control_steps!r}")
        if not isinstance(self.solver_iterations, int) or self.solver_iterations < 1:
            raise ValueError(
                f"SimConfig.solver_iterations must be an int >= 1, got {self.solver_iterations!r}"
            )
        if self.actuator_time_constant_s < self.time_step_s:
            raise ValueError(
                f"SimConfig.actuator_time_constant_s ({self.actuator_time_constant_s}) must be at least "
                f"one time_step_s ({self.time_step_s})"
            )
        ratio = self.control_period_s / self.time_step_s
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"SimConfig.control_period_s ({self.control_period_s}) must be a whole number of "
                f"time_step_s ({self.time_step_s})"
            )

    @property
    def substeps(self) -> int:
        """Physics steps per control step (12 with the defaults)."""
        return round(self.control_period_s / self.time_step_s)

    @property
    def settle_steps(self) -> int:
        """Physics steps of the settle phase (120 with the defaults)."""
        return round(self.settle_s / self.time_step_s)

    @property
    def episode_s(self) -> float:
        """Simulated time of the recorded episode, s (20.05 with the defaults; the settle excluded)."""
        return self.n_control_steps * self.control_period_s

    @property
    def position_gain(self) -> float:
        """PyBullet ``positionGain`` that makes the motor a first-order servo of time constant
        ``actuator_time_constant_s``, whatever the time step: ``time_step_s / actuator_time_constant_s``.

        PyBullet's position motor asks for the joint rate ``position_gain * error / time_step_s`` (with
        ``velocityGain = 1`` the velocity terms cancel), so this gain gives ``error / time_constant``.
        """
        return self.time_step_s / self.actuator_time_constant_s

    def to_dict(self) -> dict[str, Any]:
        """All fields as a JSON-ready dict (the geometry nested)."""
        return asdict(self)

    def config_hash(self) -> str:
        """Short hex digest (12 chars of sha256) of the canonical JSON of every field.

        Floats are written with ``repr`` (round-trip exact), keys sorted, so two configs hash equal iff
        every setting is equal.
        """
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:12]

    def replace(self, **changes: Any) -> SimConfig:
        """A copy with some fields changed (validated like the constructor)."""
        from dataclasses import replace

        return replace(self, **changes)
