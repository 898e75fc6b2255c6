"""Credibility figures of an episode and the `fabloop sim audit` command."""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sim.audit import Candidate, best_distinct, change_pct, load_robots
from sim.config import SimConfig
from sim.credibility import (
    FIGURE_NAMES,
    flag_reasons,
    noslip_bounds,
    refined_configs,
    roll_pitch_rad,
)
from sim.rollout import RolloutResult, SimEvaluator

NOMINAL = (1.0, 1.0, 1.0)
#: Zero amplitudes: the legs hold their offsets.
STAND = (10.0, 0.0, 0.0, 0.0, 0.05, 0.05, 1.0, 1.0)
#: A smooth tripod gait that walks several metres.
TRIPOD = (30.0, math.pi, 0.05, 0.05, 0.05, 0.05, 1.0, 1.0)


# -- pure parts ---------------------------------------------------------------------------------------------
def test_noslip_bound_by_hand() -> None:
    s = math.sin(0.35)
    reach = [0.3, 0.2]
    # lift such that splay + lift = pi/2: rho = reach exactly
    lift = np.full((4, 2), math.pi / 2 - 0.5)
    swing = np.array(
        [
            [0.35, -0.35],
            [-0.35, 0.35],  # leg 0 strokes back (0.6 s), leg 1 forward (0.4 s)
            [-0.35, -0.35],  # leg 1 strokes back (0.4 s)
            [0.35, 0.35],  # both forward: leg 0 moves further (0.6 s)
        ]
    )
    back, fwd = noslip_bounds(swing, lift, reach_m=reach, splay_rad=0.5)
    assert back == pytest.approx(0.3 * 2 * s + 0.2 * 2 * s)
    assert fwd == pytest.approx(0.2 * 2 * s + 0.3 * 2 * s)
    # the reach shrinks with the lift: rho = reach * sin(splay + lift) at the step's mean lift
    low = np.zeros((2, 1))
    back, _ = noslip_bounds(np.array([[0.35], [-0.35]]), low, reach_m=[0.3], splay_rad=0.5)
    assert back == pytest.approx(0.3 * math.sin(0.5) * 2 * s)
    assert noslip_bounds(np.zeros((1, 6)), np.zeros((1, 6)), reach_m=[0.3] * 6, splay_rad=0.5) == (0.0, 0.0)


def test_roll_and_pitch_of_known_quaternions() -> None:
    a = math.radians(10.0)
    quats = np.array(
        [
            [0.0, 0.0, 0.0, 1.0],
            [0.0, math.sin(a / 2), 0.0, math.cos(a / 2)],  # 10 deg about y
            [math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)],  # 10 deg about x
            [0.0, 0.0, math.sin(1.0), math.cos(1.0)],  # a pure yaw tilts nothing
        ]
    )
    roll, pitch = roll_pitch_rad(quats)
    assert np.degrees(pitch) == pytest.approx([0.0, 10.0, 0.0, 0.0], abs=1e-9)
    assert np.degrees(roll) == pytest.approx([0.0, 0.0, 10.0, 0.0], abs=1e-9)


def test_flag_rules_on_hand_made_numbers() -> None:
    calm = {"airborne_fraction": 0.1, "noslip_ratio": 0.9}
    assert flag_reasons({"default": 10.0, "solver_x2": 7.5, "dt_half": 12.0}, calm) == []  # -25 % exactly
    assert flag_reasons({"default": 10.0, "solver_x2": 7.4, "dt_half": 12.0}, calm) == ["solver_x2 -26 %"]
    assert flag_reasons({"default": 10.0, "solver_x2": 9.0, "dt_half": 5.0}, calm) == ["dt_half -50 %"]
    # a robot that does not walk forward cannot lose a share of its reward
    assert flag_reasons({"default": -1.0, "solver_x2": -5.0, "dt_half": -9.0}, calm) == []
    assert flag_reasons({"default": 0.0, "solver_x2": -5.0, "dt_half": 0.0}, calm) == []
    even = {"default": 10.0, "solver_x2": 10.0, "dt_half": 10.0}
    assert flag_reasons(even, {"airborne_fraction": 0.30, "noslip_ratio": 1.2}) == []
    assert flag_reasons(even, {"airborne_fraction": 0.31, "noslip_ratio": 1.2}) == ["airborne 31 %"]
    assert flag_reasons(even, {"airborne_fraction": 0.1, "noslip_ratio": 1.21}) == ["1.21x no-slip bound"]
    assert (
        len(flag_reasons({"default": 10.0, "dt_half": 1.0}, {"airborne_fraction": 0.9, "noslip_ratio": 3.0}))
        == 3
    )
    assert change_pct({"default": 10.0, "solver_x2": 7.5, "dt_half": 12.0}) == {
        "solver_x2": pytest.approx(-25.0),
        "dt_half": pytest.approx(20.0),
    }
    assert change_pct({"default": 0.0, "dt_half": 1.0}) == {"dt_half": None}


