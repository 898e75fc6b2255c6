"""Running the comparison: one process per (method, seed), one JSONL row per evaluation, resumable.

Layout of a run directory ``runs/<name>/``::

    manifest.json                    preset, methods, seeds, SimConfig (+ hash), the command, git revision
    rows/<method>__seed<k>.jsonl     a finished run: one row per evaluation, in experiment order,
                                     with the episode's credibility figures (``ROW_FIGURES``)
    rows/<method>__seed<k>.jsonl.part  a run in progress (or interrupted)

Resume (``--resume``): finished runs are skipped. An interrupted run is re-executed from its seed, and
the logged evaluations of its ``.part`` file are replayed instead of re-simulated for as long as the
optimiser asks for the logged points (the optimiser and the simulator are both deterministic, so this
normally covers the whole prefix); from the first difference on, the episodes are simulated again. On
the same machine the finished file is identical to an uninterrupted run, up to wall times. On another
machine the last bits of a proposal can differ (another BLAS build or CPU); an HPC-BBO proposal within
:data:`SNAP_ATOL` of the logged point (per parameter, in its own units) is taken as that point, so the
optimiser goes on from the logged data exactly (``compare_methods.Snap``).
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fabloop.bench.compare_methods import ROW_FIGURES
from fabloop.bench.compare_presets import BASELINE_METHODS, METHODS, Preset

MANIFEST = "manifest.json"
ROWS_DIR = "rows"
#: Largest difference, per parameter and in its own units (rad/s, rad, leg-length scale), between a
#: resumed HPC-BBO proposal and its logged point for the logged one to be taken. Far below anything a
#: controller or a fabricated leg can resolve; far above the rounding seen across machines (1e-8).
SNAP_ATOL = 1e-6
#: Manifest fields that must match for ``--resume`` (methods and seeds may grow).
_FIXED_KEYS = ("preset", "sim_config_hash")


@dataclass(frozen=True)
class TaskSpec:
    """One (method, seed) run.

    Attributes:
        method: Method name.
        seed: Seed.
        preset: The budgets (a dict of :class:`Preset` fields, picklable).
        out_dir: Run directory.
    """

    method: str
    seed: int
    preset: dict[str, Any]
    out_dir: str

    @property
    def stem(self) -> str:
        """File stem of the run's rows, ``<method>__seed<k>``."""
        return f"{self.method}__seed{self.seed}"

    @property
    def final_path(self) -> Path:
        """The finished rows file."""
        return Path(self.out_dir) / ROWS_DIR / f"{self.stem}.jsonl"

    @property
    def part_path(self) -> Path:
        """The in-progress rows file."""
        return Path(self.out_dir) / ROWS_DIR / f"{self.stem}.jsonl.part"


def sim_config_for(preset: Preset) -> Any:
    """The :class:`sim.config.SimConfig` of a preset (defaults except the episode length)."""
    from sim.config import SimConfig

    return SimConfig(n_control_steps=preset.n_control_steps)


def _git_revision() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def source_fingerprint() -> dict[str, str]:
    """sha256 (12 hex) of the sources a run's numbers depend on: ``optimizer/``, ``sim/`` and the bench.

    Recorded in the manifest, so a run made from an uncommitted tree can still be matched to its code.
    """
    import hashlib

    root = Path(__file__).resolve().parents[2]
    out = {}
    for pkg, pattern in (
        ("optimizer", "optimizer/*.py"),
        ("sim", "sim/*.py"),
        ("bench", "fabloop/bench/compare*.py"),
    ):
        h = hashlib.sha256()
        for f in sorted(root.glob(pattern)):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        out[pkg] = h.hexdigest()[:12]
    return out


