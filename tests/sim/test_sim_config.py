"""SimConfig (hash, validation, derived timing) and Morphology (bounds, leg layout)."""

import dataclasses
import math

import pytest

from sim.config import SimConfig
from sim.morphology import MORPHOLOGY_PARAMS, HexapodGeometry, Morphology, leg_layout


def test_defaults_follow_the_spec():
    cfg = SimConfig()
    assert cfg.time_step_s == 1 / 240 and cfg.control_period_s == 0.05
    assert cfg.substeps == 12 and cfg.n_control_steps == 401
    assert cfg.episode_s == pytest.approx(20.05)
    assert cfg.settle_steps == 360
    assert cfg.reward_mode == "forward"
    # a servo-class actuator: 6 rad/s, the static tripod torque M g L0 / 3 of the nominal robot, 30 ms
    geo = cfg.geometry
    assert cfg.joint_speed_limit_rad_s == 6.0 and cfg.actuator_time_constant_s == 0.03
    assert cfg.joint_torque_limit_nm == pytest.approx(geo.nominal_mass_kg() * 9.81 * 0.37 / 3, rel=0.02)
    assert cfg.position_gain == pytest.approx(cfg.time_step_s / 0.03)
    assert cfg.foot_friction_anchor is True
    assert geo.body_mass_kg / geo.nominal_mass_kg() == pytest.approx(0.885, abs=0.02)  # ~90 % body


def test_hash_is_stable_short_hex_and_sensitive_to_every_field():
    base = SimConfig()
    h = base.config_hash()
    assert h == SimConfig().config_hash() and len(h) == 12 and int(h, 16) >= 0
    changed = {
        "time_step_s": 1 / 480,
        "control_period_s": 0.1,
        "n_control_steps": 400,
        "settle_s": 0.4,
        "reward_mode": "paper_code",
        "lateral_penalty": 0.2,
        "gravity_m_s2": 9.8,
        "ground_friction": 0.7,
        "foot_friction": 0.7,
        "body_friction": 0.7,
        "stroke_m": 0.12,
        "stroke_polarity": "literal",
        "lift_max_rad": 0.6,
        "swing_max_rad": 0.3,
        "joint_speed_limit_rad_s": 8.0,
        "joint_torque_limit_nm": 2.0,
        "actuator_time_constant_s": 0.05,
        "foot_friction_anchor": False,
        "solver_iterations": 21,
        "deterministic_overlapping_pairs": False,
        "fall_tilt_rad": 0.9,
        "geometry": HexapodGeometry(leg_length_m=0.36),
    }
    assert set(changed) == {f.name for f in dataclasses.fields(SimConfig)}, "a new field needs a case here"
    hashes = {base.replace(**{k: v}).config_hash() for k, v in changed.items()}
    assert h not in hashes and len(hashes) == len(changed)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"time_step_s": 0.0}, "time_step_s must be > 0"),
        ({"time_step_s": 1 / 250}, "whole number"),
        ({"n_control_steps": 0}, "n_control_steps"),
        ({"reward_mode": "backward"}, "reward_mode must be one of"),
        ({"stroke_polarity": "inverted"}, "stroke_polarity must be one of"),
        ({"foot_friction": -0.1}, "foot_friction must be >= 0"),
        ({"gravity_m_s2": math.nan}, "gravity_m_s2 must be finite"),
        ({"solver_iterations": 0}, "solver_iterations"),
        ({"joint_speed_limit_rad_s": 0.0}, "joint_speed_limit_rad_s must be > 0"),
        ({"joint_torque_limit_nm": -1.0}, "joint_torque_limit_nm must be > 0"),
        ({"actuator_time_constant_s": 0.001}, "at least one time_step_s"),
    ],
)
def test_bad_config_raises(changes, match):
    with pytest.raises(ValueError, match=match):
        SimConfig(**changes)


def test_morphology_params_and_validation():
    assert [(p.name, p.low, p.high, p.unit) for p in MORPHOLOGY_PARAMS] == [
        ("leg_scale_front", 0.7, 1.4, "ratio"),
        ("leg_scale_mid", 0.7, 1.4, "ratio"),
        ("leg_scale_rear", 0.7, 1.4, "ratio"),
    ]
    m = Morphology.from_sequence([0.7, 1.0, 1.4])
    assert m.as_tuple() == (0.7, 1.0, 1.4)
    assert m.leg_scales() == (0.7, 1.0, 1.4, 1.4, 1.0, 0.7)  # FL ML RL RR MR FR
    with pytest.raises(
        ValueError, match=r"leg_scale_mid=1.5 is out of bounds \(leg_scale_mid in \[0.7, 1.4\] ratio\)"
    ):
        Morphology.from_sequence([1.0, 1.5, 1.0])
    with pytest.raises(ValueError, match="morphology needs 3 values"):
        Morphology.from_sequence([1.0, 1.0])
    with pytest.raises(ValueError, match="leg_scale_front must be finite"):
        Morphology.from_sequence([math.nan, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"leg_scale_rear=0\.69"):
        Morphology(1.0, 1.0, 0.69)


def test_leg_layout_scales_pairs_and_mirrors_sides():
    geo = HexapodGeometry()
    legs = leg_layout(Morphology(1.2, 0.8, 1.4), geo)
    assert [leg.name for leg in legs] == [
        "front_left",
        "mid_left",
        "rear_left",
        "rear_right",
        "mid_right",
        "front_right",
    ]
    assert [leg.side for leg in legs] == [1, 1, 1, -1, -1, -1]
    lengths = [round(leg.length_m / geo.leg_length_m, 9) for leg in legs]
    assert lengths == [1.2, 0.8, 1.4, 1.4, 0.8, 1.2]
    assert [leg.hip_xyz_m[0] for leg in legs] == [0.44, 0.0, -0.40, -0.40, 0.0, 0.44]
    assert all(leg.hip_xyz_m[1] == leg.side * 0.45 for leg in legs)
    assert legs[0].mass_kg == pytest.approx(1.2 * geo.leg_mass_kg)  # uniform rod: mass scales with length


def test_bad_geometry_raises():
    with pytest.raises(ValueError, match="leg_length_m must be > 0"):
        HexapodGeometry(leg_length_m=0.0)
    with pytest.raises(ValueError, match="leg_splay_rad"):
        HexapodGeometry(leg_splay_rad=1.5)
