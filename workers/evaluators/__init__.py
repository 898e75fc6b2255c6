"""Trial evaluators: the simulator, an operator at a real stand, or a user program (a robot's driver)."""

from workers.evaluators.base import (
    EvaluationFailed,
    OperatorQuit,
    RobotReportedBroken,
    RobotSkipped,
    StatusDisplay,
    TrialAborted,
    TrialEvaluator,
    TrialOutcome,
    TrialSpec,
    finite_metrics,
)
from workers.evaluators.command import CommandEvaluator, parse_reward_output
from workers.evaluators.manual import ManualEvaluator

__all__ = [
    "CommandEvaluator",
    "EvaluationFailed",
    "ManualEvaluator",
    "OperatorQuit",
    "RobotReportedBroken",
    "RobotSkipped",
    "StatusDisplay",
    "TrialAborted",
    "TrialEvaluator",
    "TrialOutcome",
    "TrialSpec",
    "finite_metrics",
    "parse_reward_output",
]