def test_refined_configs_double_the_iterations_and_halve_the_step_with_the_actuator_fixed() -> None:
    base = SimConfig(n_control_steps=50)
    configs = refined_configs(base)
    assert list(configs) == ["default", "solver_x2", "dt_half"]
    assert configs["default"] == base
    assert configs["solver_x2"] == base.replace(solver_iterations=2 * base.solver_iterations)
    half = configs["dt_half"]
    assert half.time_step_s == base.time_step_s / 2 and half.substeps == 2 * base.substeps
    assert half.control_period_s == base.control_period_s and half.n_control_steps == 50
    # PyBullet's position motor asks for the rate position_gain * error / time_step_s: held fixed
    assert half.position_gain / half.time_step_s == pytest.approx(base.position_gain / base.time_step_s)
    for name in ("actuator_time_constant_s", "joint_speed_limit_rad_s", "joint_torque_limit_nm", "settle_s"):
        assert getattr(half, name) == getattr(base, name)
    assert len({c.config_hash() for c in configs.values()}) == 3


def test_row_fields_follow_the_figures() -> None:
    from fabloop.bench.compare_methods import ROW_FIGURES

    assert ROW_FIGURES == FIGURE_NAMES
    fields = {f.name for f in dataclasses.fields(RolloutResult)}
    assert set(FIGURE_NAMES) <= fields


def test_best_distinct_keeps_one_evaluation_per_morphology() -> None:
    m1, m2, m3 = (1.0, 1.0, 1.0), (0.8, 1.2, 1.0), (1.4, 0.7, 0.7)
    c = (10.0, 0.0, 0.1, 0.1, 0.1, 0.1, 1.0, 1.0)
    cands = [
        Candidate(m1, c, 3.0, "a"),
        Candidate(m2, c, 5.0, "b"),
        Candidate(m1, c, 7.0, "c"),  # m1's best
        Candidate(m3, c, None, "d"),  # no reward: after the others
    ]
    assert [x.label for x in best_distinct(cands, 10)] == ["c", "b", "d"]
    assert [x.label for x in best_distinct(cands, 1)] == ["c"]


def test_load_robots_reads_an_export_in_the_campaign_order(tmp_path: Path) -> None:
    from sim.cpg import CONTROLLER_PARAMS
    from sim.morphology import MORPHOLOGY_PARAMS

    c_names = [p.name for p in CONTROLLER_PARAMS][::-1]  # the campaign lists them in another order
    m_names = [p.name for p in MORPHOLOGY_PARAMS][::-1]
    ctrl = list(TRIPOD)
    doc = {
        "format": "fabloop-campaign",
        "version": 1,
        "campaign": {
            "morphology_space": [{"name": n} for n in m_names],
            "controller_space": [{"name": n} for n in c_names],
        },
        "wafers": [
            {
                "index": 0,
                "robots": [
                    {
                        "slot": 2,
                        "morphology": [1.3, 1.0, 0.8],  # rear, mid, front
                        "trials": [
                            {"index": 0, "controller": ctrl[::-1], "reward": 4.0},
                            {"index": 1, "controller": list(STAND)[::-1], "reward": 1.0},
                        ],
                    }
                ],
            }
        ],
    }
    path = tmp_path / "export.json"
    path.write_text(json.dumps(doc))
    kind, cands = load_robots(path)
    assert kind == "export" and len(cands) == 2
    assert cands[0].morphology == (0.8, 1.0, 1.3) and cands[0].controller == TRIPOD
    assert cands[0].label == "wafer 0 slot 2 trial 0" and cands[0].logged_reward == 4.0
    with pytest.raises(ValueError, match="expected a campaign export"):
        bad = tmp_path / "bad.json"
        bad.write_text('{"x": 1}')
        load_robots(bad)


