"""The hexapod as a PyBullet multibody: build it, drive its 12 joints, read its pose.

Link layout (``createMultiBody``; link index = joint index): leg ``k`` in motor order owns link
``2k`` (hip, on the swing joint, parent = base) and link ``2k + 1`` (leg, on the lift joint, parent =
the hip link). Joint axes are chosen per side so that a positive swing angle moves the foot forward and
a positive lift angle raises it, on both sides.
"""

from __future__ import annotations

import math

import numpy as np

from sim.config import SimConfig
from sim.cpg import FloatArray
from sim.morphology import Morphology, leg_layout
from sim.world import p

_BODY_RGBA = (0.55, 0.57, 0.62, 1.0)
#: Leg colours by tripod: {FL, RL, MR} orange, {ML, RR, FR} teal (motor order FL, ML, RL, RR, MR, FR).
_LEG_RGBA = ((0.95, 0.55, 0.15, 1.0), (0.15, 0.65, 0.7, 1.0)) * 3
_TRIPOD_OF_LEG = (0, 1, 0, 1, 0, 1)


def _quat_about_x(angle_rad: float) -> tuple[float, float, float, float]:
    """Quaternion ``(x, y, z, w)`` of a rotation by ``angle_rad`` about the x axis."""
    return (math.sin(angle_rad / 2.0), 0.0, 0.0, math.cos(angle_rad / 2.0))


