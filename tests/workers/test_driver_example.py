"""The example driver of docs/driver-protocol.md, run as the worker runs it (``CommandEvaluator``)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from test_worker_evaluators import TRIAL  # the paper-space trial the evaluator tests use

from sim.config import SimConfig
from workers.evaluators import EvaluationFailed
from workers.evaluators.command import CommandEvaluator

ROOT = Path(__file__).resolve().parents[2]
DRIVER = ROOT / "examples" / "drive_robot.py"


def test_the_sim_stand_answers_a_trial_with_sim_provenance() -> None:
    evaluator = CommandEvaluator(f"{sys.executable} {DRIVER} --stand sim --steps 40", timeout_s=120)
    outcome = evaluator.evaluate(TRIAL, cancel=threading.Event())
    assert math.isfinite(outcome.reward) and outcome.metrics["dx"] != 0.0
    assert outcome.provenance.kind == "sim"
    assert outcome.provenance.config_hash == SimConfig(n_control_steps=40).config_hash()
    assert 0.0 <= outcome.metrics["airborne_fraction"] <= 1.0


def test_an_unwritten_serial_stand_is_a_failed_evaluation() -> None:
    evaluator = CommandEvaluator(f"{sys.executable} {DRIVER} --stand serial --port /dev/null", timeout_s=60)
    with pytest.raises(EvaluationFailed) as failed:
        evaluator.evaluate(TRIAL, cancel=threading.Event())
    assert "status 3" in str(failed.value) and "not written" in str(failed.value)


def test_a_job_it_cannot_read_exits_2() -> None:
    done = subprocess.run(
        [sys.executable, str(DRIVER)], input=json.dumps({"controller": {}}), capture_output=True, text=True
    )
    assert done.returncode == 2 and "cannot read the job" in done.stderr
