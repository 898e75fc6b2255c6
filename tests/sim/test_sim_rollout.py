"""Simulated episodes: physics sanity, morphology effects, determinism, quiet stdout, bad input."""

import json
import math
import subprocess
import sys

import pytest

from sim.config import SimConfig
from sim.evaluator import EvaluationResult, Evaluator
from sim.morphology import HexapodGeometry
from sim.rollout import RolloutResult, SimEvaluator, episode_reward, evaluate

pytestmark = pytest.mark.slow

NOMINAL = (1.0, 1.0, 1.0)
#: A smooth tripod gait: the horizontal oscillator in antiphase with the vertical one (≈ 8 m forward).
FAST_TRIPOD = (30.0, math.pi, 0.05, 0.05, 0.05, 0.05, 1.0, 1.0)
#: A bang-bang tripod gait (commands saturate at both stroke ends) whose direction follows the sign of
#: the phase offset: about +2 m with +1.1 rad, -2 m with -1.1 rad.
BANG_TRIPOD = (12.0, 1.1, 0.38, 0.22, 0.0, 0.0, 1.0, 1.0)
STILL = (10.0, 0.0, 0.0, 0.0, 0.05, 0.05, 1.0, 1.0)


def mirrored(ctrl):
    return (ctrl[0], -ctrl[1], *ctrl[2:])


@pytest.fixture(scope="module")
def ev():
    with SimEvaluator() as evaluator:
        yield evaluator


def same(a: RolloutResult, b: RolloutResult) -> bool:
    da, db = a.to_dict(), b.to_dict()
    da.pop("wall_s"), db.pop("wall_s")
    return da == db


def test_result_shape_and_provenance(ev):
    r = ev.evaluate(NOMINAL, FAST_TRIPOD)
    assert isinstance(ev, Evaluator) and isinstance(r, EvaluationResult)
    d = r.to_dict()
    assert {
        "reward",
        "dx",
        "dy",
        "final_height_m",
        "fell_over",
        "saturation_fraction",
        "wall_s",
        "config_hash",
        "n_steps",
    } <= set(d)
    json.dumps(d)
    assert r.provenance == {"kind": "sim", "config_hash": SimConfig().config_hash()}
    assert r.n_steps == 401 and r.wall_s > 0.0
    assert r.reward == pytest.approx(r.dx - 0.1 * abs(r.dy))
    assert 0.0 <= r.saturation_fraction <= 1.0


#: Every corner of the morphology box, and the nominal robot.
CORNERS = [(f, m, r) for f in (0.7, 1.4) for m in (0.7, 1.4) for r in (0.7, 1.4)] + [NOMINAL]
#: Standing commands: zero amplitudes, offsets across the stroke (0 and 0.1 are its ends; above 0.1 the
#: command saturates), any frequency, phase offset and side gains.
STANDING = [
    (10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0),
    (10.0, 0.0, 0.0, 0.0, 0.05, 0.05, 1.0, 1.0),
    (40.0, 2.0, 0.0, 0.0, 0.3, 0.0, 0.5, 1.0),
    (1.0, -1.0, 0.0, 0.0, 0.0, 0.4, 0.7, 0.6),
]


@pytest.mark.parametrize("morph", CORNERS)
def test_a_robot_commanded_to_stand_moves_less_than_a_centimetre(ev, morph):
    for ctrl in STANDING:
        r = ev.evaluate(morph, ctrl)
        assert math.hypot(r.dx, r.dy) < 0.01, (morph, ctrl, r.dx, r.dy)
        assert not r.fell_over


def test_tripod_gait_walks_forward_and_mirrored_offset_walks_backward(ev):
    fwd = ev.evaluate(NOMINAL, BANG_TRIPOD)
    back = ev.evaluate(NOMINAL, mirrored(BANG_TRIPOD))
    assert fwd.dx > 1.0 and back.dx < -1.0
    assert abs(fwd.dy) < 0.3 * fwd.dx and not fwd.fell_over and not back.fell_over
    fast = ev.evaluate(NOMINAL, FAST_TRIPOD)
    assert fast.reward > 4.0 and abs(fast.dy) < 0.5
    # the saturated gait clips almost every command, the smooth one none
    assert fwd.saturation_fraction > 0.8 and fast.saturation_fraction == 0.0


def test_longer_legs_raise_the_body(ev):
    heights = [ev.evaluate((s, s, s), STILL).final_height_m for s in (0.7, 1.0, 1.4)]
    assert heights[0] + 0.05 < heights[1] < heights[2] - 0.05
    # standing height ~ (leg - radius) * cos(splay + lift) + radius; lift is mid-stroke here
    geo = SimConfig().geometry
    expect = (geo.leg_length_m - geo.leg_radius_m) * math.cos(geo.leg_splay_rad + 0.25) + geo.leg_radius_m
    assert heights[1] == pytest.approx(expect, abs=0.01)


def test_each_morphology_parameter_changes_the_result(ev):
    base = ev.evaluate(NOMINAL, FAST_TRIPOD)
    for k in range(3):
        morph = [1.0, 1.0, 1.0]
        morph[k] = 1.2
        r = ev.evaluate(morph, FAST_TRIPOD)
        assert abs(r.dx - base.dx) > 0.05 or abs(r.dy - base.dy) > 0.05, f"parameter {k} had no effect"