# -- episodes -----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ev():
    with SimEvaluator() as evaluator:
        yield evaluator


@pytest.mark.slow
def test_a_standing_robot_is_grounded_still_and_quiet(ev) -> None:
    r = ev.evaluate(NOMINAL, STAND)
    assert r.airborne_fraction < 0.01
    assert r.stance_slip_m_s < 0.005 and r.body_speed_m_s < 0.005
    assert r.power_peak_w < 1.0 and r.power_mean_w < 0.1
    assert r.noslip_bound_m < 0.01
    assert r.pitch_peak_deg < 1.0 and r.roll_peak_deg < 1.0
    # standing, the ground carries the robot's weight and no more
    assert 0.9 < r.contact_force_peak_bw < 1.2


@pytest.mark.slow
def test_a_walking_gait_has_finite_figures_within_its_kinematics(ev) -> None:
    cfg = ev.config
    r = ev.evaluate(NOMINAL, TRIPOD)
    d = r.to_dict()
    assert all(math.isfinite(d[k]) and d[k] >= 0.0 for k in FIGURE_NAMES)
    assert r.dx > 1.0
    assert 0.0 <= r.airborne_fraction <= 1.0
    assert r.power_peak_w > r.power_mean_w > 0.0
    assert r.stance_slip_m_s > 0.0 and r.body_speed_m_s > 0.0
    assert r.slip_ratio == pytest.approx(r.stance_slip_m_s / r.body_speed_m_s)
    assert r.noslip_bound_m > 0.0
    assert r.noslip_ratio == pytest.approx(abs(r.dx) / r.noslip_bound_m)
    # |d sin(swing)/dt| <= the joint speed, and the reach is at most (L - r) sin(splay + lift_max)
    geo = cfg.geometry
    reach = (geo.leg_length_m - geo.leg_radius_m) * math.sin(geo.leg_splay_rad + cfg.lift_max_rad)
    assert r.noslip_bound_m <= 1.1 * cfg.episode_s * reach * cfg.joint_speed_limit_rad_s
    assert r.contact_force_peak_bw >= 1.0  # walking loads the feet at least with the weight, sometimes


@pytest.mark.slow
def test_figures_do_not_change_the_episode(ev) -> None:
    """Reading the state each step leaves the physics alone: a run without the collector is identical."""
    import sim.rollout as rollout

    with_figures = ev.evaluate(NOMINAL, TRIPOD)

    class Silent:
        @classmethod
        def for_robot(cls, *args, **kwargs):
            return cls()

        def begin(self) -> None:
            pass

        def sample(self) -> None:
            pass

        def figures(self, dx):
            from sim.credibility import CredibilityFigures

            return CredibilityFigures(*([0.0] * 11), 0)

    original = rollout.CredibilityCollector
    rollout.CredibilityCollector = Silent  # type: ignore[misc]
    try:
        without = ev.evaluate(NOMINAL, TRIPOD)
    finally:
        rollout.CredibilityCollector = original  # type: ignore[misc]
    assert (with_figures.reward, with_figures.dx, with_figures.dy, with_figures.final_height_m) == (
        without.reward,
        without.dx,
        without.dy,
        without.final_height_m,
    )


