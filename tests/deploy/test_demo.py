"""``fabloop demo`` end to end in a subprocess: a tiny campaign completes and leaves results and no process;
SIGINT mid-run and kill -9 of the demo leave no child process behind either."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from harness import wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

FABLOOP = str(Path(sys.executable).parent / "fabloop")
ENV = {
    **os.environ,
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}


def _children_of(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc; zombies excluded)."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(entry)] = int(fields[1])
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier and p not in out}
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _start_demo(run_dir: Path, *args: str) -> subprocess.Popen[str]:
    argv = [FABLOOP, "demo", "--run-dir", str(run_dir), "--no-live", *args]
    return subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, start_new_session=True
    )


def _wait_for_workers(proc: subprocess.Popen[str], run_dir: Path) -> set[int]:
    """Block until both demo workers are up and one has posted a trial; return the demo's descendants then.

    Waiting for both (not just the first to post) matters on a loaded machine: a worker still starting
    when SIGINT arrives has logged nothing, and the graceful-stop check would read an empty log.
    """

    def posted() -> bool:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        texts = [p.read_text(errors="replace") for p in (run_dir / "logs").glob("demo-worker-*.log")]
        return (
            len(texts) >= 2
            and all('"worker_started"' in t for t in texts)
            and any('"trial_posted"' in t for t in texts)
        )

    wait_for(posted, timeout_s=150, interval_s=0.3, what="the demo's first trial")
    kids = _children_of(proc.pid)
    assert len(kids) >= 3, f"expected a server and 2 workers under the demo, found {kids}"
    return kids


def _kill_group(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


def test_tiny_demo_completes_prints_the_best_robot_and_leaves_no_process(tmp_path: Path) -> None:
    run_dir = tmp_path / "demo"
    proc = _start_demo(
        run_dir, "--wafers", "2", "--robots", "2", "--trials", "3", "--n-init", "2", "--sim-steps", "20"
    )
    seen: set[int] = set()
    try:
        while proc.poll() is None:
            seen |= _children_of(proc.pid)
            time.sleep(0.2)
        out = proc.stdout.read() if proc.stdout else ""
    finally:
        _kill_group(proc)
    assert proc.returncode == 0, out
    assert "Best robot:" in out and "leg_scale_front=" in out and "cpg_freq=" in out, out
    assert "Plots:" in out and "Export:" in out and "Dashboard:" in out
    results = run_dir / "results"
    summary = json.loads((results / "summary.json").read_text())
    assert summary["status"] == "complete"
    assert summary["n_trials"] == 2 * 2 * 3
    assert [w["cycle"] for w in summary["per_wafer"]] == [1, 2]
    assert summary["best_robot"]["reward"] == max(w["best_reward"] for w in summary["per_wafer"])
    assert (results / "best_so_far.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((results / "export.json").read_text())
    assert (results / "trials.csv").read_text().count("\n") >= 12
    assert len(seen) >= 3, seen
    assert [p for p in seen if _alive(p)] == []
    assert oct((run_dir / "tokens.json").stat().st_mode & 0o777) == "0o600"


def test_sigint_mid_run_stops_every_child(tmp_path: Path) -> None:
    run_dir = tmp_path / "demo"
    proc = _start_demo(run_dir, "--wafers", "3", "--robots", "3", "--trials", "30", "--sim-steps", "100")
    try:
        kids = _wait_for_workers(proc, run_dir)
        os.kill(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal delivers to the demo
        code = proc.wait(60)
        out = proc.stdout.read() if proc.stdout else ""
    finally:
        _kill_group(proc)
    assert code == 130, out
    assert "SIGINT received" in out, out
    assert [p for p in kids if _alive(p)] == [], out
    # The workers stopped gracefully: each released its robot (nothing is left claimed).
    logs = [p.read_text(errors="replace") for p in (run_dir / "logs").glob("demo-worker-*.log")]
    assert all('"worker_stopped"' in text for text in logs), logs


def test_kill_9_of_the_demo_takes_its_children_down(tmp_path: Path) -> None:
    run_dir = tmp_path / "demo"
    proc = _start_demo(run_dir, "--wafers", "3", "--robots", "3", "--trials", "30", "--sim-steps", "100")
    try:
        kids = _wait_for_workers(proc, run_dir)
        os.kill(proc.pid, signal.SIGKILL)  # no handler, no atexit: only PR_SET_PDEATHSIG is left
        proc.wait(10)
        wait_for(
            lambda: not [p for p in kids if _alive(p)],
            timeout_s=10,
            interval_s=0.1,
            what="the demo's children to die with it",
        )
    finally:
        _kill_group(proc)
        for p in kids:
            if _alive(p):
                os.kill(p, signal.SIGKILL)


def test_keep_serving_leaves_the_server_up_until_ctrl_c(tmp_path: Path) -> None:
    import httpx

    run_dir = tmp_path / "demo"
    proc = _start_demo(
        run_dir,
        "--wafers",
        "1",
        "--robots",
        "2",
        "--trials",
        "2",
        "--n-init",
        "1",
        "--sim-steps",
        "20",
        "--keep-serving",
    )
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "".join(lines)
            lines.append(line)
            if "--keep-serving:" in line:
                break
        out = "".join(lines)
        url = next(w for w in out.split() if w.startswith("http://127.0.0.1:") and w.count(":") == 2)
        assert httpx.get(url.rstrip(",") + "/health", timeout=5).status_code == 200
        kids = _children_of(proc.pid)
        time.sleep(1.0)
        assert proc.poll() is None, "the demo exited despite --keep-serving"
        os.kill(proc.pid, signal.SIGINT)
        code = proc.wait(40)
    finally:
        _kill_group(proc)
    assert code == 0, out
    assert kids and [p for p in kids if _alive(p)] == []
