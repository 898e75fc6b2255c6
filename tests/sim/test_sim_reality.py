"""The stand-ins for a real robot (sim.reality): perturbed physics and a seeded, additive reward noise."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fabloop.cli import app
from sim.config import SimConfig
from sim.reality import REALITIES, RealityEvaluator, reality
from sim.rollout import SimEvaluator

SHORT = SimConfig(n_control_steps=40)
GAIT = (31.4, 1.59, 0.086, 0.364, 0.0, 0.036, 0.79, 0.78)  # a good gait of the reduced re-run
MORPH = (1.29, 1.4, 1.4)


def test_the_realities_grow_apart_from_the_simulator() -> None:
    assert list(REALITIES) == ["none", "mild", "moderate", "large"]
    frictions = [REALITIES[n].config(SHORT).foot_friction for n in REALITIES]
    torques = [REALITIES[n].config(SHORT).joint_torque_limit_nm for n in REALITIES]
    masses = [REALITIES[n].config(SHORT).geometry.body_mass_kg for n in REALITIES]
    noise = [REALITIES[n].reward_noise_sd_m for n in REALITIES]
    assert frictions == sorted(frictions, reverse=True) and frictions[0] == SHORT.foot_friction
    assert torques == sorted(torques, reverse=True) and masses == sorted(masses) and noise == sorted(noise)
    c = REALITIES["moderate"].config(SHORT)
    assert (c.ground_friction, c.body_friction, c.n_control_steps) == (0.6, 0.6, 40)  # the base's episode
    assert REALITIES["none"].config(SHORT).config_hash() == SHORT.config_hash()
    with pytest.raises(ValueError, match="unknown reality 'real'; one of none, mild, moderate, large"):
        reality("real")


def test_none_is_the_simulator_and_the_noise_is_additive_and_seeded() -> None:
    with SimEvaluator(SHORT) as sim, RealityEvaluator("none", SHORT) as same:
        assert (
            same.evaluate(MORPH, GAIT, rng=np.random.default_rng(0)).reward
            == sim.evaluate(MORPH, GAIT).reward
        )
    with RealityEvaluator("moderate", SHORT) as stand:
        clean = stand.evaluate_noise_free(MORPH, GAIT).reward
        a = stand.evaluate(MORPH, GAIT, rng=np.random.default_rng(5)).reward
        b = stand.evaluate(MORPH, GAIT, rng=np.random.default_rng(5)).reward
        draw = 0.5 * np.random.default_rng(5).standard_normal()
        assert a == b and a == pytest.approx(clean + draw, abs=1e-12) and a != clean
        with SimEvaluator(SHORT) as sim:
            assert clean != sim.evaluate(MORPH, GAIT).reward  # other physics, other walk


def test_sim_evaluate_plays_a_stand_with_reality() -> None:
    runner = CliRunner()
    args = ["sim", "evaluate", "-m", ",".join(map(str, MORPH)), "-c", ",".join(map(str, GAIT)), "--json"]
    plain = json.loads(runner.invoke(app, args).stdout)
    stand = json.loads(runner.invoke(app, [*args, "--reality", "large", "--noise-seed", "3"]).stdout)
    again = json.loads(runner.invoke(app, [*args, "--reality", "large", "--noise-seed", "3"]).stdout)
    assert stand["reality"] == "large" and "reality" not in plain
    assert stand["reward"] == again["reward"] and stand["reward"] != plain["reward"]
    bad = runner.invoke(app, [*args, "--reality", "bogus"])
    assert bad.exit_code == 2 and "--reality must be one of none, mild, moderate, large" in bad.output