# -- CLI ----------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_evaluate_json_carries_the_figures() -> None:
    from fabloop.cli import app

    res = CliRunner().invoke(
        app, ["sim", "evaluate", "-m", "1,1,1", "-c", ",".join(map(str, TRIPOD)), "--json"]
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert set(FIGURE_NAMES) <= set(out)
    assert all(isinstance(out[k], float) and math.isfinite(out[k]) for k in FIGURE_NAMES)
    res = CliRunner().invoke(app, ["sim", "evaluate", "-m", "1,1,1", "-c", ",".join(map(str, STAND))])
    assert res.exit_code == 0 and "airborne" in res.stdout and "no-slip bound" in res.stdout


def _rows_file(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    rows = [
        {"run_id": "m/seed0", "experiment_index": 0, "theta_m": [1.0, 1.0, 1.0], "theta_c": list(STAND), "reward": 0.5},
        {"run_id": "m/seed0", "experiment_index": 1, "theta_m": [1.0, 1.0, 1.0], "theta_c": list(TRIPOD), "reward": 9.0},
        {"run_id": "m/seed0", "experiment_index": 2, "theta_m": [0.8, 1.2, 1.0], "theta_c": list(TRIPOD), "reward": 3.0},
        {"run_id": "m/seed0", "experiment_index": 3, "theta_m": [1.3, 0.7, 1.1], "theta_c": list(STAND), "reward": 1.0},
    ]  # fmt: skip
    with gzip.open(run / "rows.jsonl.gz", "wt") as fh:
        for row in rows:
            fh.write(json.dumps(row) + "\n")
    return run


@pytest.mark.slow
def test_audit_of_a_small_run_json(tmp_path: Path) -> None:
    from fabloop.cli import app

    run = _rows_file(tmp_path)
    res = CliRunner().invoke(app, ["sim", "audit", str(run), "--top", "2", "--steps", "20", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["kind"] == "rows" and out["n_candidates"] == 4 and out["n_robots"] == 2
    assert set(out["settings"]) == {"default", "solver_x2", "dt_half"}
    assert out["settings"]["default"]["n_control_steps"] == 20
    assert out["settings"]["dt_half"]["time_step_s"] == out["settings"]["default"]["time_step_s"] / 2
    assert out["thresholds"] == {
        "max_refinement_loss_pct": 25.0,
        "max_airborne_fraction": 0.3,
        "max_noslip_ratio": 1.2,
    }
    first, second = out["robots"]
    # one robot per morphology, its best evaluation, ranked by the logged reward
    assert (first["rank"], first["label"], first["logged_reward"]) == (1, "m/seed0#1", 9.0)
    assert (second["rank"], second["label"], second["logged_reward"]) == (2, "m/seed0#2", 3.0)
    for robot in out["robots"]:
        assert set(robot["rewards"]) == {"default", "solver_x2", "dt_half"}
        assert set(robot["change_pct"]) == {"solver_x2", "dt_half"}
        assert set(robot["figures"]) == set(FIGURE_NAMES)
        assert robot["results"]["default"]["n_steps"] == 20
        assert robot["rewards"]["default"] == robot["results"]["default"]["reward"]
        assert robot["flags"] == flag_reasons(robot["rewards"], robot["figures"])
        assert robot["flagged"] == bool(robot["flags"])
    assert out["n_flagged"] == sum(r["flagged"] for r in out["robots"])
    # the audit is deterministic: the default episode equals a plain evaluation of the same robot
    with SimEvaluator(SimConfig(n_control_steps=20)) as evaluator:
        assert (
            evaluator.evaluate(first["morphology"], first["controller"]).reward == first["rewards"]["default"]
        )


@pytest.mark.slow
def test_audit_of_pairs_table_and_fail_on_flag(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.audit
    from fabloop.cli import app

    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps([[list(NOMINAL), list(STAND)], {"morphology": [0.9, 1.1, 1.0], "controller": list(TRIPOD), "label": "mine"}]))  # fmt: skip
    runner = CliRunner()
    res = runner.invoke(app, ["sim", "audit", str(pairs), "--steps", "10"])
    assert res.exit_code == 0, res.output
    assert "leg scales" in res.stdout and "mine" in res.stdout and "robots flagged" in res.stdout
    res = runner.invoke(app, ["sim", "audit", str(pairs), "--top", "1", "--steps", "10", "--json"])
    out = json.loads(res.stdout)
    assert out["kind"] == "pairs" and out["n_robots"] == 1 and out["robots"][0]["label"] == "pair 0"
    # flagged robots: exit 0 with the count, or 1 with --fail-on-flag
    monkeypatch.setattr(sim.audit, "flag_reasons", lambda rewards, figures: ["forced"])
    res = runner.invoke(app, ["sim", "audit", str(pairs), "--steps", "10", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["n_flagged"] == 2
    res = runner.invoke(app, ["sim", "audit", str(pairs), "--steps", "10", "--fail-on-flag"])
    assert res.exit_code == 1 and "2 of 2 robots flagged" in res.stdout


def test_audit_bad_input_exits_2(tmp_path: Path) -> None:
    from fabloop.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["sim", "audit", str(tmp_path / "missing.json")])
    assert res.exit_code == 2 and "does not exist" in res.output
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([[[1.0, 1.0], list(STAND)]]))
    res = runner.invoke(app, ["sim", "audit", str(bad)])
    assert res.exit_code == 2 and "morphology must be 3 finite numbers" in res.output
    res = runner.invoke(app, ["sim", "audit", str(tmp_path)])
    assert res.exit_code == 2 and "rows" in res.output
