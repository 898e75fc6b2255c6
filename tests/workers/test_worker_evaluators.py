"""The command, manual and sim evaluators; worker settings."""

from __future__ import annotations

import dataclasses
import io
import math
import os
import sys
import threading
import time
from pathlib import Path

import pytest

from service.schemas import PAPER_CONTROLLER_SPEC, PAPER_MORPHOLOGY_SPEC, REWARD_BOUND, Provenance
from workers.config import WorkerSettings
from workers.evaluators import (
    CommandEvaluator,
    EvaluationFailed,
    ManualEvaluator,
    OperatorQuit,
    RobotReportedBroken,
    RobotSkipped,
    TrialAborted,
    TrialOutcome,
    TrialSpec,
    finite_metrics,
)
from workers.evaluators.command import parse_reward_output
from workers.evaluators.manual import LineReader

CTRL = (20.0, 0.5, 0.1, 0.1, 0.05, 0.05, 0.8, 0.8)
TRIAL = TrialSpec(
    campaign_id=1,
    robot_id=7,
    index=3,
    n_trials=10,
    morphology=(1.0, 1.1, 0.9),
    controller=CTRL,
    morphology_space=PAPER_MORPHOLOGY_SPEC,
    controller_space=PAPER_CONTROLLER_SPEC,
)

DRIVER = """
import json, sys
job = json.load(sys.stdin)
mode = sys.argv[1]
c, m = job["controller"], job["morphology"]
if mode == "json":
    print("driver starting")  # chatter before the answer: the last line counts
    print(json.dumps({"reward": c["cpg_freq"] / 100 + m["leg_scale_mid"], "dx": 0.5, "note": "text", "ok": True}))
elif mode == "bare":
    print(c["amp_vert"] * 10)
elif mode == "garbage":
    print("the robot fell off the table")
elif mode == "nan":
    print('{"reward": NaN}')
elif mode == "huge":
    print('{"reward": 1e308}')
elif mode == "exit":
    sys.stderr.write("serial port /dev/ttyUSB0 not found")
    sys.exit(3)
elif mode == "sleep":
    import time
    time.sleep(30)
elif mode == "echo":
    print(json.dumps({"reward": 1.0, "n": len(job["controller"]) + len(job["morphology"]), "index": job["trial"]["index"], "number": job["trial"]["number"]}))
"""


@pytest.fixture
def driver(tmp_path: Path) -> str:
    path = tmp_path / "driver.py"
    path.write_text(DRIVER)
    return f"{sys.executable} {path}"


def test_command_reads_a_json_reward_with_metrics(driver: str) -> None:
    out = CommandEvaluator(f"{driver} json", station="stand-2", operator="ana").evaluate(
        TRIAL, cancel=threading.Event()
    )
    assert out.reward == pytest.approx(0.2 + 1.1)
    assert out.metrics == {"dx": 0.5, "ok": 1.0}  # strings dropped, bools as numbers
    assert (
        out.provenance.kind == "real"
        and out.provenance.station == "stand-2"
        and out.provenance.operator == "ana"
    )


def test_command_reads_a_bare_number_and_gets_named_parameters(driver: str) -> None:
    assert CommandEvaluator(f"{driver} bare").evaluate(
        TRIAL, cancel=threading.Event()
    ).reward == pytest.approx(1.0)
    echo = CommandEvaluator(f"{driver} echo").evaluate(TRIAL, cancel=threading.Event())
    assert echo.metrics == {"n": 11.0, "index": 3.0, "number": 4.0}
    # after a sim pass of 5 trials, the stand's first trial is at index 5 and is number 1 of its budget
    stand = dataclasses.replace(TRIAL, index=5, number=1)
    assert stand.position == 1 and TRIAL.position == 4
    echo = CommandEvaluator(f"{driver} echo").evaluate(stand, cancel=threading.Event())
    assert echo.metrics == {"n": 11.0, "index": 5.0, "number": 1.0}


