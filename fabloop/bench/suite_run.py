"""Running the benchmark suite: presets, one task per (family, method, seed), rows, manifest.

A task runs one campaign (:func:`fabloop.bench.suite_methods.run_suite_method`) and returns its rows;
with ``jobs > 1`` tasks run in worker processes (BLAS pinned to one thread in each). Every number of a
row depends only on (family, method, seed, preset) and the code, so two runs give the same rows; wall
times go to the summary's ``timing`` section, never into the rows.

With an output directory the layout is::

    manifest.json                                the command, preset, families, methods, seeds, code
    rows/<family>__<method>__seed<k>.jsonl       one row per experiment, in experiment order
    summary.json, README.md, regret.png, shares.png   (fabloop.bench.suite_report)
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from fabloop.bench.suite_functions import FAMILIES
from fabloop.bench.suite_methods import Campaign


@dataclass(frozen=True)
class SuitePreset:
    """A suite budget: which families, how many seeds, and the campaign of every run.

    Attributes:
        name: ``quick`` or ``full``.
        families: Families run by default.
        n_seeds: Default number of seeds (``0..n_seeds-1``).
        campaign: Wafers, robots per wafer, trials per robot, random start-up controllers.
    """

    name: str
    families: tuple[str, ...]
    n_seeds: int
    campaign: Campaign

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "name": self.name,
            "families": list(self.families),
            "n_seeds": self.n_seeds,
            "campaign": asdict(self.campaign),
        }


SUITE_PRESETS: dict[str, SuitePreset] = {
    # CI-sized (make test): two families, two seeds, 2 wafers x 5 robots x 5 trials.
    "quick": SuitePreset(
        name="quick",
        families=("smooth", "moving"),
        n_seeds=2,
        campaign=Campaign(n_wafers=2, wafer_size=5, trials=5, n_init=2),
    ),
    # Issue 16's campaign: 4 wafers x 5 robots x 12 trials (240 experiments), every family, 10 seeds.
    "full": SuitePreset(
        name="full",
        families=tuple(FAMILIES),
        n_seeds=10,
        campaign=Campaign(n_wafers=4, wafer_size=5, trials=12, n_init=5),
    ),
}


def parse_list(text: str | None, known: Sequence[str], default: Sequence[str], what: str) -> list[str]:
    """A comma-separated ``--families``/``--methods`` value (or ``all``) as a list in ``known`` order.

    Raises:
        ValueError: on an unknown name.
    """
    if not text:
        return list(default)
    if text.strip() == "all":
        return list(known)
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown {what} {unknown}; known: {', '.join(known)}")
    return [k for k in known if k in names]


def run_task(family: str, method: str, seed: int, campaign: Campaign) -> tuple[list[dict[str, Any]], float]:
    """Rows of one (family, method, seed) campaign, and its wall time in seconds."""
    from fabloop.bench.suite_functions import make_function
    from fabloop.bench.suite_methods import run_suite_method

    t0 = time.perf_counter()
    rows = run_suite_method(method, make_function(family, seed), seed, campaign)
    return rows, time.perf_counter() - t0


def _init_worker() -> None:
    from fabloop._threads import pin_threads

    pin_threads()


def _code_fingerprint() -> dict[str, str]:
    from fabloop.bench.compare_run import _git_revision, source_fingerprint

    fp = source_fingerprint()
    return {"git_revision": _git_revision() or "", "optimizer_sha256": fp["optimizer"]}


def run_suite(
    preset: SuitePreset,
    *,
    families: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    jobs: int = 1,
    argv: Sequence[str] = (),
    out_dir: Path | None = None,
    log: Any = None,
) -> dict[str, Any]:
    """Run every (family, method, seed) task and return the summary (also written under ``out_dir``).

    Args:
        preset: The budget.
        families: Families to run.
        methods: Methods to run.
        seeds: Seeds (also the function instances).
        jobs: Worker processes (1: in this process).
        argv: The command line, recorded in the manifest.
        out_dir: Output directory (rows, manifest, summary, markdown, figures), or ``None``.
        log: Optional ``callable(str)`` told as each task finishes.

    Returns:
        The summary of :func:`fabloop.bench.suite_report.summarise` with ``manifest`` and ``timing``.
    """
    from fabloop.bench.suite_report import summarise, write_outputs

    if any(m.startswith("tpe") for m in methods):
        from fabloop.bench.suite_tpe import require_optuna

        require_optuna()
    tasks = [(f, m, int(s)) for f in families for s in seeds for m in methods]
    results: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    walls: dict[str, float] = {}
    t0 = time.perf_counter()

    def done(key: tuple[str, str, int], rows: list[dict[str, Any]], wall: float) -> None:
        results[key] = rows
        walls[f"{key[0]}__{key[1]}__seed{key[2]}"] = round(wall, 3)
        if log is not None:
            log(f"[{len(results)}/{len(tasks)}] {key[0]} {key[1]} seed {key[2]}: {wall:.1f} s")

    if jobs <= 1:
        for f, m, s in tasks:
            rows, wall = run_task(f, m, s, preset.campaign)
            done((f, m, s), rows, wall)
    else:
        with ProcessPoolExecutor(max_workers=jobs, initializer=_init_worker) as pool:
            futures = {pool.submit(run_task, f, m, s, preset.campaign): (f, m, s) for f, m, s in tasks}
            for fut, key in futures.items():
                rows, wall = fut.result()
                done(key, rows, wall)
    manifest = {
        "command": " ".join(argv),
        "preset": preset.to_dict(),
        "families": list(families),
        "methods": list(methods),
        "seeds": [int(s) for s in seeds],
        "jobs": int(jobs),
        "optuna_version": _optuna_version(),
        **_code_fingerprint(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    summary = summarise(results, preset.campaign, families=families, methods=methods, seeds=seeds)
    summary["manifest"] = manifest
    summary["timing"] = {"total_wall_s": round(time.perf_counter() - t0, 1), "task_wall_s": walls}
    if out_dir is not None:
        write_outputs(Path(out_dir), summary, results)
    return summary


def _optuna_version() -> str | None:
    try:
        import optuna
    except ImportError:
        return None
    return str(optuna.__version__)


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """One JSON object per line."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
