#!/usr/bin/env python3
"""An example driver for ``fabloop worker --evaluator command`` (the protocol: docs/driver-protocol.md).

The worker starts this program once per trial, writes one JSON job on its stdin and reads the reward
from its stdout. This example has two stands:

- ``--stand sim`` (runnable anywhere fabloop is installed): the PyBullet hexapod plays the stand, and
  the trial's provenance says ``sim``, so only a campaign that admits sim trials stores it (a campaign
  with ``"evaluators": ["sim", "command"]``);
- ``--stand serial``: the skeleton of a real stand, :class:`SerialStand`. Fill in its three methods for
  your hardware; until then it exits with status 3, which the worker counts as a failed evaluation.

Exit status: 0 with the reward printed; 2 for a job this driver cannot read (a bug: fix the driver);
3 when the stand fails (no reward: the worker releases the robot and counts one failure against the
campaign's ``max_failures``).

    fabloop worker --evaluator command --command "python examples/drive_robot.py --stand sim"
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

#: Exit status for a job the driver cannot read.
BAD_JOB = 2
#: Exit status for a stand that failed (no measurement).
STAND_FAILED = 3


class StandError(RuntimeError):
    """The stand could not run the gait or measure it."""


class SimStand:
    """The simulated hexapod as the stand: one episode per trial, ``steps`` control steps long."""

    def __init__(self, steps: int | None) -> None:
        from sim.config import SimConfig
        from sim.rollout import SimEvaluator

        self.config = SimConfig() if steps is None else SimConfig(n_control_steps=steps)
        self.sim = SimEvaluator(self.config)

    def run(self, morphology: dict[str, float], controller: dict[str, float]) -> dict[str, Any]:
        from sim.cpg import CONTROLLER_PARAMS
        from sim.morphology import MORPHOLOGY_PARAMS

        try:
            m = [morphology[p.name] for p in MORPHOLOGY_PARAMS]
            c = [controller[p.name] for p in CONTROLLER_PARAMS]
        except KeyError as exc:
            raise StandError(f"the simulator needs the parameter {exc.args[0]!r}") from None
        result = self.sim.evaluate(m, c)
        return {
            "reward": result.reward,
            "dx": result.dx,
            "dy": result.dy,
            "airborne_fraction": result.airborne_fraction,
            "provenance": result.provenance,
        }


class SerialStand:
    """Skeleton of a physical stand on a serial line: fill in the three methods for your hardware.

    A trial: send the gait (the CPG parameters, in the units docs/driver-protocol.md lists), run it for
    the episode's length with the robot on the track, and read the distance walked along the track (m)
    from the stand's encoder. Raise :class:`StandError` with a reason on any failure (a timeout, an
    e-stop, a robot off the track): the worker records the reason and counts the failure.
    """

    def __init__(self, port: str) -> None:
        self.port = port

    def send_gait(self, controller: dict[str, float]) -> None:
        raise StandError(f"SerialStand.send_gait is not written for this lab's stand yet ({self.port})")

    def run_episode(self, seconds: float) -> None:
        raise StandError("SerialStand.run_episode is not written yet")

    def read_distance_m(self) -> float:
        raise StandError("SerialStand.read_distance_m is not written yet")

    def run(
        self, morphology: dict[str, float], controller: dict[str, float], seconds: float
    ) -> dict[str, Any]:
        self.send_gait(controller)
        self.run_episode(seconds)
        distance = self.read_distance_m()
        return {"reward": distance, "dx": distance}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stand", choices=["sim", "serial"], default="sim")
    parser.add_argument("--port", default="/dev/ttyUSB0", help="Serial port of --stand serial.")
    parser.add_argument("--seconds", type=float, default=20.0, help="Episode length on a real stand, s.")
    parser.add_argument("--steps", type=int, default=None, help="Control steps of a simulated episode.")
    args = parser.parse_args(argv)
    try:
        job = json.load(sys.stdin)
        morphology, controller = dict(job["morphology"]), dict(job["controller"])
        trial = dict(job["trial"])
    except (ValueError, KeyError, TypeError) as exc:
        print(f"cannot read the job: {exc!r}", file=sys.stderr)
        return BAD_JOB
    print(
        f"robot {trial.get('robot_id')} trial {trial.get('index')}: {json.dumps(controller)}", file=sys.stderr
    )
    try:
        if args.stand == "sim":
            answer = SimStand(args.steps).run(morphology, controller)
        else:
            answer = SerialStand(args.port).run(morphology, controller, args.seconds)
    except StandError as exc:
        print(f"stand failed: {exc}", file=sys.stderr)
        return STAND_FAILED
    print(json.dumps(answer))  # the last line of stdout is the answer
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
