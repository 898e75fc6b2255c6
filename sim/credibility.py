"""Credibility figures of an episode: is the robot walking, or exploiting the simulator?

A high reward alone does not say the gait is physical. These figures, measured on every physics step of
the recorded episode (the settle excluded), say how the distance was made:

- ``airborne_fraction``: share of physics steps with no contact at all between the robot (any link) and
  the ground. A contact is a point of PyBullet's contact manifold that carries a positive normal force
  (the manifold also keeps points a few millimetres apart, which do not touch). A walking robot always has a foot down; a robot that covers its distance in ballistic hops
  does not.
- ``power_peak_w``, ``power_mean_w``: positive mechanical power of the 12 joints, W. Per physics step,
  ``sum_j max(tau_j * omega_j, 0)`` with PyBullet's applied motor torque and joint velocity; the peak
  and the mean over the steps. Servos of a ~2 kg robot deliver tens of watts, not kilowatts.
- ``stance_slip_m_s``: mean horizontal speed of the contact points of the feet that touch the ground
  (the material point of the leg at the contact, ``v_com + omega x (p - com)``), averaged over every
  (physics step, foot in contact) sample, m/s. 0 for a robot whose feet never touch.
- ``body_speed_m_s``: mean horizontal speed of the body over the steps, m/s.
- ``slip_ratio``: ``stance_slip_m_s / body_speed_m_s``, the body speed floored at
  :data:`SPEED_FLOOR_M_S` so that a robot standing still gets a finite figure. A gait that pushes on
  planted feet has a ratio well below 1; feet that skate at the body's speed or faster give >= 1.
- ``noslip_bound_m``: how far the executed joint motion could carry the body if the feet did not slip.
  The foot of leg ``k`` sits ``rho_k = (L_k - r) * sin(splay + lift_k)`` from its vertical swing axis
  (``L_k`` the leg length, ``r`` the capsule radius, so ``L_k - r`` reaches the centre of the foot's end
  cap), so a swing from ``a`` to ``b`` moves it ``rho_k * (sin a - sin b)`` backwards along the body.
  Per physics step the bound takes the largest backward travel among the six legs (any leg may be the
  one pushing; ``lift_k`` is the mean of the step's two lift angles), and sums over the steps. The
  direction follows the travel: for a robot that ends behind its start the forward travel is summed
  instead.
- ``noslip_ratio``: ``|dx| / noslip_bound_m`` (the bound floored at :data:`BOUND_FLOOR_M`). Above 1 the
  robot moved further than its legs could have carried it without sliding.
- ``pitch_peak_deg``, ``roll_peak_deg``: largest ``|pitch|`` and ``|roll|`` of the body (z-y-x Euler
  angles of the base orientation), degrees.
- ``contact_force_peak_bw``: largest total ground normal force on the robot in one physics step, in
  body weights (``M g``). Impacts of several times the weight mark hard landings.

:class:`CredibilityCollector` gathers the raw readings while the episode runs (a handful of cheap
PyBullet queries per physics step, no computation) and reduces them with numpy at the end. Reading the
state changes nothing in the simulation, so episodes stay bit-identical.

:func:`refined_configs` gives the two refinements of a :class:`~sim.config.SimConfig` a converged
result must survive (twice the solver iterations, half the time step with the actuator unchanged), used
by ``fabloop sim audit``.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.world import p

if TYPE_CHECKING:
    from sim.config import SimConfig
    from sim.hexapod import Hexapod

#: Floor of the body speed in ``slip_ratio``, m/s (a standing robot's body barely moves).
SPEED_FLOOR_M_S = 1e-3
#: Floor of the no-slip bound in ``noslip_ratio``, m (a robot commanded to stand has a bound near 0).
BOUND_FLOOR_M = 1e-3

#: Audit flag thresholds: a refinement may cost at most this share of the reward.
MAX_REFINEMENT_LOSS = 0.25
#: Audit flag thresholds: at most this share of the time with no ground contact.
MAX_AIRBORNE_FRACTION = 0.30
#: Audit flag thresholds: at most this multiple of the no-slip bound.
MAX_NOSLIP_RATIO = 1.2


@dataclass(frozen=True)
class CredibilityFigures:
    """The figures of one episode (definitions in the module docstring).

    Attributes:
        airborne_fraction: Share of physics steps with no robot-ground contact.
        power_peak_w: Peak positive joint power, W.
        power_mean_w: Mean positive joint power, W.
        stance_slip_m_s: Mean horizontal contact-point speed of the feet in contact, m/s.
        body_speed_m_s: Mean horizontal body speed, m/s.
        slip_ratio: ``stance_slip_m_s / max(body_speed_m_s, SPEED_FLOOR_M_S)``.
        noslip_bound_m: Distance the executed swing/lift motion allows without foot slip, m.
        noslip_ratio: ``|dx| / max(noslip_bound_m, BOUND_FLOOR_M)``.
        pitch_peak_deg: Largest absolute body pitch, degrees.
        roll_peak_deg: Largest absolute body roll, degrees.
        contact_force_peak_bw: Largest total ground normal force, body weights.
        n_samples: Physics steps sampled.
    """

    airborne_fraction: float
    power_peak_w: float
    power_mean_w: float
    stance_slip_m_s: float
    body_speed_m_s: float
    slip_ratio: float
    noslip_bound_m: float
    noslip_ratio: float
    pitch_peak_deg: float
    roll_peak_deg: float
    contact_force_peak_bw: float
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready."""
        return asdict(self)

    def figures_dict(self) -> dict[str, float]:
        """The figures without ``n_samples`` (the fields :class:`~sim.rollout.RolloutResult` carries)."""
        return {name: getattr(self, name) for name in FIGURE_NAMES}


