"""The PyBullet body: joint sign conventions, masses, placement, no self-collision, motor tracking."""

import numpy as np
import pytest

from sim.config import SimConfig
from sim.hexapod import Hexapod
from sim.morphology import Morphology
from sim.world import World, p

CFG = SimConfig()


@pytest.fixture
def world():
    with World(CFG) as w:
        w.reset()
        yield w


def foot_xyz(robot: Hexapod, leg: int, *, inset_m: float = 0.0) -> np.ndarray:
    """World position of the lower end of the leg capsule's axis, ``inset_m`` short of the tip."""
    state = p.getLinkState(
        robot.body_id, robot.lift_joints[leg], computeForwardKinematics=1, physicsClientId=robot.client
    )
    com, orn = np.array(state[0]), state[1]
    axis = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]  # inertial z runs along the leg
    half = robot.legs[leg].length_m / 2 - inset_m
    ends = (com + axis * half, com - axis * half)
    return min(ends, key=lambda e: e[2])


def test_joint_signs_lift_raises_and_swing_moves_forward(world):
    robot = Hexapod(world.client, Morphology(), CFG)
    zeros = np.zeros(6)
    robot.place(zeros, zeros, clearance_m=0.5)
    base = [foot_xyz(robot, k) for k in range(6)]
    for k in range(6):
        p.resetJointState(robot.body_id, robot.lift_joints[k], 0.3, physicsClientId=world.client)
    lifted = [foot_xyz(robot, k) for k in range(6)]
    for k in range(6):
        assert lifted[k][2] > base[k][2] + 0.05, f"leg {k}: positive lift must raise the foot"
        assert abs(lifted[k][1]) > abs(base[k][1]), f"leg {k}: lift swings the foot outward"
        p.resetJointState(robot.body_id, robot.lift_joints[k], 0.0, physicsClientId=world.client)
        p.resetJointState(robot.body_id, robot.swing_joints[k], 0.3, physicsClientId=world.client)
    swung = [foot_xyz(robot, k) for k in range(6)]
    for k in range(6):
        assert swung[k][0] > base[k][0] + 0.03, f"leg {k}: positive swing must move the foot forward"


def test_masses_and_leg_lengths(world):
    robot = Hexapod(world.client, Morphology(1.4, 1.0, 0.7), CFG)
    masses = [p.getDynamicsInfo(robot.body_id, j, physicsClientId=world.client)[0] for j in range(-1, 12)]
    geo = CFG.geometry
    assert masses[0] == pytest.approx(geo.body_mass_kg)
    assert masses[0] / sum(masses) > 0.85
    assert p.getNumJoints(robot.body_id, physicsClientId=world.client) == 12
    kinds = {p.getJointInfo(robot.body_id, j, physicsClientId=world.client)[2] for j in range(12)}
    assert kinds == {p.JOINT_REVOLUTE}
    zeros = np.zeros(6)
    robot.place(zeros, zeros, clearance_m=0.5)
    drops = [robot.pose()[0][2] - foot_xyz(robot, k)[2] for k in range(6)]
    # front legs 1.4x, rear 0.7x: the front feet reach lower
    assert drops[0] > drops[1] > drops[2] and drops[5] > drops[4] > drops[3]


def test_place_puts_the_lowest_foot_just_above_ground(world):
    robot = Hexapod(world.client, Morphology(0.8, 1.3, 1.0), CFG)
    lift = np.array([0.1, 0.0, 0.4, 0.2, 0.0, 0.5])
    robot.place(lift, np.zeros(6), clearance_m=1e-3)
    r = CFG.geometry.leg_radius_m
    lowest = min(foot_xyz(robot, k, inset_m=r)[2] for k in range(6)) - r  # bottom of the end cap
    assert lowest == pytest.approx(1e-3, abs=1e-6)


def test_no_self_collision(world):
    robot = Hexapod(world.client, Morphology(1.4, 1.4, 1.4), CFG)
    swing = np.array([0.35, -0.35, 0.35, -0.35, 0.35, -0.35])  # neighbours swung towards each other
    robot.place(np.full(6, 0.5), swing, clearance_m=0.3)
    p.stepSimulation(physicsClientId=world.client)
    own = p.getContactPoints(bodyA=robot.body_id, bodyB=robot.body_id, physicsClientId=world.client)
    assert own == ()


def _step_response(cfg: SimConfig, n_control_steps: int = 8):
    """Joint angles and peak |speed| / |torque| after a full step command of the swing tripod, per control step."""
    with World(cfg) as w:
        w.reset()
        robot = Hexapod(w.client, Morphology(1.4, 1.4, 1.4), cfg)  # the heaviest legs
        down, back = np.zeros(6), np.full(6, -cfg.swing_max_rad)
        robot.place(down, back)
        robot.command(down, back)
        for _ in range(round(1.0 / cfg.time_step_s)):
            p.stepSimulation(physicsClientId=w.client)
        swing_tripod = np.array([1, 0, 1, 0, 1, 0], dtype=bool)
        lift_t = np.where(swing_tripod, cfg.lift_max_rad, 0.0)
        swing_t = np.where(swing_tripod, cfg.swing_max_rad, -cfg.swing_max_rad)
        robot.command(lift_t, swing_t)
        angles, peak_speed, peak_torque = [], 0.0, 0.0
        for _ in range(n_control_steps):
            for _ in range(cfg.substeps):
                p.stepSimulation(physicsClientId=w.client)
                states = p.getJointStates(robot.body_id, robot.joint_indices, physicsClientId=w.client)
                peak_speed = max(peak_speed, max(abs(s[1]) for s in states))
                peak_torque = max(peak_torque, max(abs(s[3]) for s in states))
            lift, swing = robot.joint_angles()
            angles.append(np.concatenate([lift[swing_tripod], swing[swing_tripod]]))
        target = np.concatenate([lift_t[swing_tripod], swing_t[swing_tripod]])
    return np.array(angles), target, peak_speed, peak_torque


def test_actuators_respect_the_speed_and_torque_limits_and_reach_the_target():
    angles, target, peak_speed, peak_torque = _step_response(CFG)
    assert peak_speed <= CFG.joint_speed_limit_rad_s * 1.02
    assert peak_torque <= CFG.joint_torque_limit_nm * 1.0001
    # the 0.7 rad swing cannot be covered in one 50 ms control step at 6 rad/s (0.3 rad at most) ...
    swing_start = -CFG.swing_max_rad
    assert np.all(angles[0][3:] - swing_start <= CFG.joint_speed_limit_rad_s * CFG.control_period_s * 1.02)
    # ... but it is reached within 8 control steps (0.4 s)
    assert np.abs(angles[-1] - target).max() < 0.01


def test_actuator_response_does_not_depend_on_the_time_step():
    coarse, *_ = _step_response(CFG)
    fine, *_ = _step_response(CFG.replace(time_step_s=CFG.time_step_s / 2))
    # the same servo, integrated more finely: the trajectories agree to a few hundredths of a radian,
    # where a gain fixed per physics step would have doubled the actuator's speed
    assert np.abs(coarse - fine).max() < 0.03
    assert CFG.replace(time_step_s=CFG.time_step_s / 2).position_gain == pytest.approx(CFG.position_gain / 2)
