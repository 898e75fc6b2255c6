"""Smoke test of the paper comparison: ``bench compare --preset quick`` then ``bench report``.

Checks that the pipeline runs end to end and writes its files with the right shapes (one row per
evaluation, docs/algorithm.md §6; the accounting of every method, the figures, the summary and the
README), that an interrupted run resumes to the same rows, and the pure table helpers. It does not check
the ratios.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fabloop.bench.compare_analysis import cross_table, first_reaching, run_curves
from fabloop.bench.compare_methods import ROW_FIGURES
from fabloop.bench.compare_presets import BASELINE_METHODS, METHODS, PRESETS
from fabloop.bench.compare_run import read_rows

pytestmark = pytest.mark.slow

ROW_KEYS = {
    "run_id", "seed", "method", "cycle", "morphology_index", "slot", "trial", "experiment_index",
    "theta_c", "theta_m", "reward", "phase", "scored", "dx", "dy", "saturation", "fell_over",
    "wall_s", "ask_s", "config_hash", *ROW_FIGURES,
}  # fmt: skip


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """One seed of every method on the quick preset, then the report (the CLI, as a user runs it)."""
    from fabloop.cli import app

    root = tmp_path_factory.mktemp("compare")
    run_dir, report_dir = root / "run", root / "report"
    runner = CliRunner()
    res = runner.invoke(
        app, ["bench", "compare", "--preset", "quick", "--seeds", "1", "--out", str(run_dir), "--json"]
    )
    assert res.exit_code == 0, res.output
    result = json.loads(res.stdout)
    res = runner.invoke(app, ["bench", "report", "--run", str(run_dir), "--out", str(report_dir), "--json"])
    assert res.exit_code == 0, res.output
    return run_dir, report_dir, result


def test_rows_follow_the_accounting(quick_run: tuple[Path, Path, dict]) -> None:
    run_dir, _, result = quick_run
    p = PRESETS["quick"]
    assert sorted(r["method"] for r in result["runs"]) == sorted(METHODS)
    for method in METHODS:
        rows = read_rows(run_dir / "rows" / f"{method}__seed0.jsonl")
        assert rows and all(set(r) == ROW_KEYS for r in rows)
        assert [r["experiment_index"] for r in rows] == list(range(len(rows)))
        assert all(len(r["theta_c"]) == 8 and len(r["theta_m"]) == 3 for r in rows)
        assert all(math.isfinite(r["reward"]) for r in rows)
        if method in BASELINE_METHODS:
            # one evaluation = one cycle = one morphology = one experiment
            assert len(rows) == p.baseline_evals
            assert [r["cycle"] for r in rows] == list(range(1, p.baseline_evals + 1))
            assert [r["morphology_index"] for r in rows] == list(range(p.baseline_evals))
            continue
        # HPC-BBO: n_wafers wafers of wafer_size robots, n_ctrl_iters scored (GP-UCB) trials per robot
        assert sorted({r["cycle"] for r in rows}) == list(range(1, p.n_wafers + 1))
        robots = {r["morphology_index"] for r in rows}
        assert robots == set(range(p.n_wafers * p.wafer_size))
        for k in robots:
            mine = [r for r in rows if r["morphology_index"] == k]
            assert sum(r["scored"] for r in mine) == p.n_ctrl_iters
            assert len({tuple(r["theta_m"]) for r in mine}) == 1  # a robot's body never changes
            assert all(r["scored"] == (r["phase"] == "bo") for r in mine)
        n_init = sum(r["phase"] == "init" for r in rows)
        if method == "hpc-bbo-contextual":
            assert n_init == p.n_ctrl_init and len(rows) == p.n_experiments(method)
        elif method == "hpc-bbo":
            assert n_init == p.n_ctrl_init * p.n_wafers * p.wafer_size and len(rows) == p.n_experiments(
                method
            )
        else:
            assert p.n_ctrl_init <= n_init <= p.n_ctrl_init * p.wafer_size
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["preset"] == p.to_dict() and manifest["seeds"] == [0]
    assert manifest["sim_config"]["n_control_steps"] == p.n_control_steps


def test_report_files(quick_run: tuple[Path, Path, dict]) -> None:
    from PIL import Image

    _, report_dir, _ = quick_run
    p = PRESETS["quick"]
    for name in ("fig3_learning_curves.png", "fig4_morphology_gp.png"):
        with Image.open(report_dir / name) as im:
            assert im.width > 600 and im.height > 250
    summary = json.loads((report_dir / "summary.json").read_text())
    assert set(summary["methods"]) == set(METHODS)
    for m in METHODS:
        cycles = p.n_wafers if m.startswith("hpc") else p.baseline_evals
        assert len(summary["bands"][m]["cycle"]["median"]) == cycles
        morphs = p.n_wafers * p.wafer_size if m.startswith("hpc") else p.baseline_evals
        assert len(summary["bands"][m]["morphology"]["median"]) == morphs
        assert set(summary["table_cycles"][m]) == {"1", "2", "4", "6"}
    assert set(summary["cycles_to_target"]["methods"]) == set(METHODS)
    assert summary["cycles_to_target"]["target_cycle"] == min(4, p.n_wafers)
    t1 = summary["table1"]
    assert np.shape(t1["rewards"]) == (4, 4) and np.shape(t1["percent"]) == (4, 4)
    assert t1["diagonal_matches_log"]  # the simulator is deterministic
    assert len(summary["fig4"]["slices"]) == 3
    readme = (report_dir / "README.md").read_text()
    for needle in ("fig3_learning_curves.png", "fig4_morphology_gp.png", "fabloop bench compare --preset quick",
                   "fabloop bench report --run", "Table I", "Cycles to target"):  # fmt: skip
        assert needle in readme
    with gzip.open(report_dir / "rows.jsonl.gz", "rt") as fh:
        assert sum(1 for _ in fh) == sum(p.n_experiments(m) for m in BASELINE_METHODS) + sum(
            len(read_rows(quick_run[0] / "rows" / f"{m}__seed0.jsonl"))
            for m in METHODS
            if m.startswith("hpc")
        )


def test_resume_replays_an_interrupted_run(quick_run: tuple[Path, Path, dict], tmp_path: Path) -> None:
    from fabloop.bench.compare_run import run_compare

    run_dir, _, _ = quick_run
    p = PRESETS["quick"]
    method = "hpc-bbo-contextual"
    full = (run_dir / "rows" / f"{method}__seed0.jsonl").read_text().splitlines(keepends=True)
    work = tmp_path / "run"
    (work / "rows").mkdir(parents=True)
    (work / "manifest.json").write_text((run_dir / "manifest.json").read_text())
    # an interrupted run: half its rows, the last one torn mid-write
    (work / "rows" / f"{method}__seed0.jsonl.part").write_text("".join(full[:12]) + full[12][:40])
    with pytest.raises(FileExistsError):
        run_compare(work, p, [method], [0], jobs=1, resume=False, argv=["test"], show_progress=False)
    out = run_compare(work, p, [method], [0], jobs=1, resume=True, argv=["test"], show_progress=False)
    (summary,) = out["runs"]
    assert summary["replayed"] == 12 and summary["simulated"] == len(full) - 12
    strip = lambda r: {k: v for k, v in r.items() if k not in ("wall_s", "ask_s")}  # noqa: E731
    again = read_rows(work / "rows" / f"{method}__seed0.jsonl")
    assert [strip(r) for r in again] == [strip(json.loads(line)) for line in full]
    assert not list((work / "rows").glob("*.part*"))
    # a finished run is skipped
    out = run_compare(work, p, [method], [0], jobs=1, resume=True, argv=["test"], show_progress=False)
    assert out["runs"] == [] and out["skipped"] == 1


@pytest.mark.parametrize("method", ["hpc-bbo-contextual", "hpc-bbo-contextual-parallel"])
def test_resume_from_another_machine_takes_the_logged_points(
    quick_run: tuple[Path, Path, dict], tmp_path: Path, method: str
) -> None:
    """A prefix logged where BLAS rounds differently (points off by 1e-9) is still replayed in full."""
    from fabloop.bench.compare_run import run_compare

    run_dir, _, _ = quick_run
    p = PRESETS["quick"]
    full = read_rows(run_dir / "rows" / f"{method}__seed0.jsonl")
    prefix = full[:14]
    for key in ("theta_c", "theta_m"):
        values = np.array([r[key] for r in full])
        low, high = values.min(axis=0), values.max(axis=0)
        for r in prefix:  # nudge interior coordinates only, so every nudged point stays in the box
            r[key] = [v + 1e-9 if lo < v < hi else v for v, lo, hi in zip(r[key], low, high, strict=True)]
    work = tmp_path / "run"
    (work / "rows").mkdir(parents=True)
    (work / "manifest.json").write_text((run_dir / "manifest.json").read_text())
    (work / "rows" / f"{method}__seed0.jsonl.part").write_text("".join(json.dumps(r) + "\n" for r in prefix))
    (summary,) = run_compare(work, p, [method], [0], jobs=1, resume=True, argv=["test"], show_progress=False)[
        "runs"
    ]
    assert summary["replayed"] == 14 and summary["snapped"] >= 10
    assert summary["simulated"] == len(full) - 14
    again = read_rows(work / "rows" / f"{method}__seed0.jsonl")
    pick = lambda r: (r["theta_c"], r["theta_m"], r["reward"])  # noqa: E731
    assert [pick(r) for r in again[:14]] == [
        pick(r) for r in prefix
    ]  # the logged points, not re-rounded ones


def test_curves_and_tables() -> None:
    base = {"run_id": "x/seed0", "method": "x", "seed": 0, "theta_c": [0.0] * 8, "wall_s": 0.1}
    rows = [
        base | {"experiment_index": 0, "cycle": 1, "morphology_index": 0, "theta_m": [1, 1, 1], "reward": 9.0, "scored": False},
        base | {"experiment_index": 1, "cycle": 1, "morphology_index": 0, "theta_m": [1, 1, 1], "reward": 2.0, "scored": True},
        base | {"experiment_index": 2, "cycle": 1, "morphology_index": 1, "theta_m": [1, 1, 2], "reward": 1.0, "scored": True},
        base | {"experiment_index": 3, "cycle": 2, "morphology_index": 2, "theta_m": [1, 2, 2], "reward": 5.0, "scored": True},
    ]  # fmt: skip
    c = run_curves(rows)
    assert c.by_cycle.tolist() == [2.0, 5.0]  # the random initial controller (9.0) is not R*
    assert c.by_morphology.tolist() == [2.0, 2.0, 5.0]
    assert np.isnan(c.by_experiment[0]) and c.by_experiment[1:].tolist() == [2.0, 2.0, 5.0]
    assert first_reaching(c.by_cycle, 4.0) == 2 and math.isinf(first_reaching(c.by_cycle, 6.0))
    T = cross_table(np.array([[10.0, 5.0], [2.0, 4.0]]))
    assert np.isnan(T[0, 0]) and np.isnan(T[1, 1])
    assert T[0, 1] == pytest.approx(25.0) and T[1, 0] == pytest.approx(-80.0)