def prepare_run_dir(
    out_dir: Path,
    preset: Preset,
    methods: Sequence[str],
    seeds: Sequence[int],
    *,
    resume: bool,
    argv: Sequence[str],
) -> dict[str, Any]:
    """Create (or, resuming, check and extend) the run directory and its manifest.

    Args:
        out_dir: Run directory.
        preset: The budgets.
        methods: Methods of this invocation.
        seeds: Seeds of this invocation.
        resume: Continue an existing run directory.
        argv: The command line, recorded in the manifest.

    Returns:
        The manifest written.

    Raises:
        FileExistsError: the directory holds a run and ``resume`` is False.
        ValueError: resuming with a different preset or simulator configuration.
    """
    cfg = sim_config_for(preset)
    manifest = {
        "preset": preset.to_dict(),
        "methods": list(methods),
        "seeds": [int(s) for s in seeds],
        "sim_config": cfg.to_dict(),
        "sim_config_hash": cfg.config_hash(),
        "command": " ".join(argv),
        "git_revision": _git_revision(),
        "source_sha256": source_fingerprint(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    path = out_dir / MANIFEST
    if path.exists():
        if not resume:
            raise FileExistsError(
                f"{out_dir} already holds a run; pass --resume to continue it, or pick another --out"
            )
        old = json.loads(path.read_text())
        for key in _FIXED_KEYS:
            if old.get(key) != manifest[key]:
                raise ValueError(
                    f"cannot resume {out_dir}: its {key} differs from this invocation's "
                    f"({old.get(key)!r} vs {manifest[key]!r})"
                )
        manifest["methods"] = [m for m in METHODS if m in set(old["methods"]) | set(methods)]
        manifest["seeds"] = sorted(set(old["seeds"]) | set(manifest["seeds"]))
        manifest["created_utc"] = old.get("created_utc", manifest["created_utc"])
        manifest["source_sha256_history"] = [
            *old.get("source_sha256_history", [old.get("source_sha256")]),
            manifest["source_sha256"],
        ]
        commands = old.get("commands", [old.get("command")])
        manifest["commands"] = [*commands, manifest["command"]]
        manifest["command"] = commands[0]
    else:
        manifest["commands"] = [manifest["command"]]
    (out_dir / ROWS_DIR).mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, path)
    return manifest


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a JSONL file; a torn last line (a crash mid-write) is dropped."""
    rows = []
    with path.open() as fh:
        for line in fh:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return rows


# -- inside a worker process ---------------------------------------------------------------------------------
_EVALUATORS: dict[str, Any] = {}
_PROGRESS: Any = None


def _init_worker(progress_queue: Any) -> None:
    """Pool initializer: pin BLAS to one thread and keep the progress queue."""
    from fabloop._threads import pin_threads

    pin_threads()
    global _PROGRESS
    _PROGRESS = progress_queue


def _evaluator(preset: Preset) -> Any:
    """One :class:`sim.rollout.SimEvaluator` per process and configuration (the physics client is reused)."""
    from sim.rollout import SimEvaluator

    cfg = sim_config_for(preset)
    key = cfg.config_hash()
    if key not in _EVALUATORS:
        _EVALUATORS[key] = SimEvaluator(cfg)
    return _EVALUATORS[key]


class ReplayingEvaluator:
    """Simulates episodes, except that the logged prefix of an interrupted run is replayed.

    Args:
        simulate: ``(theta_m, theta_c) -> result`` of the real simulator.
        logged: Rows of the interrupted run, in experiment order.
    """

    def __init__(self, simulate: Callable[[Any, Any], dict[str, Any]], logged: list[dict[str, Any]]) -> None:
        self._simulate = simulate
        self._logged = logged
        self._i = 0
        self.replayed = 0
        self.simulated = 0
        self.snapped = 0  # proposals replaced by a logged point that differed from them

    def wafer(self, cycle: int, wafer: Any) -> Any:
        """The wafer with each morphology replaced by its slot's logged one when within :data:`SNAP_ATOL`."""
        import numpy as np

        out = np.array(wafer, dtype=float, copy=True)
        for row in self._logged[self._i :]:
            if row.get("cycle") == cycle and 0 <= row.get("slot", -1) < len(out):
                logged = np.asarray(row["theta_m"], dtype=float)
                slot = int(row["slot"])
                if logged.shape == out[slot].shape and np.allclose(logged, out[slot], rtol=0, atol=SNAP_ATOL):
                    self.snapped += int(not np.array_equal(logged, out[slot]))
                    out[slot] = logged
        return out

    def controller(self, theta_m: Any, theta_c: Any) -> Any:
        """The proposal, or the next logged controller when both points are within :data:`SNAP_ATOL`."""
        import numpy as np

        if self._i >= len(self._logged):
            return theta_c
        row = self._logged[self._i]
        logged_c = np.asarray(row["theta_c"], dtype=float)
        close = np.allclose(row["theta_m"], theta_m, rtol=0, atol=SNAP_ATOL) and np.allclose(
            logged_c, theta_c, rtol=0, atol=SNAP_ATOL
        )
        if not close:
            return theta_c
        self.snapped += int(not np.array_equal(logged_c, theta_c))
        return logged_c

    def __call__(self, theta_m: Any, theta_c: Any) -> dict[str, Any]:
        """Result of one episode (replayed when the point matches the next logged one)."""
        import numpy as np

        if self._i < len(self._logged):
            row = self._logged[self._i]
            if np.allclose(row["theta_m"], theta_m, rtol=0, atol=1e-12) and np.allclose(
                row["theta_c"], theta_c, rtol=0, atol=1e-12
            ):
                self._i += 1
                self.replayed += 1
                return {
                    "reward": row["reward"],
                    "dx": row["dx"],
                    "dy": row["dy"],
                    "saturation_fraction": row["saturation"],
                    "fell_over": row["fell_over"],
                    "wall_s": row["wall_s"],
                    **{k: row[k] for k in ROW_FIGURES if k in row},
                }
            self._logged = []  # diverged: everything from here on is simulated
        self.simulated += 1
        return self._simulate(theta_m, theta_c)


def run_task(spec: TaskSpec) -> dict[str, Any]:
    """Run (or finish) one (method, seed) and write its rows file.

    Rows go to a fresh file as they are made. While the logged prefix of an interrupted run is being
    replayed, that fresh file is a side file and the old ``.part`` stays untouched (a second crash loses
    nothing); at the first simulated episode the side file is renamed over ``.part`` (the open handle
    keeps writing to it), and at the end ``.part`` is renamed to the finished ``.jsonl``.

    Args:
        spec: The task.

    Returns:
        ``{"method", "seed", "n_rows", "replayed", "snapped", "simulated", "wall_s", "best"}``.
    """
    from fabloop.bench.compare_methods import run_method

    start = time.perf_counter()
    preset = Preset.from_dict(spec.preset)
    logged = read_rows(spec.part_path) if spec.part_path.exists() else []
    sim = _evaluator(preset)

    def simulate(theta_m: Any, theta_c: Any) -> dict[str, Any]:
        res = sim.evaluate(theta_m, theta_c)
        return {
            "reward": res.reward,
            "dx": res.dx,
            "dy": res.dy,
            "saturation_fraction": res.saturation_fraction,
            "fell_over": res.fell_over,
            "wall_s": res.wall_s,
            **{k: getattr(res, k) for k in ROW_FIGURES},
        }

    replay = ReplayingEvaluator(simulate, logged)
    _report(("start", spec.stem, preset.n_experiments(spec.method), len(logged)))
    side = spec.part_path.with_name(spec.part_path.name + ".new")
    current = side if logged else spec.part_path
    best = -float("inf")
    n_rows = 0
    with current.open("w") as fh:

        def evaluate(theta_m: Any, theta_c: Any) -> dict[str, Any]:
            nonlocal current
            before = replay.simulated
            result = replay(theta_m, theta_c)
            if current == side and replay.simulated > before:
                fh.flush()
                os.replace(side, spec.part_path)  # the open handle now writes to .part
                current = spec.part_path
            return result

        def record(row: dict[str, Any]) -> None:
            nonlocal best, n_rows
            row["config_hash"] = sim.config_hash
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            n_rows += 1
            if row["scored"]:
                best = max(best, row["reward"])
            _report(("advance", spec.stem, 1))

        run_method(spec.method, spec.seed, preset, evaluate, record, snap=replay)
    os.replace(current, spec.final_path)
    for leftover in (spec.part_path, side):
        if leftover.exists():
            leftover.unlink()
    _report(("done", spec.stem))
    return {
        "method": spec.method,
        "seed": spec.seed,
        "n_rows": n_rows,
        "replayed": replay.replayed,
        "snapped": replay.snapped,
        "simulated": replay.simulated,
        "wall_s": time.perf_counter() - start,
        "best": best,
    }


def _report(event: tuple[Any, ...]) -> None:
    if _PROGRESS is not None:
        _PROGRESS.put(event)


# -- the parent process --------------------------------------------------------------------------------------
#: The workers' parallel schedule is an addition to the paper's five methods; in the task order it trails
#: the other HPC-BBO runs by this many seeds.
PARALLEL_SEED_LAG = 2
#: The joint-space baselines cost one episode per cycle; their seeds run this many seeds ahead of HPC-BBO.
BASELINE_SEED_LEAD = 1


def plan_tasks(out_dir: Path, preset: Preset, methods: Sequence[str], seeds: Sequence[int]) -> list[TaskSpec]:
    """All unfinished (method, seed) tasks, in the order that keeps a run cut short most useful.

    Tasks go in groups ``g = 0, 1, ...``: the HPC-BBO runs of seed ``g`` (contextual, non-contextual),
    the parallel contextual run of seed ``g - PARALLEL_SEED_LAG``, then the baselines of seed
    ``g + BASELINE_SEED_LEAD`` (group 0 also holds the baselines of the seeds below that). So a run
    stopped early has whole seeds of every method, with more of the cheap baselines.
    """
    tasks = []
    for seed in seeds:
        for method in METHODS:
            if method in methods:
                spec = TaskSpec(method=method, seed=int(seed), preset=preset.to_dict(), out_dir=str(out_dir))
                if not spec.final_path.exists():
                    tasks.append(spec)

    def priority(t: TaskSpec) -> tuple[int, int, int, int, int]:
        parallel = t.method == "hpc-bbo-contextual-parallel"
        if t.method in BASELINE_METHODS:
            return (max(0, t.seed - BASELINE_SEED_LEAD), 1, 0, t.seed, METHODS.index(t.method))
        group = t.seed + (PARALLEL_SEED_LAG if parallel else 0)
        return (group, 0, int(parallel), t.seed, METHODS.index(t.method))

    return sorted(tasks, key=priority)


def run_compare(
    out_dir: Path,
    preset: Preset,
    methods: Sequence[str],
    seeds: Sequence[int],
    *,
    jobs: int,
    resume: bool,
    argv: Sequence[str],
    show_progress: bool = True,
) -> dict[str, Any]:
    """Run every missing (method, seed) of a comparison, ``jobs`` processes at a time.

    Args:
        out_dir: Run directory (created).
        preset: The budgets.
        methods: Methods to run.
        seeds: Seeds to run.
        jobs: Worker processes (1: in this process).
        resume: Continue an existing run directory.
        argv: The command line, for the manifest.
        show_progress: Draw a rich progress bar on stderr.

    Returns:
        ``{"out", "manifest", "skipped", "runs": [run_task summaries]}``.
    """
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = prepare_run_dir(out_dir, preset, methods, seeds, resume=resume, argv=argv)
    tasks = plan_tasks(out_dir, preset, methods, seeds)
    n_all = len([m for m in methods]) * len(seeds)
    console = Console(stderr=True)
    progress = Progress(
        TextColumn("{task.description:<38}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=not show_progress,
        transient=False,
    )
    total = sum(preset.n_experiments(t.method) for t in tasks)
    bars: dict[str, Any] = {}
    results: list[dict[str, Any]] = []

    def handle(event: tuple[Any, ...]) -> None:
        kind, stem = event[0], event[1]
        if kind == "start":
            bars[stem] = progress.add_task(stem, total=event[2])
        elif kind == "advance":
            progress.advance(bars[stem], event[2])
            progress.advance(overall, event[2])
        elif kind == "done":
            progress.update(bars[stem], visible=False)

    with progress:
        overall = progress.add_task(f"all runs ({len(tasks)} to do)", total=total)
        if jobs <= 1 or len(tasks) <= 1:
            global _PROGRESS
            _PROGRESS = _Inline(handle)
            try:
                for spec in tasks:
                    results.append(run_task(spec))
            finally:
                _PROGRESS = None
        else:
            results.extend(_run_pool(tasks, jobs, handle))
    return {
        "out": str(out_dir),
        "manifest": manifest,
        "skipped": n_all - len(tasks),
        "runs": sorted(results, key=lambda r: (r["seed"], METHODS.index(r["method"]))),
    }


class _Inline:
    """A queue stand-in that handles events at once (``jobs=1``)."""

    def __init__(self, handle: Callable[[tuple[Any, ...]], None]) -> None:
        self._handle = handle

    def put(self, event: tuple[Any, ...]) -> None:
        self._handle(event)


def _run_pool(
    tasks: list[TaskSpec], jobs: int, handle: Callable[[tuple[Any, ...]], None]
) -> list[dict[str, Any]]:
    """Run tasks in ``jobs`` spawned processes, draining their progress events meanwhile."""
    import multiprocessing as mp
    import queue as queue_mod

    from fabloop._threads import pin_threads

    pin_threads()  # children inherit the environment: one BLAS thread each
    ctx = mp.get_context("spawn")
    results = []
    with ctx.Manager() as manager:
        q = manager.Queue()
        with ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(q,)
        ) as pool:
            pending: set[Future[dict[str, Any]]] = {pool.submit(run_task, t) for t in tasks}
            try:
                while pending:
                    _drain(q, handle, queue_mod)
                    done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                    for fut in done:
                        results.append(fut.result())
                _drain(q, handle, queue_mod)
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    return results


def _drain(q: Any, handle: Callable[[tuple[Any, ...]], None], queue_mod: Any) -> None:
    while True:
        try:
            event = q.get_nowait()
        except queue_mod.Empty:
            return
        handle(event)


def parse_methods(text: str | None) -> list[str]:
    """``--methods`` (comma-separated, or ``all``) as a list in report order.

    Raises:
        ValueError: on an unknown method name.
    """
    if not text or text.strip() == "all":
        return list(METHODS)
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    return [m for m in METHODS if m in names]