@pytest.mark.parametrize(
    ("mode", "message"),
    [
        ("garbage", "not a number"),
        ("nan", "finite"),
        ("huge", "outside the accepted range"),
        ("exit", "status 3.*ttyUSB0"),
    ],
)
def test_command_failures_are_clean(driver: str, mode: str, message: str) -> None:
    with pytest.raises(EvaluationFailed, match=message):
        CommandEvaluator(f"{driver} {mode}").evaluate(TRIAL, cancel=threading.Event())


def test_outcomes_and_metrics_hold_the_servers_reward_range() -> None:
    """What the server would refuse (|x| > REWARD_BOUND) fails the evaluation, or drops the metric."""
    beyond = math.nextafter(REWARD_BOUND, math.inf)
    assert TrialOutcome(reward=-REWARD_BOUND, provenance=Provenance()).reward == -REWARD_BOUND
    with pytest.raises(EvaluationFailed, match="outside the accepted range"):
        TrialOutcome(reward=beyond, provenance=Provenance())
    values = {"a": REWARD_BOUND, "b": -beyond, "c": 1e308, "d": math.nan, "e": True}
    assert finite_metrics(values) == {"a": REWARD_BOUND, "e": 1.0}


def test_command_timeout_kills_the_program(driver: str) -> None:
    started = time.monotonic()
    with pytest.raises(EvaluationFailed, match="longer than"):
        CommandEvaluator(f"{driver} sleep", timeout_s=0.5).evaluate(TRIAL, cancel=threading.Event())
    assert time.monotonic() - started < 5


def test_command_cancel_kills_the_program(driver: str) -> None:
    cancel = threading.Event()
    threading.Timer(0.3, cancel.set).start()
    started = time.monotonic()
    with pytest.raises(TrialAborted):
        CommandEvaluator(f"{driver} sleep").evaluate(TRIAL, cancel=cancel)
    assert time.monotonic() - started < 5


def test_command_that_does_not_exist() -> None:
    with pytest.raises(EvaluationFailed, match="cannot start"):
        CommandEvaluator("/nonexistent/driver --x").evaluate(TRIAL, cancel=threading.Event())


def test_parse_reward_output_cases() -> None:
    assert parse_reward_output(" 1.5\n") == (1.5, {})
    assert parse_reward_output('{"reward": 2, "dy": 0.1}') == (2.0, {"dy": 0.1})
    for bad in ("", "true", '{"reward": "1"}', '{"dx": 1}', "1e999"):
        with pytest.raises(EvaluationFailed):
            parse_reward_output(bad)


def _manual(lines: str) -> tuple[ManualEvaluator, io.StringIO, int]:
    read_fd, write_fd = os.pipe()
    os.write(write_fd, lines.encode())
    out = io.StringIO()
    return (
        ManualEvaluator(station="stand-1", operator="bo", stdin=os.fdopen(read_fd), stdout=out),
        out,
        write_fd,
    )


def test_manual_shows_the_parameters_and_validates_input() -> None:
    # typos, then 0.42 m and -0.1 m drift, confirmed (Enter) and sent (Enter)
    evaluator, out, write_fd = _manual("abc\n1e9\n nan \n0,42\n-0.1\n\n\n")
    os.close(write_fd)
    result = evaluator.evaluate(TRIAL, cancel=threading.Event())
    text = out.getvalue()
    assert "trial 4 of 10" in text and "stand stand-1" in text
    assert (
        "cpg_freq" in text and "rad/s" in text and "leg_scale_mid" in text and "range -3.142 .. 3.142" in text
    )
    assert "campaign 1 · robot 7" in text  # an older server sent no campaign name, wafer index or slot
    assert text.count("not a number") == 1 and text.count("out of range") == 2  # abc; 1e9 and nan
    assert "reward 0.41 m" in text and "NOT sent yet" in text
    assert result.reward == pytest.approx(0.42 - 0.1 * 0.1)
    assert result.metrics == {"dx": 0.42, "dy": -0.1, "episode_s": pytest.approx(20.05)}
    assert result.provenance.kind == "real" and result.provenance.operator == "bo"