#: Names of the figures, in :class:`CredibilityFigures` order (``n_samples`` excluded).
FIGURE_NAMES: tuple[str, ...] = tuple(f.name for f in fields(CredibilityFigures) if f.name != "n_samples")


class CredibilityCollector:
    """Reads the robot's state after every physics step and turns it into :class:`CredibilityFigures`.

    Call :meth:`begin` once when the recorded episode starts (after the settle), :meth:`sample` after
    each physics step, and :meth:`figures` at the end.

    Args:
        client: PyBullet client id.
        body_id: The robot's multibody id.
        plane_id: The ground's body id.
        swing_joints: ``(6,)`` swing joint indices, leg order.
        lift_joints: ``(6,)`` lift joint indices, leg order; each lift joint's link is that leg's foot.
        reach_m: ``(6,)`` distance from the lift pivot to the centre of the foot's end cap, ``L_k - r``, m.
        splay_rad: Outward tilt of a leg at zero lift, rad.
        weight_n: Robot weight ``M g``, N.
    """

    def __init__(
        self,
        client: int,
        body_id: int,
        plane_id: int,
        swing_joints: Sequence[int],
        lift_joints: Sequence[int],
        *,
        reach_m: Sequence[float],
        splay_rad: float,
        weight_n: float,
    ) -> None:
        if len(swing_joints) != len(lift_joints) or len(reach_m) != len(lift_joints):
            raise ValueError("swing_joints, lift_joints and reach_m must have one entry per leg")
        self._cid = client
        self._body = body_id
        self._plane = plane_id
        self._n_legs = len(lift_joints)
        self._joints = [int(j) for j in swing_joints] + [int(j) for j in lift_joints]
        self._feet = [int(j) for j in lift_joints]
        self._leg_of_link = {link: k for k, link in enumerate(self._feet)}
        self._reach = np.asarray(reach_m, dtype=np.float64)
        self._splay = float(splay_rad)
        self._weight = float(weight_n)
        self._reset()

    def _reset(self) -> None:
        # Plain floats in flat arrays: keeping PyBullet's tuples for thousands of steps would make the
        # garbage collector rescan them over and over (it tripled the episode's cost).
        self._angles = array("d")  # 12 joint angles per reading (the start, then every step)
        self._joint_power = array("d")  # 12 values tau * omega per step
        self._quats = array("d")  # 4 per step
        self._speeds = array("d")  # body horizontal speed per step
        self._forces = array("d")  # total normal force per step
        self._n = 0
        self._n_airborne = 0
        self._slip_sum = 0.0
        self._slip_count = 0

    @classmethod
    def for_robot(cls, robot: Hexapod, plane_id: int, config: SimConfig) -> CredibilityCollector:
        """A collector for a built :class:`~sim.hexapod.Hexapod` (its legs, joints and mass)."""
        geo = config.geometry
        mass = geo.body_mass_kg + sum(leg.mass_kg + geo.hip_mass_kg for leg in robot.legs)
        return cls(
            robot.client,
            robot.body_id,
            plane_id,
            robot.swing_joints,
            robot.lift_joints,
            reach_m=[leg.length_m - geo.leg_radius_m for leg in robot.legs],
            splay_rad=geo.leg_splay_rad,
            weight_n=mass * config.gravity_m_s2,
        )

    def begin(self) -> None:
        """Start a recording: the joint angles the episode starts from (the first step's travel needs them)."""
        self._reset()
        states = p.getJointStates(self._body, self._joints, physicsClientId=self._cid)
        self._angles.extend([s[0] for s in states])

    def sample(self) -> None:
        """Read the state after one physics step (contacts, joints, base pose and velocity, feet)."""
        cid, body = self._cid, self._body
        self._n += 1
        states = p.getJointStates(body, self._joints, physicsClientId=cid)
        self._angles.extend([s[0] for s in states])
        self._joint_power.extend([s[1] * s[3] for s in states])
        self._quats.extend(p.getBasePositionAndOrientation(body, physicsClientId=cid)[1])
        vx, vy, _ = p.getBaseVelocity(body, physicsClientId=cid)[0]
        self._speeds.append(math.hypot(vx, vy))
        # Bullet keeps manifold points up to a small gap apart; only those carrying force are contacts
        contacts = [
            c for c in p.getContactPoints(bodyA=body, bodyB=self._plane, physicsClientId=cid) if c[9] > 0.0
        ]
        if not contacts:
            self._n_airborne += 1
            self._forces.append(0.0)
            return
        self._forces.append(sum(c[9] for c in contacts))
        leg_of = self._leg_of_link
        points: dict[int, list[Any]] = {}
        for c in contacts:
            k = leg_of.get(c[3])
            if k is not None:  # a foot (the body and hip links are not)
                points.setdefault(k, []).append(c[5])
        if not points:
            return
        legs = sorted(points)
        # forward kinematics: the link velocities after this step (without it PyBullet returns the
        # ones cached before the step's integration)
        links = p.getLinkStates(
            body,
            [self._feet[k] for k in legs],
            computeLinkVelocity=1,
            computeForwardKinematics=1,
            physicsClientId=cid,
        )
        for k, link in zip(legs, links, strict=True):
            (cx, cy, cz), (ux, uy, _), (wx, wy, wz) = link[0], link[6], link[7]
            total = 0.0
            for px, py, pz in points[k]:
                rx, ry, rz = px - cx, py - cy, pz - cz
                total += math.hypot(ux + wy * rz - wz * ry, uy + wz * rx - wx * rz)
            self._slip_sum += total / len(points[k])
            self._slip_count += 1

    def figures(self, dx: float) -> CredibilityFigures:
        """Reduce the readings to the figures.

        Args:
            dx: Body displacement along +x over the episode, m (for ``noslip_ratio``).

        Returns:
            The episode's :class:`CredibilityFigures` (all zero if no step was sampled).

        Raises:
            RuntimeError: :meth:`begin` was not called.
        """
        if not self._angles:
            raise RuntimeError("CredibilityCollector.begin() was not called")
        n, n_legs = self._n, self._n_legs
        if n == 0:
            return CredibilityFigures(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
        angles = np.frombuffer(self._angles, dtype=np.float64).reshape(n + 1, 2 * n_legs)
        power = np.maximum(np.frombuffer(self._joint_power, dtype=np.float64).reshape(n, -1), 0.0).sum(axis=1)
        bound_back, bound_fwd = noslip_bounds(
            angles[:, :n_legs], angles[:, n_legs:], reach_m=self._reach, splay_rad=self._splay
        )
        bound = bound_back if dx >= 0.0 else bound_fwd
        roll, pitch = roll_pitch_rad(np.frombuffer(self._quats, dtype=np.float64).reshape(n, 4))
        body_speed = float(np.mean(self._speeds))
        stance_slip = self._slip_sum / self._slip_count if self._slip_count else 0.0
        return CredibilityFigures(
            airborne_fraction=self._n_airborne / n,
            power_peak_w=float(power.max()),
            power_mean_w=float(power.mean()),
            stance_slip_m_s=stance_slip,
            body_speed_m_s=body_speed,
            slip_ratio=stance_slip / max(body_speed, SPEED_FLOOR_M_S),
            noslip_bound_m=bound,
            noslip_ratio=abs(float(dx)) / max(bound, BOUND_FLOOR_M),
            pitch_peak_deg=float(np.degrees(np.abs(pitch).max())),
            roll_peak_deg=float(np.degrees(np.abs(roll).max())),
            contact_force_peak_bw=max(self._forces) / self._weight,
            n_samples=n,
        )


def noslip_bounds(
    swing_rad: np.ndarray, lift_rad: np.ndarray, *, reach_m: Sequence[float] | np.ndarray, splay_rad: float
) -> tuple[float, float]:
    """Distances the joint motion allows without foot slip, backwards and forwards, m.

    Args:
        swing_rad: ``(n + 1, legs)`` swing angles at the start and after each of ``n`` steps, rad.
        lift_rad: ``(n + 1, legs)`` lift angles, rad.
        reach_m: ``(legs,)`` pivot to end-cap centre, ``L_k - r``, m.
        splay_rad: Leg splay at zero lift, rad.

    Returns:
        ``(backward, forward)``: the sum over steps of the largest backward (forward) foot travel
        ``rho_k * |sin swing_k(t) - sin swing_k(t + 1)|`` among the legs moving that way, with
        ``rho_k = reach_k * sin(splay + lift_k)`` at the step's mean lift.
    """
    swing = np.asarray(swing_rad, dtype=np.float64)
    lift = np.asarray(lift_rad, dtype=np.float64)
    if len(swing) < 2:
        return 0.0, 0.0
    rho = np.asarray(reach_m, dtype=np.float64) * np.sin(splay_rad + 0.5 * (lift[:-1] + lift[1:]))
    travel = rho * (np.sin(swing[:-1]) - np.sin(swing[1:]))  # > 0: the foot moves backwards
    backward = float(np.maximum(travel.max(axis=1), 0.0).sum())
    forward = float(np.maximum((-travel).max(axis=1), 0.0).sum())
    return backward, forward


def roll_pitch_rad(quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll (about x) and pitch (about y) of ``(n, 4)`` quaternions ``(x, y, z, w)``, z-y-x Euler, rad."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    qx, qy, qz, qw = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    pitch = np.arcsin(np.clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
    return roll, pitch


def refined_configs(config: SimConfig) -> dict[str, SimConfig]:
    """The settings an audit re-simulates a robot under, keyed by name.

    - ``"default"``: ``config`` itself;
    - ``"solver_x2"``: twice the constraint-solver iterations;
    - ``"dt_half"``: half the physics time step with the actuator's response held fixed. The control
      period stays 50 ms (twice the substeps) and the settle keeps its duration. The actuator is defined
      by its time constant and its speed and torque limits, none of which depends on the step (the
      PyBullet gain is derived from the step and the time constant), so only the step changes.

    Args:
        config: The reference settings.

    Returns:
        ``{"default", "solver_x2", "dt_half"}`` configs.
    """
    return {
        "default": config,
        "solver_x2": config.replace(solver_iterations=2 * config.solver_iterations),
        "dt_half": config.replace(time_step_s=config.time_step_s / 2.0),
    }


def flag_reasons(
    rewards: dict[str, float],
    figures: dict[str, float],
    *,
    max_loss: float = MAX_REFINEMENT_LOSS,
    max_airborne: float = MAX_AIRBORNE_FRACTION,
    max_noslip: float = MAX_NOSLIP_RATIO,
) -> list[str]:
    """Why an audited robot is not credible (an empty list if it is).

    Rules: a refinement (any key of ``rewards`` other than ``"default"``) costs more than ``max_loss``
    of a positive default reward; the robot is airborne more than ``max_airborne`` of the time; or it
    beats its no-slip bound by more than ``max_noslip - 1`` (``noslip_ratio > max_noslip``). A robot
    whose default reward is not positive cannot lose a share of it; only the other rules apply.

    Args:
        rewards: Reward under each setting, with ``"default"`` among them, m.
        figures: The default episode's figures (``airborne_fraction``, ``noslip_ratio``).

    Returns:
        Short reasons, e.g. ``["dt_half -31 %", "airborne 45 %"]``.
    """
    reasons = []
    base = rewards["default"]
    for name, value in rewards.items():
        if name == "default" or base <= 0.0:
            continue
        change = (value - base) / base
        if change < -max_loss:
            reasons.append(f"{name} {100.0 * change:+.0f} %")
    if figures["airborne_fraction"] > max_airborne:
        reasons.append(f"airborne {100.0 * figures['airborne_fraction']:.0f} %")
    if figures["noslip_ratio"] > max_noslip:
        reasons.append(f"{figures['noslip_ratio']:.2f}x no-slip bound")
    return reasons
