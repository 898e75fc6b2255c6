"""The authors' central pattern generator (docs/algorithm.md §2), pure numpy.

Notation (one oscillator per motor, 12 in all):

- ``i = 0..5`` are the vertical ("lift") oscillators of the legs in motor order ``LEG_NAMES``
  (front-left, mid-left, rear-left, rear-right, mid-right, front-right); ``i + 6`` is the horizontal
  ("swing") oscillator of the same leg.
- ``phi`` (12,) phases in rad, ``r`` (12,) amplitudes, ``x`` (12,) offsets (both in actuator-stroke
  units, metres of the 0.1 m stroke of the V-REP model), with rates ``r_dot`` and ``x_dot``.
- ``W`` (12, 12) coupling weights and ``PSI`` (12, 12) phase biases, ``W[i, j]`` being the influence of
  oscillator ``j`` on oscillator ``i``.

One update is the explicit-Euler step of the source (``OscillatorNetwork.updateAll``): every phase
increment is computed from the old state and then applied; then amplitudes and offsets follow their
critically damped second-order filters with semi-implicit Euler. The network is stepped once per 50 ms
control step, after 1000 warm-up updates with no physics.

No simulator is imported here; :mod:`sim.rollout` feeds :meth:`Cpg.stroke_commands` to the physics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import astuple, dataclass

import numpy as np
import numpy.typing as npt

from sim.params import Param, validate_vector

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Legs in the source's motor order (``walkers/walker.py MOTOR_NAME_TEMPLATES``).
LEG_NAMES: tuple[str, ...] = ("front_left", "mid_left", "rear_left", "rear_right", "mid_right", "front_right")
N_LEGS = 6
N_OSCILLATORS = 12

#: The 8 controller parameters in the source order (docs/algorithm.md §1). Amplitudes and offsets are in
#: actuator-stroke metres (the V-REP prismatic stroke is 0.1 m; unit ``m of stroke``), the side gains
#: are plain multipliers of the motor commands (``factor``).
CONTROLLER_PARAMS: tuple[Param, ...] = (
    Param("cpg_freq", 1.0, 45.0, "rad/s"),
    Param("phase_offset", -math.pi, math.pi, "rad"),
    Param("amp_vert", 0.0, 0.4, "m of stroke"),
    Param("amp_horiz", 0.0, 0.4, "m of stroke"),
    Param("offset_vert", 0.0, 0.4, "m of stroke"),
    Param("offset_horiz", 0.0, 0.4, "m of stroke"),
    Param("gain_left", 0.5, 1.0, "factor"),
    Param("gain_right", 0.5, 1.0, "factor"),
)

#: CPG step, s: the source steps the network once per 50 ms control step, and the gait family depends on
#: it (at cpg_freq 45 rad/s only 2.8 samples fall in one cycle).
CPG_DT_S = 0.05
#: Gain ``a`` of the amplitude and offset filters (``R_GAINS_CONSTANT = X_GAINS_CONSTANT``), 1/s.
FILTER_GAIN = 20.0
#: Coupling weight between coupled oscillators (``COUPLING_WEIGHT``).
COUPLING_WEIGHT = 20.0
#: Warm-up updates before the first command (50 s of CPG time; the phases lock).
N_WARMUP_UPDATES = 1000
#: Half-width, in ``sin(phi)``, of the window over which :meth:`Cpg.encode` blends a falling command into
#: a rising one (0.2: about 0.4 rad of phase on each side of ``phi = 0`` and ``phi = pi``).
RISE_BLEND = 0.2
#: Alternating-tripod phase grouping g for legs [FL, ML, RL, RR, MR, FR]; tripods {FL, RL, MR} and
#: {ML, RR, FR}.
TRIPOD_GROUPS: tuple[float, ...] = (0.0, math.pi, 0.0, math.pi, 0.0, math.pi)


@dataclass(frozen=True)
class CpgParams:
    """The 8 controller parameters (docs/algorithm.md §1), validated on construction.

    Attributes:
        cpg_freq: Oscillator angular rate ω, rad/s (phase advances ``cpg_freq * 0.05`` rad per step).
        phase_offset: Lag Δ of each horizontal oscillator behind its leg's vertical one, rad.
        amp_vert: Amplitude R of the vertical oscillators, stroke m.
        amp_horiz: Amplitude R of the horizontal oscillators, stroke m.
        offset_vert: Offset X of the vertical oscillators, stroke m.
        offset_horiz: Offset X of the horizontal oscillators, stroke m.
        gain_left: Multiplier on both motor commands of the 3 left legs.
        gain_right: Multiplier on both motor commands of the 3 right legs.
    """

    cpg_freq: float
    phase_offset: float
    amp_vert: float
    amp_horiz: float
    offset_vert: float
    offset_horiz: float
    gain_left: float
    gain_right: float

    def __post_init__(self) -> None:
        checked = validate_vector(astuple(self), CONTROLLER_PARAMS, "controller")
        for param, value in zip(CONTROLLER_PARAMS, checked, strict=True):
            object.__setattr__(self, param.name, value)

    @classmethod
    def from_sequence(cls, values: Sequence[float]) -> CpgParams:
        """Build from 8 numbers in ``CONTROLLER_PARAMS`` order.

        Raises:
            ValueError: Wrong count, a non-finite value or one outside its bounds (the message names the
                parameter and its bounds).
        """
        return cls(*validate_vector(values, CONTROLLER_PARAMS, "controller"))

    def as_tuple(self) -> tuple[float, ...]:
        """The 8 values in ``CONTROLLER_PARAMS`` order."""
        return astuple(self)

    def leg_gains(self) -> FloatArray:
        """``(6,)`` per-leg gain: ``gain_left`` for legs 0-2, ``gain_right`` for legs 3-5."""
        return np.array([self.gain_left] * 3 + [self.gain_right] * 3, dtype=np.float64)


def coupling_matrices(phase_offset: float) -> tuple[FloatArray, FloatArray]:
    """Coupling weights and phase biases of the tripod network (``Gait.generate_coupling``).

    Args:
        phase_offset: Δ, rad: the horizontal oscillator of a leg settles at ``phi_vert - Δ``.

    Returns:
        ``(W, PSI)``, both ``(12, 12)``. ``W[i, j] = 20`` between all vertical oscillators (``i = j``
        included, harmless since ``sin 0 = 0``) and between each leg's vertical and horizontal pair;
        0 otherwise. ``PSI[i, j] = g_j - g_i`` among verticals, ``PSI[i, i+6] = -Δ``,
        ``PSI[i+6, i] = +Δ``.
    """
    g = np.asarray(TRIPOD_GROUPS, dtype=np.float64)
    W = np.zeros((N_OSCILLATORS, N_OSCILLATORS))
    PSI = np.zeros((N_OSCILLATORS, N_OSCILLATORS))
    W[:N_LEGS, :N_LEGS] = COUPLING_WEIGHT
    PSI[:N_LEGS, :N_LEGS] = g[None, :] - g[:, None]
    for i in range(N_LEGS):
        W[i, i + N_LEGS] = W[i + N_LEGS, i] = COUPLING_WEIGHT
        PSI[i, i + N_LEGS] = -phase_offset
        PSI[i + N_LEGS, i] = phase_offset
    return W, PSI


class Cpg:
    """The 12-oscillator tripod network of one controller, with the source's encoding.

    Typical use, one episode::

        cpg = Cpg(params)           # builds the network and runs the 1000 warm-up updates
        for _ in range(401):
            cmd_v, cmd_h = cpg.encode()   # (6,), (6,) commands, stroke m, before the gains
            ...                           # send -gain * cmd to the motors, advance 50 ms
            cpg.update()

    Args:
        params: The controller.
        warmup_updates: Updates run at construction (the source's 1000; 0 leaves the initial state).
    """

    def __init__(self, params: CpgParams, *, warmup_updates: int = N_WARMUP_UPDATES) -> None:
        if warmup_updates < 0:
            raise ValueError(f"warmup_updates must be >= 0, got {warmup_updates}")
        self.params = params
        self.dt = CPG_DT_S
        self.omega = params.cpg_freq
        self.W, self.PSI = coupling_matrices(params.phase_offset)
        # Targets: every vertical oscillator gets (R_l, X_l), every horizontal one (R_f, X_f).
        self.R = np.array([params.amp_vert] * N_LEGS + [params.amp_horiz] * N_LEGS)
        self.X = np.array([params.offset_vert] * N_LEGS + [params.offset_horiz] * N_LEGS)
        # Initial state: phi = 0 except phi_0 = 0.01; r and x start at their targets, rates at 0.
        self.phi = np.zeros(N_OSCILLATORS)
        self.phi[0] = 0.01
        self.r = self.R.copy()
        self.x = self.X.copy()
        self.r_dot = np.zeros(N_OSCILLATORS)
        self.x_dot = np.zeros(N_OSCILLATORS)
        for _ in range(warmup_updates):
            self.update()

    def update(self) -> None:
        """One explicit-Euler step of ``dt = 0.05`` s (``OscillatorNetwork.updateAll``)."""
        dt, a = self.dt, FILTER_GAIN
        # 1) all phase increments from the current state, then apply them:
        #    dphi_i = dt * (omega + sum_j W_ij r_j sin(phi_j - phi_i - PSI_ij))
        diff = self.phi[None, :] - self.phi[:, None] - self.PSI
        dphi = dt * (self.omega + (self.W * self.r[None, :] * np.sin(diff)).sum(axis=1))
        self.phi = self.phi + dphi
        # 2) amplitude and offset: critically damped 2nd-order filters, semi-implicit Euler.
        self.r_dot = self.r_dot + dt * a * (a / 4.0 * (self.R - self.r) - self.r_dot)
        self.r = self.r + dt * self.r_dot
        self.x_dot = self.x_dot + dt * a * (a / 4.0 * (self.X - self.x) - self.x_dot)
        self.x = self.x + dt * self.x_dot

    def outputs(self) -> FloatArray:
        """``(12,)`` raw oscillator outputs ``o = x + r cos(phi)``, stroke m."""
        return self.x + self.r * np.cos(self.phi)

    def increasing(self) -> BoolArray:
        """``(12,)`` True where the output is rising, ``sin(phi) < 0``.

        The source tests ``sign(-r sin(phi))``, which is never positive at ``r = 0``: an amplitude of
        exactly 0 then switched the whole gait (no lift phase, all legs in step) while 1e-7 did not. The
        ``r -> 0+`` limit used here has no such switch.
        """
        return np.sin(self.phi) < 0.0

    def rising_weight(self) -> FloatArray:
        """``(12,)`` how far each oscillator is in its rising half, in [0, 1] (1 = rising).

        ``clip(1/2 - sin(phi) / (2 RISE_BLEND), 0, 1)``: 1 where ``sin(phi) < -RISE_BLEND``, 0 where
        ``sin(phi) > RISE_BLEND``, linear in between. It replaces the source's hard test so that the
        commands are continuous in the phase, hence in every controller parameter.
        """
        return np.clip(0.5 - np.sin(self.phi) / (2.0 * RISE_BLEND), 0.0, 1.0)

    def encode(self) -> tuple[FloatArray, FloatArray]:
        """Per-leg motor commands: the source's four-case encoding (``CpgController.encode``), made continuous.

        ===========  ===========  ============  ==============
        v rising     h rising     vertical cmd  horizontal cmd
        ===========  ===========  ============  ==============
        yes          yes          o_v           o_h
        no           yes          max_v         o_h
        no           no           max_v         max_h
        yes          no           o_v           min_h
        ===========  ===========  ============  ==============

        with ``max = max(x + r, x - r)`` and ``min = min(x + r, x - r)``. The source switches between the
        cases at ``sin(phi) = 0``, where the output drops from ``max`` to ``min`` at once; here the cases
        are blended by :meth:`rising_weight` ``w`` (``cmd_v = w_v o_v + (1 - w_v) max_v``, and the same
        for the horizontal command, whose "not rising" value is itself a blend of ``min_h`` and ``max_h``
        by ``w_v``). Away from the blend window (``|sin(phi)| < RISE_BLEND``, about 13 % of a cycle) the
        commands are the source's exactly; inside it the drop becomes a steep ramp. So no parameter value
        switches the gait family, and an infinitesimal change of a parameter changes every command
        infinitesimally (``tests/sim/test_sim_cpg.py`` checks it along every parameter).

        Returns:
            ``(cmd_vert, cmd_horiz)``, each ``(6,)`` in leg order, stroke m, before the side gains.
        """
        o = self.outputs()
        w = self.rising_weight()
        hi = np.maximum(self.x + self.r, self.x - self.r)
        lo = np.minimum(self.x + self.r, self.x - self.r)
        v, h = slice(0, N_LEGS), slice(N_LEGS, N_OSCILLATORS)
        w_v, w_h = w[v], w[h]
        cmd_v = w_v * o[v] + (1.0 - w_v) * hi[v]
        falling_h = w_v * lo[h] + (1.0 - w_v) * hi[h]
        cmd_h = w_h * o[h] + (1.0 - w_h) * falling_h
        return cmd_v, cmd_h

    def motor_targets(self) -> tuple[FloatArray, FloatArray]:
        """The source's motor targets ``-gain * cmd`` (``Leg.extendZ`` / ``Leg.extendX``).

        Returns:
            ``(target_vert, target_horiz)``, each ``(6,)``, stroke m (negative = actuator extended).
        """
        cmd_v, cmd_h = self.encode()
        gains = self.params.leg_gains()
        return -gains * cmd_v, -gains * cmd_h


STROKE_POLARITIES: tuple[str, ...] = ("power_stroke", "literal")


def stroke_to_angles(
    target_vert: FloatArray,
    target_horiz: FloatArray,
    *,
    stroke_m: float,
    lift_max_rad: float,
    swing_max_rad: float,
    polarity: str = "power_stroke",
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Map prismatic motor targets onto the revolute lift and swing angles (docs/algorithm.md §7).

    The V-REP actuators are prismatic joints with range [-stroke, 0]; a target ``-d`` is reached only
    inside that range, so the stroke used is ``s = clip(d, 0, stroke) / stroke`` in [0, 1]. Which way
    the linkage turns the leg for a larger stroke was not decoded from the scene; ``polarity`` chooses:

    - ``"power_stroke"`` (default): a larger stroke pushes the foot down and back,
      lift = ``lift_max * (1 - s)``, swing = ``swing_max * (1 - 2 s)``. The encoding's slow ramp of the
      command is then the leg's stance (power) stroke and its quick drop to ``min`` (a steep ramp, see
      :meth:`Cpg.encode`) is a release that lifts the foot and returns it forward.
    - ``"literal"``: the map read literally, lift = ``lift_max * s``, swing = ``swing_max * (2 s - 1)``.
      Then the drop slams the lifted legs down under load every half cycle.

    Lift 0 is the foot's lowest position (positive raises it); positive swing moves it forward.

    Args:
        target_vert: ``(6,)`` vertical motor targets ``-gain * cmd``, stroke m.
        target_horiz: ``(6,)`` horizontal motor targets, stroke m.
        stroke_m: Actuator stroke, m (0.1 in the scene).
        lift_max_rad: Lift range, rad.
        swing_max_rad: Swing half-range, rad.
        polarity: ``"power_stroke"`` or ``"literal"``.

    Returns:
        ``(lift_rad, swing_rad, saturated)``: ``(6,)``, ``(6,)`` and ``(12,)`` (vertical then horizontal),
        ``saturated`` True where the target fell outside the stroke and was clipped.
    """
    d = -np.concatenate([target_vert, target_horiz])
    saturated = (d < 0.0) | (d > stroke_m)
    s = np.clip(d, 0.0, stroke_m) / stroke_m
    if polarity == "power_stroke":
        s = 1.0 - s
    elif polarity != "literal":
        raise ValueError(f"unknown stroke polarity {polarity!r}; expected one of {STROKE_POLARITIES}")
    lift = lift_max_rad * s[:N_LEGS]
    swing = swing_max_rad * (2.0 * s[N_LEGS:] - 1.0)
    return lift, swing, saturated