class Hexapod:
    """One robot in a :class:`~sim.world.World`.

    Args:
        client: PyBullet client id.
        morphology: The leg scales.
        config: Geometry, friction and motor settings.
        visual: Give the links coloured visual shapes (rendering only; physics is identical).
    """

    def __init__(
        self, client: int, morphology: Morphology, config: SimConfig, *, visual: bool = False
    ) -> None:
        self.client = client
        self.config = config
        self.legs = leg_layout(morphology, config.geometry)
        self.body_id = self._build(visual)
        self.swing_joints = [2 * k for k in range(6)]
        self.lift_joints = [2 * k + 1 for k in range(6)]
        self.joint_indices = self.swing_joints + self.lift_joints
        self._torque_nm = config.joint_torque_limit_nm
        self._speed_rad_s = config.joint_speed_limit_rad_s
        self._kp = config.position_gain

    def _build(self, visual: bool) -> int:
        cfg, geo, cid = self.config, self.config.geometry, self.client
        half = [s / 2.0 for s in geo.body_size_m]
        body_shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        body_visual = -1
        if visual:
            body_visual = p.createVisualShape(
                p.GEOM_BOX, halfExtents=half, rgbaColor=_BODY_RGBA, physicsClientId=cid
            )
        hip_shape = p.createCollisionShape(p.GEOM_SPHERE, radius=geo.hip_radius_m, physicsClientId=cid)
        masses, shapes, visuals, positions, orientations = [], [], [], [], []
        inertial_pos, inertial_orn, parents, joint_types, axes = [], [], [], [], []
        self._leg_inertia: list[tuple[float, float, float]] = []
        for k, leg in enumerate(self.legs):
            # Hip link on the swing joint (about z; the sign makes positive = foot forward).
            masses.append(geo.hip_mass_kg)
            shapes.append(hip_shape)
            visuals.append(-1)
            positions.append(list(leg.hip_xyz_m))
            orientations.append([0.0, 0.0, 0.0, 1.0])
            inertial_pos.append([0.0, 0.0, 0.0])
            inertial_orn.append([0.0, 0.0, 0.0, 1.0])
            parents.append(0)
            joint_types.append(p.JOINT_REVOLUTE)
            axes.append([0.0, 0.0, -float(leg.side)])
            # Leg link on the lift joint (about the hip's x axis; positive = foot outward and up). The
            # capsule runs from the pivot to the foot, tilted outward by the splay angle.
            tilt = _quat_about_x(leg.side * geo.leg_splay_rad)
            centre = [
                0.0,
                leg.side * math.sin(geo.leg_splay_rad) * leg.length_m / 2.0,
                -math.cos(geo.leg_splay_rad) * leg.length_m / 2.0,
            ]
            cyl = leg.length_m - 2.0 * geo.leg_radius_m
            leg_shape = p.createCollisionShape(
                p.GEOM_CAPSULE,
                radius=geo.leg_radius_m,
                height=cyl,
                collisionFramePosition=centre,
                collisionFrameOrientation=tilt,
                physicsClientId=cid,
            )
            leg_visual = -1
            if visual:
                leg_visual = p.createVisualShape(
                    p.GEOM_CAPSULE,
                    radius=geo.leg_radius_m,
                    length=cyl,
                    visualFramePosition=centre,
                    visualFrameOrientation=tilt,
                    rgbaColor=_LEG_RGBA[k],
                    physicsClientId=cid,
                )
            masses.append(leg.mass_kg)
            shapes.append(leg_shape)
            visuals.append(leg_visual)
            positions.append([0.0, 0.0, 0.0])
            orientations.append([0.0, 0.0, 0.0, 1.0])
            inertial_pos.append(centre)
            inertial_orn.append(list(tilt))
            parents.append(2 * k + 1)
            joint_types.append(p.JOINT_REVOLUTE)
            axes.append([float(leg.side), 0.0, 0.0])
            # Solid rod about its centre, in the tilted inertial frame (z along the leg).
            r, length, m = geo.leg_radius_m, leg.length_m, leg.mass_kg
            i_perp = m * (3.0 * r * r + length * length) / 12.0
            self._leg_inertia.append((i_perp, i_perp, m * r * r / 2.0))
        body = p.createMultiBody(
            baseMass=geo.body_mass_kg,
            baseCollisionShapeIndex=body_shape,
            baseVisualShapeIndex=body_visual,
            basePosition=[0.0, 0.0, 1.0],
            linkMasses=masses,
            linkCollisionShapeIndices=shapes,
            linkVisualShapeIndices=visuals,
            linkPositions=positions,
            linkOrientations=orientations,
            linkInertialFramePositions=inertial_pos,
            linkInertialFrameOrientations=inertial_orn,
            linkParentIndices=parents,
            linkJointTypes=joint_types,
            linkJointAxis=axes,
            physicsClientId=cid,
        )
        p.changeDynamics(body, -1, lateralFriction=cfg.body_friction, restitution=0.0, physicsClientId=cid)
        for k in range(6):
            p.changeDynamics(
                body, 2 * k, lateralFriction=cfg.foot_friction, restitution=0.0, physicsClientId=cid
            )
            p.changeDynamics(
                body,
                2 * k + 1,
                lateralFriction=cfg.foot_friction,
                restitution=0.0,
                localInertiaDiagonal=self._leg_inertia[k],
                frictionAnchor=int(cfg.foot_friction_anchor),
                physicsClientId=cid,
            )
        return body

    def place(self, lift_rad: FloatArray, swing_rad: FloatArray, clearance_m: float = 1e-3) -> None:
        """Put the joints at the given angles and the body level at x = y = 0, feet just above ground.

        Args:
            lift_rad: ``(6,)`` lift angles, rad, motor order.
            swing_rad: ``(6,)`` swing angles, rad, motor order.
            clearance_m: Gap between the lowest foot and the ground, m.
        """
        geo, cid = self.config.geometry, self.client
        for k in range(6):
            p.resetJointState(self.body_id, self.swing_joints[k], float(swing_rad[k]), physicsClientId=cid)
            p.resetJointState(self.body_id, self.lift_joints[k], float(lift_rad[k]), physicsClientId=cid)
        # Lowest point of a foot: the centre of the capsule's end cap (at L - r from the pivot) minus r.
        r = geo.leg_radius_m
        drop = max(
            (leg.length_m - r) * math.cos(geo.leg_splay_rad + float(lift)) + r - geo.hip_z_m
            for leg, lift in zip(self.legs, lift_rad, strict=True)
        )
        drop = max(drop, geo.body_size_m[2] / 2.0)
        p.resetBasePositionAndOrientation(
            self.body_id, [0.0, 0.0, drop + clearance_m], [0.0, 0.0, 0.0, 1.0], physicsClientId=cid
        )

    def command(self, lift_rad: FloatArray, swing_rad: FloatArray) -> None:
        """Set the 12 position targets (swing then lift, motor order), held until the next command."""
        targets = [float(v) for v in swing_rad] + [float(v) for v in lift_rad]
        # One call per joint: pybullet 3.2.7's array form has no per-joint maxVelocity.
        for joint, target in zip(self.joint_indices, targets, strict=True):
            p.setJointMotorControl2(
                self.body_id,
                joint,
                p.POSITION_CONTROL,
                targetPosition=target,
                force=self._torque_nm,
                positionGain=self._kp,
                velocityGain=1.0,
                maxVelocity=self._speed_rad_s,
                physicsClientId=self.client,
            )

    def pose(self) -> tuple[FloatArray, float]:
        """Body position and tilt.

        Returns:
            ``(xyz_m, up_z)``: ``(3,)`` body-centre position in the world, m; and the z component of the
            body's up axis (1 = level, 0 = on its side, -1 = upside down).
        """
        pos, (qx, qy, _qz, _qw) = p.getBasePositionAndOrientation(self.body_id, physicsClientId=self.client)
        return np.array(pos, dtype=np.float64), 1.0 - 2.0 * (qx * qx + qy * qy)

    def joint_angles(self) -> tuple[FloatArray, FloatArray]:
        """``(lift_rad, swing_rad)``, each ``(6,)`` in motor order."""
        states = p.getJointStates(self.body_id, self.joint_indices, physicsClientId=self.client)
        q = np.array([s[0] for s in states])
        return q[6:], q[:6]