def test_repeatable_in_one_process_across_episodes(ev):
    a = ev.evaluate(NOMINAL, FAST_TRIPOD)
    ev.evaluate((1.4, 0.7, 1.1), BANG_TRIPOD)  # something else in between
    b = ev.evaluate(NOMINAL, FAST_TRIPOD)
    assert same(a, b)
    with SimEvaluator() as fresh:
        assert same(a, fresh.evaluate(NOMINAL, FAST_TRIPOD))


def test_identical_across_processes_and_stdout_stays_clean(ev):
    code = (
        "import json, math\n"
        "from sim.rollout import SimEvaluator\n"
        "ev = SimEvaluator()\n"
        f"r = ev.evaluate({list(NOMINAL)!r}, {list(BANG_TRIPOD)!r})\n"
        "ev.close()\n"
        "print(json.dumps(r.to_dict()))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    lines = out.stdout.splitlines()
    assert len(lines) == 1, f"unexpected stdout: {out.stdout!r}"
    assert out.stderr == ""  # the pybullet banner is silenced too
    theirs = json.loads(lines[0])
    mine = ev.evaluate(NOMINAL, BANG_TRIPOD).to_dict()
    theirs.pop("wall_s"), mine.pop("wall_s")
    assert theirs == mine  # bit-identical floats (JSON round-trips them exactly)


def test_config_changes_result_and_hash(ev):
    base = ev.evaluate(NOMINAL, FAST_TRIPOD)
    cfg = SimConfig(time_step_s=1 / 480)
    other = evaluate(NOMINAL, FAST_TRIPOD, cfg)
    assert other.config_hash == cfg.config_hash() != base.config_hash
    assert other.dx != base.dx


def test_paper_code_reward_mode(ev):
    fwd = ev.evaluate(NOMINAL, mirrored(BANG_TRIPOD))
    with SimEvaluator(SimConfig(reward_mode="paper_code")) as paper:
        r = paper.evaluate(NOMINAL, mirrored(BANG_TRIPOD))
    assert r.dx == fwd.dx and r.dx < 0  # same physics
    assert r.reward == pytest.approx(abs(-r.dx + 0.1 * abs(r.dy)))  # backwards walking scores positive
    assert r.reward > 0 > fwd.reward
    assert r.config_hash != fwd.config_hash


def test_episode_reward_formulae():
    assert episode_reward(2.0, -1.0, "forward", 0.1) == pytest.approx(1.9)
    assert episode_reward(-2.0, 1.0, "forward", 0.1) == pytest.approx(-2.1)
    assert episode_reward(-2.0, 1.0, "paper_code", 0.1) == pytest.approx(2.1)
    assert episode_reward(2.0, 1.0, "paper_code", 0.1) == pytest.approx(1.9)
    with pytest.raises(ValueError, match="reward_mode"):
        episode_reward(1.0, 0.0, "sideways", 0.1)


def test_falls_are_detected():
    # A tower on a 10 cm-wide stance: standing level it stays up; with unequal side gains the left legs
    # splay out further than the right ones, the body leans right and topples.
    tower = HexapodGeometry(body_size_m=(0.9, 0.1, 1.2), hip_y_m=0.05, hip_z_m=-0.6, leg_splay_rad=0.0)
    lean = (10.0, 0.0, 0.0, 0.0, 0.1, 0.05, 0.5, 1.0)
    level = (10.0, 0.0, 0.0, 0.0, 0.1, 0.05, 1.0, 1.0)
    with SimEvaluator(SimConfig(geometry=tower, n_control_steps=100)) as sim:
        fallen = sim.evaluate((1.4, 1.4, 1.4), lean)
        standing = sim.evaluate((1.4, 1.4, 1.4), level)
    assert fallen.fell_over and fallen.final_height_m < 0.3
    assert not standing.fell_over and standing.final_height_m > 1.0


def test_walking_robot_stays_upright():
    with SimEvaluator(SimConfig(fall_tilt_rad=0.2)) as strict:  # 11 degrees
        assert not strict.evaluate(NOMINAL, FAST_TRIPOD).fell_over
    with SimEvaluator(SimConfig(fall_tilt_rad=0.001, n_control_steps=40)) as strict:
        assert strict.evaluate(NOMINAL, BANG_TRIPOD).fell_over  # the tilt is tracked at every step


@pytest.mark.parametrize(
    ("morph", "ctrl", "match"),
    [
        (
            (1.0, 1.0, 1.5),
            FAST_TRIPOD,
            r"leg_scale_rear=1.5 is out of bounds \(leg_scale_rear in \[0.7, 1.4\]",
        ),
        ((1.0, 1.0), FAST_TRIPOD, "morphology needs 3 values"),
        (NOMINAL, FAST_TRIPOD[:7], "controller needs 8 values"),
        (NOMINAL, (30.0, math.nan, 0.05, 0.05, 0.05, 0.05, 1.0, 1.0), "phase_offset must be finite"),
        (NOMINAL, (30.0, 0.0, 0.05, 0.05, 0.05, 0.05, 1.0, 1.2), r"gain_right=1.2 is out of bounds"),
    ],
)
def test_bad_input_raises_value_error(ev, morph, ctrl, match):
    with pytest.raises(ValueError, match=match):
        ev.evaluate(morph, ctrl)


def test_closed_evaluator_refuses():
    e = SimEvaluator()
    e.close()
    e.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        e.evaluate(NOMINAL, FAST_TRIPOD)
