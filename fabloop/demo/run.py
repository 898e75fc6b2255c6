"""``fabloop demo``: one command that runs a whole HPC-BBO campaign through the real service.

The steps are the ones a lab follows (docs/runbook.md), in child processes on this machine: migrate a
fresh SQLite database, create tokens, start ``fabloop serve``, create an auto-fabricated contextual
campaign through the API, start simulation workers, watch the wafers complete, write the results
(export, CSV, plots) and stop everything.
"""

from __future__ import annotations

import json
import platform
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx

from fabloop.demo.procs import Interrupted, interrupts_raise
from fabloop.demo.stack import LocalStack


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs.

    Attributes:
        wafers: Wafer budget (fabrication cycles), the random first wafer included.
        robots: Robots per wafer (K).
        trials: Controller trials per robot.
        n_init: Random initial controllers (contextual: for the campaign's first robots only).
        sim_steps: Control steps per episode (401 = the paper's 20 s; fewer is faster).
        workers: Simulation worker processes.
        seed: Campaign seed.
        lease_s: Lease L of a claim, s.
        run_dir: Where the database, logs and results go (default ``runs/demo/<UTC time>``).
        keep_serving: After the campaign, leave the server (and dashboard) up until Ctrl-C.
        timeout_s: Give up (and stop everything) after this long.
        name: Campaign name.
        strategy: ``hpc-bbo-contextual`` (default), ``hpc-bbo`` or ``random``.
        live: Rich live display (default: when stdout is a terminal).
        report_dir: Also write a Markdown report and the plot here (the paper-scale run).
    """

    wafers: int = 3
    robots: int = 5
    trials: int = 8
    n_init: int = 3
    sim_steps: int = 200
    workers: int = 2
    seed: int = 1
    lease_s: float = 30.0
    run_dir: Path | None = None
    keep_serving: bool = False
    timeout_s: float = 1800.0
    name: str = "demo"
    strategy: str = "hpc-bbo-contextual"
    live: bool | None = None
    report_dir: Path | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)


#: Named settings: ``demo`` (a few minutes on 2 cores) and ``paper`` (docs/algorithm.md §3: 21 × 5 × 50, 401 steps).
PRESETS: dict[str, dict[str, Any]] = {
    "demo": {},
    "paper": {
        "wafers": 21,
        "robots": 5,
        "trials": 50,
        "n_init": 5,
        "sim_steps": 401,
        "workers": 2,
        "lease_s": 60.0,
        "timeout_s": 6 * 3600.0,
        "name": "paper-scale",
    },
}


def _log(message: str) -> None:
    sys.stdout.write(f"[demo {datetime.now(UTC):%H:%M:%S}] {message}\n")
    sys.stdout.flush()


class Progress:
    """Shows the campaign's progress: a rich live table on a terminal, else a line per change."""

    def __init__(self, config: DemoConfig, *, live: bool) -> None:
        self.config = config
        self.live_enabled = live
        self._live: Any = None
        self._last_line = ""
        self._last_print = 0.0
        self.started = time.monotonic()

    def __enter__(self) -> Progress:
        if self.live_enabled:
            from rich.live import Live

            self._live = Live(self._render(None, []), refresh_per_second=4, transient=False)
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.__exit__(None, None, None)

    def update(self, campaign: dict[str, Any], wafers: list[dict[str, Any]]) -> None:
        """Show the latest snapshot."""
        if self._live is not None:
            self._live.update(self._render(campaign, wafers))
            return
        line = self._line(campaign, wafers)
        now = time.monotonic()
        if line != self._last_line and (now - self._last_print >= 5.0 or campaign["status"] != "active"):
            _log(line)
            self._last_line, self._last_print = line, now

    def _line(self, c: dict[str, Any], wafers: list[dict[str, Any]]) -> str:
        counts = c["counts"]
        done = sum(w["status"] == "complete" for w in wafers)
        best = c.get("best") or {}
        total = c["wafer_budget"] * c["wafer_capacity"] * c["trials_per_robot"]
        return (
            f"wafers {done}/{c['wafer_budget']}  robots tuned {counts['robots_done']}/"
            f"{c['wafer_budget'] * c['wafer_capacity']}  trials {counts['trials']}/~{total}  "
            f"best reward {best.get('reward', float('nan')):.3f}  ({time.monotonic() - self.started:.0f} s)"
        )

    def _render(self, c: dict[str, Any] | None, wafers: list[dict[str, Any]]) -> Any:
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        if c is None:
            return Text("starting the campaign…")
        table = Table(title=f"campaign {c['id']} · {c['name']} · {c['strategy']}", expand=False)
        for col in ("wafer", "status", "robots tuned", "trials", "best robot"):
            table.add_column(col, justify="right" if col != "status" else "left")
        for w in wafers:
            robots = w["robots"]
            rewards = [r["best_reward"] for r in robots if r.get("best_reward") is not None]
            running = [r["best_reward_any"] for r in robots if r.get("best_reward_any") is not None]
            shown = max(rewards) if rewards else (max(running) if running else None)
            table.add_row(
                str(w["index"] + 1),
                w["status"],
                f"{sum(r['status'] == 'done' for r in robots)}/{len(robots)}",
                str(sum(r["n_trials"] for r in robots)),
                "–" if shown is None else f"{shown:.3f}",
            )
        return Group(table, Text(self._line(c, wafers)))


def _episode_mean_s(log_dir: Path) -> float | None:
    """Mean episode wall time over the workers' ``trial_posted`` log lines in ``log_dir``."""
    walls = []
    for path in sorted(log_dir.glob("*.log")):
        try:
            text = path.read_text(errors="replace")
        except OSError:
            continue
        for line in text.splitlines():
            if '"trial_posted"' in line:
                try:
                    walls.append(float(json.loads(line)["wall_s"]))
                except (ValueError, KeyError, TypeError):
                    pass
    return round(sum(walls) / len(walls), 3) if walls else None


def _this_command() -> str:
    return " ".join(["fabloop", *sys.argv[1:]]) if sys.argv and "fabloop" in sys.argv[0] else "fabloop demo"


def _write_report(
    summary: dict[str, Any], results: Path, report_dir: Path, *, command: str | None = None
) -> None:
    """Copy the plot and summary to ``report_dir`` and write its README.md."""
    import shutil

    from fabloop.demo.report import markdown_report

    report_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy(results / "best_so_far.png", report_dir / "best_so_far.png")
    shutil.copy(results / "summary.json", report_dir / "summary.json")
    (report_dir / "README.md").write_text(markdown_report(summary, command=command or _this_command()))
    _log(f"report written to {report_dir / 'README.md'}")


def report_run(run_dir: Path, report_dir: Path | None, *, notes: tuple[str, ...] = ()) -> int:
    """Write the results (and the report) of an earlier or interrupted run from its database.

    Starts a server without a reaper or planner on the run's database (nothing is changed), reads the newest
    campaign through the API, writes ``results/`` and, with ``report_dir``, the Markdown report.
    """
    tokens_path = run_dir / "tokens.json"
    if not tokens_path.exists():
        _log(f"{run_dir} has no tokens.json: not a demo run directory")
        return 1
    stack = LocalStack(run_dir=run_dir, reaper_enabled=False)
    stack.tokens = json.loads(tokens_path.read_text())
    try:
        with interrupts_raise():
            stack.start_server()
            items = stack.api("GET", "/campaigns", params={"limit": 100})["items"]
            if not items:
                _log("no campaign in this run's database")
                return 1
            c = max(items, key=lambda c: c["id"])
            config = {}
            summary_path = run_dir / "results" / "summary.json"
            if summary_path.exists():
                config = json.loads(summary_path.read_text()).get("config", {})
            from fabloop.demo.report import write_results

            n_workers = len(list((run_dir / "logs").glob("demo-worker-*.log")))
            notes = (
                (
                    *notes,
                    f"Report re-read from the run's database with `fabloop demo --report-only {run_dir} "
                    f"--report-dir {report_dir}`.",
                )
                if report_dir is not None
                else notes
            )
            summary = write_results(
                stack.api,
                int(c["id"]),
                run_dir / "results",
                title=f"{c['name']}: {c['strategy']}, K={c['wafer_capacity']}",
                extra={
                    "sim_steps": config.get("sim_steps") or _sim_steps_from_notes(c["notes"]),
                    "n_workers": n_workers or None,
                    "config": config,
                    "timing": {"mean_episode_s": _episode_mean_s(run_dir / "logs")},
                    "machine": f"{platform.node()} {platform.machine()}, Python {platform.python_version()}",
                    "notes": list(notes),
                },
            )
            _log(
                f"campaign {c['id']} {summary['status']}: {summary['n_trials']} trials; results in "
                f"{run_dir / 'results'}"
            )
            if report_dir is not None:
                # Keep the command of the run itself when the report is re-written from its database.
                previous = report_dir / "README.md"
                match = (
                    re.search(r"^Command: `([^`]+)`", previous.read_text(), re.M)
                    if previous.exists()
                    else None
                )
                command = match.group(1) if match and "--report-only" not in match.group(1) else None
                _write_report(summary, run_dir / "results", report_dir, command=command)
    except Interrupted:
        return 130
    finally:
        stack.close()
    return 0


def _sim_steps_from_notes(notes: str) -> int | None:
    m = re.search(r"(\d+)-step episodes", notes or "")
    return int(m.group(1)) if m else None


def run_demo(config: DemoConfig) -> int:
    """Run the demo end to end; returns the process exit code (0 success, 1 failure, 130 interrupted)."""
    from fabloop._threads import pin_threads

    pin_threads(1)
    run_dir = config.run_dir or Path("runs") / "demo" / datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    if (run_dir / "fabloop.db").exists():
        _log(f"{run_dir} already holds a database; choose another --run-dir")
        return 1
    live = sys.stdout.isatty() if config.live is None else config.live
    stack = LocalStack(run_dir=run_dir, reaper_interval_s=min(2.0, config.lease_s / 4))
    code = 1
    try:
        with interrupts_raise():
            code = _run(stack, config, run_dir, live=live)
    except Interrupted as exc:
        _log(f"{exc} received: stopping the workers and the server…")
        code = 130
    except (RuntimeError, OSError, httpx.HTTPError) as exc:  # a child failed to start, the server died...
        _log(f"the demo failed: {exc}")
        if stack.server is not None and not stack.server.alive():
            _log(f"server log ({stack.server.log_path}):\n{stack.server.log_tail(1500)}")
        code = 1
    finally:
        stack.close()
        left = [pid for pid in stack.children.pids() if _pid_alive(pid)]
        if left:
            _log(f"warning: processes still running: {left}")
    return code


def _pid_alive(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie that is not our child any more cannot be reaped here; count only live ones.
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def _run(stack: LocalStack, config: DemoConfig, run_dir: Path, *, live: bool) -> int:
    _log(f"run directory {run_dir.resolve()}")
    stack.migrate()
    stack.make_tokens()
    stack.start_server()
    _log(f"server up at {stack.url} (SQLite {run_dir / 'fabloop.db'})")
    body = {
        "name": config.name,
        "strategy": config.strategy,
        "wafer_capacity": config.robots,
        "wafer_budget": config.wafers,
        "trials_per_robot": config.trials,
        "n_init_controllers": min(config.n_init, config.trials),
        "seed": config.seed,
        "auto_fabricate": True,
        "lease_s": config.lease_s,
        "max_attempts": 3,
        "notes": f"fabloop demo: {config.sim_steps}-step episodes, {config.workers} workers",
    }
    campaign = stack.api("POST", "/campaigns", json=body)
    cid = int(campaign["id"])
    created = time.monotonic()
    _log(
        f"campaign {cid} created: {config.wafers} wafers × {config.robots} robots × {config.trials} trials "
        f"({config.strategy}, {config.sim_steps}-step episodes)"
    )
    for i in range(config.workers):
        stack.start_worker(f"demo-worker-{i + 1}", campaign_id=cid, sim_steps=config.sim_steps)
    _log(f"{config.workers} simulation workers started (logs in {run_dir / 'logs'})")

    deadline = created + config.timeout_s
    with Progress(config, live=live) as progress:
        while True:
            c = stack.api("GET", f"/campaigns/{cid}")
            wafers = stack.api("GET", f"/campaigns/{cid}/wafers")["items"]
            progress.update(c, wafers)
            if c["status"] != "active":
                break
            dead = [w.name for w in stack.workers if not w.alive()]
            if len(dead) == len(stack.workers):
                _log(f"every worker exited; last log lines:\n{stack.workers[0].log_tail(1500)}")
                return 1
            if time.monotonic() > deadline:
                _log(f"timed out after {config.timeout_s:.0f} s")
                break
            time.sleep(1.0)
    wall_s = time.monotonic() - created
    stack.stop_workers()

    from fabloop.demo.report import write_results

    results = run_dir / "results"
    summary = write_results(
        stack.api,
        cid,
        results,
        title=f"{config.name}: {config.strategy}, K={config.robots}",
        extra={
            "sim_steps": config.sim_steps,
            "n_workers": config.workers,
            "timing": {
                "mean_episode_s": _episode_mean_s(run_dir / "logs"),
                "monitor_wall_s": round(wall_s, 1),
            },
            "machine": f"{platform.node()} {platform.machine()}, Python {platform.python_version()}",
            "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
            "notes": list(config.notes),
        },
    )
    _print_result(summary, stack, wall_s, keep_serving=config.keep_serving)
    if config.report_dir is not None:
        _write_report(summary, results, config.report_dir)
    ok = c["status"] == "complete"
    if config.keep_serving:
        _log(
            f"--keep-serving: the server stays up at {stack.url} until Ctrl-C "
            f"(staff token in {run_dir / 'tokens.json'})"
        )
        try:
            while stack.server is not None and stack.server.alive():
                time.sleep(1.0)
        except Interrupted as exc:  # the way to end --keep-serving, not a failure
            _log(f"{exc} received: stopping the server…")
            return 0 if ok else 1
        _log("the server exited")
        return 1
    return 0 if ok else 1


def _print_result(summary: dict[str, Any], stack: LocalStack, wall_s: float, *, keep_serving: bool) -> None:
    best = summary.get("best_robot") or {}
    dash = stack.dashboard_url()
    lines = [
        "",
        f"Campaign {summary['campaign_id']} ({summary['strategy']}) {summary['status']} in {wall_s:.0f} s: "
        f"{summary['counts']['robots_done']} robots tuned, {summary['n_trials']} trials.",
        f"Best robot: #{best.get('robot_id')} from wafer {best.get('cycle')}, reward {best.get('reward', 0):.4f}",
        "  morphology: " + ", ".join(f"{k}={v:.3f}" for k, v in (best.get("morphology") or {}).items()),
        "  controller: " + ", ".join(f"{k}={v:.3f}" for k, v in (best.get("controller") or {}).items()),
        "Best reward per wafer: "
        + ", ".join(
            f"{w['cycle']}: {w['best_reward']:.3f}"
            for w in summary["per_wafer"]
            if w["best_reward"] is not None
        ),
        (
            f"Dashboard: {dash} (sign in with the staff token in {stack.run_dir / 'tokens.json'}; "
            + (
                "up until Ctrl-C)"
                if keep_serving
                else "up while the demo runs: add --keep-serving to browse it)"
            )
        )
        if dash
        else f"Dashboard: not served by this build; API docs at {stack.url}/docs",
        f"Plots: {summary['files']['plot']}",
        f"Export: {summary['files']['export']} (CSV: {summary['files']['robots_csv']}, {summary['files']['trials_csv']})",
        f"Database: {stack.db_url}  ·  logs: {stack.run_dir / 'logs'}",
    ]
    sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()
