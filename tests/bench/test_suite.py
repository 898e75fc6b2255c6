"""``fabloop bench suite``: the quick preset end to end, determinism, accounting and the share metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fabloop.bench.suite_methods import SUITE_METHODS, Campaign
from fabloop.bench.suite_report import bound_flags, duplicate_flags, run_metrics
from fabloop.bench.suite_run import SUITE_PRESETS, run_task

TINY = Campaign(n_wafers=2, wafer_size=2, trials=3, n_init=2)


def test_quick_preset_end_to_end(tmp_path: Path) -> None:
    from fabloop.cli import app

    out = tmp_path / "suite"
    res = CliRunner().invoke(app, ["bench", "suite", "--preset", "quick", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    p = SUITE_PRESETS["quick"]
    c = p.campaign
    assert summary["budgets"] == [w * c.wafer_size * c.trials for w in range(1, c.n_wafers + 1)]
    assert set(summary["definitions"]) >= {"normalised_regret", "bound_share", "duplicate_share"}
    assert list(summary["families"]) == list(p.families)
    for entry in summary["families"].values():
        assert list(entry["methods"]) == ["hpc-bbo-contextual", "hpc-bbo", "random", "tpe-robot", "tpe-joint"]
        for m in entry["methods"].values():
            assert m["n_seeds"] == p.n_seeds
            for key in ("regret_median", "regret_q25", "regret_q75", "bound_share", "duplicate_share"):
                assert len(m[key]) == c.n_wafers and all(np.isfinite(m[key]))
            assert all(r >= 0 for r in m["regret_median"])
            assert all(0 <= s <= 1 for s in m["bound_share"] + m["duplicate_share"])
            assert m["regret_median"] == sorted(m["regret_median"], reverse=True)  # best-so-far never worsens
    assert len(summary["runs"]) == len(p.families) * 5 * p.n_seeds
    assert summary["manifest"]["seeds"] == list(range(p.n_seeds))
    for name in ("manifest.json", "summary.json", "table.md", "regret.png", "shares.png"):
        assert (out / name).stat().st_size > 0
    assert len(list((out / "rows").glob("*.jsonl"))) == len(summary["runs"])
    assert "### smooth" in (out / "table.md").read_text()
    assert set(summary["acceptance"]) == set(p.families)


def test_wafers_option_cuts_the_campaign(tmp_path: Path) -> None:
    from fabloop.cli import app

    args = ["bench", "suite", "--families", "smooth", "--methods", "random", "--seeds", "1", "--json"]
    res = CliRunner().invoke(app, [*args, "--wafers", "1"])
    assert res.exit_code == 0, res.output
    one = json.loads(res.stdout)
    full = json.loads(CliRunner().invoke(app, args).stdout)
    c = SUITE_PRESETS["quick"].campaign
    assert one["budgets"] == [c.wafer_size * c.trials]
    assert "--wafers 1" in one["manifest"]["command"]
    assert one["runs"][0]["regret"] == full["runs"][0]["regret"][:1]  # the same first wafer


@pytest.mark.parametrize("method", SUITE_METHODS)
def test_same_seed_same_rows_and_the_accounting(method: str) -> None:
    rows_a, _ = run_task("noisy", method, 3, TINY)
    rows_b, _ = run_task("noisy", method, 3, TINY)
    assert rows_a == rows_b
    rows_c, _ = run_task("noisy", method, 4, TINY)
    assert rows_c != rows_a
    robots = TINY.n_wafers * TINY.wafer_size
    extra = {"hpc-bbo-contextual": TINY.n_init, "hpc-bbo-contextual-parallel": TINY.wafer_size * TINY.n_init}
    assert len(rows_a) == robots * TINY.trials + extra.get(method, 0)
    assert [r["experiment_index"] for r in rows_a] == list(range(len(rows_a)))
    for r in range(robots):
        own = [row for row in rows_a if row["robot"] == r]
        assert len({tuple(row["u_m"]) for row in own}) == 1  # one morphology per robot
        assert own[0]["wafer"] == r // TINY.wafer_size + 1
    assert all(len(r["u_m"]) == 3 and len(r["u_c"]) == 8 for r in rows_a)
    assert any(r["y"] != r["f"] for r in rows_a)  # the noisy family is observed with noise


def test_bound_flags_on_hand_made_points() -> None:
    U = np.array([[0.0, 0.5, 1.0], [1e-7, 1 - 1e-7, 0.3], [2e-6, 1 - 2e-6, 0.999]])
    flags = bound_flags(U)
    assert flags.tolist() == [[True, False, True], [True, True, False], [False, False, False]]


def test_duplicate_flags_count_only_earlier_proposals_of_the_same_robot() -> None:
    U = np.array(
        [
            [0.50, 0.50],  # robot 0, first
            [0.53, 0.53],  # robot 0, distance 0.042 of row 0 -> duplicate
            [0.50, 0.50],  # robot 1, same point as row 0 but another robot -> not a duplicate
            [0.60, 0.50],  # robot 0, distance 0.076 of row 1, 0.10 of row 0 -> not
            [0.61, 0.51],  # robot 0, distance 0.014 of row 3 -> duplicate
            [0.52, 0.50],  # robot 1, distance 0.02 of row 2 -> duplicate
        ]
    )
    robots = [0, 0, 1, 0, 0, 1]
    assert duplicate_flags(U, robots).tolist() == [False, True, False, False, True, True]


def test_run_metrics_by_hand() -> None:
    rows = [
        {"robot": 0, "u_m": [0.0, 0.5], "u_c": [0.0, 1.0], "f": 0.2},
        {"robot": 0, "u_m": [0.0, 0.5], "u_c": [0.0, 1.0], "f": 0.6},
        {"robot": 1, "u_m": [0.3, 0.5], "u_c": [0.2, 0.4], "f": 0.4},
        {"robot": 1, "u_m": [0.3, 0.5], "u_c": [0.9, 0.4], "f": 0.9},
    ]
    m = run_metrics(rows, f_star=1.0, f_med=0.2, budgets=[2, 4])
    assert m["best_f"] == [0.6, 0.9]
    assert np.allclose(m["regret"], [0.4 / 0.8, 0.1 / 0.8])
    assert m["bound_share"] == [1.0, 0.5]
    assert m["duplicate_share"] == [0.5, 0.25]
    assert m["morph_bound_share"] == [0.5, 0.25]


def test_acceptance_checks_on_a_hand_made_summary() -> None:
    from fabloop.bench.suite_report import acceptance

    def m(regret: list[float], bound: list[float]) -> dict:
        return {"regret_median": regret, "bound_share": bound}

    summary = {
        "families": {
            "inside": {
                "optimum_on_bound": False,
                "methods": {
                    "hpc-bbo-contextual": m([0.5, 0.3, 0.2], [0.05, 0.08, 0.12]),
                    "random": m([0.6, 0.3, 0.25], [0, 0, 0]),
                    "tpe-robot": m([0.4, 0.35, 0.2], [0, 0, 0]),  # ahead at wafer 1 only: allowed
                    "tpe-joint": m([0.6, 0.3, 0.1], [0, 0, 0]),  # ahead at wafer 3: a failure
                },
            },
            "edge": {
                "optimum_on_bound": True,
                "methods": {"hpc-bbo-contextual": m([0.5, 0.1], [0.9, 0.9]), "random": m([0.4, 0.2], [0, 0])},
            },
        }
    }
    assert acceptance(summary) == {
        "inside": {"vs_random": True, "vs_tpe": False, "bound_share": False},
        "edge": {"vs_random": False, "vs_tpe": None, "bound_share": None},
    }


def test_worker_processes_give_the_same_results(tmp_path: Path) -> None:
    from fabloop.bench.suite_run import SuitePreset, run_suite

    preset = SuitePreset(name="tiny", families=("smooth",), n_seeds=2, campaign=TINY)
    kw = {"families": ["smooth"], "methods": ["hpc-bbo", "random"], "seeds": [0, 1]}
    one = run_suite(preset, jobs=1, out_dir=tmp_path / "one", **kw)
    two = run_suite(preset, jobs=2, out_dir=tmp_path / "two", **kw)
    assert one["runs"] == two["runs"]
    for path in sorted((tmp_path / "one" / "rows").glob("*.jsonl")):
        assert path.read_text() == (tmp_path / "two" / "rows" / path.name).read_text()