def test_manual_shows_the_parts_label_and_the_episode_to_run() -> None:
    evaluator, out, write_fd = _manual("0.5\n\nr\n0.6\n\ny\nu\n0.7\n0.2\n\n\n")
    os.close(write_fd)
    evaluator.episode_s = 15.0
    trial = dataclasses.replace(TRIAL, campaign_name="hexa-2", wafer_index=1, slot=3)
    result = evaluator.evaluate(trial, cancel=threading.Event())
    text = out.getvalue()
    assert "=== hexa-2 · wafer 1 · slot 3: trial 4 of 10" in text and "Run the gait for 15 s" in text
    assert "amp_vert" in text and "m of stroke" in text and "factor" in text
    # 0.5 re-typed, 0.6 undone: only the last figures count
    assert text.count("undone") == 1 and result.metrics["dx"] == 0.7
    assert result.reward == pytest.approx(0.7 - 0.02)


def test_manual_commands_and_eof() -> None:
    for typed, error, match in (
        ("q\n", OperatorQuit, "quit"),
        ("s\n", RobotSkipped, "skipped"),
        ("?\nb\nleg off\ny\n", RobotReportedBroken, "leg off"),
        ("f\n\ny\n", EvaluationFailed, "failed run"),
        ("0.3\n", OperatorQuit, "ended"),  # the lateral drift is never typed: input ends
    ):
        evaluator, out, write_fd = _manual(typed)
        os.close(write_fd)
        with pytest.raises(error, match=match):
            evaluator.evaluate(TRIAL, cancel=threading.Event())
        assert issubclass(error, TrialAborted) or error is EvaluationFailed
    assert "commands: s skip" in out.getvalue()


def test_manual_wait_is_cancellable() -> None:
    evaluator, _, write_fd = _manual("")
    cancel = threading.Event()
    threading.Timer(0.3, cancel.set).start()
    with pytest.raises(TrialAborted, match="cancelled"):
        evaluator.evaluate(TRIAL, cancel=cancel)
    os.close(write_fd)


def test_line_reader_splits_chunks() -> None:
    read_fd, write_fd = os.pipe()
    os.write(write_fd, b"one\ntwo\nthree")
    os.close(write_fd)
    reader = LineReader(os.fdopen(read_fd))
    cancel = threading.Event()
    assert [reader.readline(cancel) for _ in range(4)] == ["one", "two", "three", None]


@pytest.mark.slow
def test_sim_evaluator_records_the_config_hash() -> None:
    from workers.evaluators.sim import SimTrialEvaluator

    evaluator = SimTrialEvaluator(n_control_steps=20)
    try:
        out = evaluator.evaluate(TRIAL, cancel=threading.Event())
    finally:
        evaluator.close()
    assert out.provenance.kind == "sim" and out.provenance.config_hash == evaluator.config.config_hash()
    assert {"dx", "dy", "saturation_fraction", "fell_over"} <= set(out.metrics)
    # the episode's credibility figures are stored with the trial
    from sim.credibility import FIGURE_NAMES

    assert set(FIGURE_NAMES) <= set(out.metrics)
    assert 0.0 <= out.metrics["airborne_fraction"] <= 1.0 and out.metrics["power_peak_w"] >= 0.0
    assert out.wall_s > 0


def test_settings_from_env_and_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FABLOOP_WORKER_SERVER_URL", "http://lab:8000/")
    monkeypatch.setenv("FABLOOP_WORKER_TOKEN", "t0k")
    monkeypatch.setenv("FABLOOP_WORKER_CONCURRENCY", "3")
    s = WorkerSettings(concurrency=2)
    assert s.server_url == "http://lab:8000" and s.concurrency == 2 and "t0k" not in repr(s)
    with pytest.raises(ValueError, match="--command"):
        WorkerSettings(evaluator="command")
    with pytest.raises(ValueError, match="concurrency 1"):
        WorkerSettings(evaluator="manual", concurrency=2)
    with pytest.raises(ValueError, match="http"):
        WorkerSettings(server_url="lab:8000")
