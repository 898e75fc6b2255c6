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


def test_position_motors_track_a_full_step_within_two_control_steps(world):
    robot = Hexapod(world.client, Morphology(1.4, 1.4, 1.4), CFG)  # the heaviest legs
    down, back = np.zeros(6), np.full(6, -CFG.swing_max_rad)
    robot.place(down, back)
    robot.command(down, back)
    for _ in range(240):
        p.stepSimulation(physicsClientId=world.client)
    swing_tripod = np.array([1, 0, 1, 0, 1, 0], dtype=bool)
    lift_t = np.where(swing_tripod, CFG.lift_max_rad, 0.0)
    swing_t = np.where(swing_tripod, CFG.swing_max_rad, -CFG.swing_max_rad)
    robot.command(lift_t, swing_t)
    errors = []
    for _ in range(2):
        for _ in range(CFG.substeps):
            p.stepSimulation(physicsClientId=world.client)
        lift, swing = robot.joint_angles()
        errors.append(
            max(
                np.abs(lift - lift_t)[swing_tripod].max() / CFG.lift_max_rad,
                np.abs(swing - swing_t)[swing_tripod].max() / (2 * CFG.swing_max_rad),
            )
        )
    assert errors[0] < 0.05 and errors[1] < 0.005  # fraction of the full range
