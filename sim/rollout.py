"""One episode: a (morphology, controller) pair walks for 401 control steps; the reward is distance.

Episode (docs/algorithm.md §7; the reward §2):

1. reset the world, build the robot, run the CPG's 1000 warm-up updates;
2. put the joints on the first commanded targets, stand the robot just above the ground and let it
   settle for ``settle_s`` holding those targets; record the start pose;
3. for each of ``n_control_steps``: encode the CPG → send the 12 targets → ``substeps`` physics
   steps (50 ms) → one CPG update;
4. the reward compares the end pose with the start pose (``reward_mode``).

Nothing is random: the same inputs and :class:`~sim.config.SimConfig` give a bit-identical result.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from sim.config import SimConfig
from sim.cpg import BoolArray, Cpg, CpgParams, FloatArray, stroke_to_angles
from sim.credibility import CredibilityCollector, CredibilityFigures
from sim.hexapod import Hexapod
from sim.morphology import Morphology
from sim.world import World, p


@dataclass(frozen=True)
class RolloutResult:
    """Outcome of one simulated episode.

    Attributes:
        reward: Episode reward (``SimConfig.reward_mode``), m.
        dx: Body displacement along +x (the initial heading) from the start pose, m.
        dy: Lateral body displacement, m.
        final_height_m: Body-centre height above the ground at the end, m.
        fell_over: True if the body tilted more than ``fall_tilt_rad`` at some control step.
        saturation_fraction: Fraction of the ``12 * n_steps`` motor targets clipped by the stroke.
        wall_s: Wall-clock time of the whole evaluation (build, warm-up, settle, episode), s.
        config_hash: :meth:`SimConfig.config_hash` of the settings used.
        n_steps: Control steps simulated.
        reward_mode: The reward definition used.
        airborne_fraction: Share of the physics steps with no robot-ground contact.
        power_peak_w: Peak positive mechanical power of the 12 joints in one physics step, W.
        power_mean_w: Mean positive mechanical power of the 12 joints, W.
        stance_slip_m_s: Mean horizontal contact-point speed of the feet in contact, m/s.
        body_speed_m_s: Mean horizontal body speed, m/s.
        slip_ratio: ``stance_slip_m_s`` over the body speed (floored at 1 mm/s).
        noslip_bound_m: Distance the executed joint motion allows if no foot slips, m.
        noslip_ratio: ``|dx|`` over ``noslip_bound_m`` (floored at 1 mm).
        pitch_peak_deg: Largest absolute body pitch, degrees.
        roll_peak_deg: Largest absolute body roll, degrees.
        contact_force_peak_bw: Largest total ground normal force, in body weights.

    The last eleven are the episode's credibility figures (:mod:`sim.credibility` defines them), sampled
    on every physics step of the recorded episode.
    """

    reward: float
    dx: float
    dy: float
    final_height_m: float
    fell_over: bool
    saturation_fraction: float
    wall_s: float
    config_hash: str
    n_steps: int
    reward_mode: str
    airborne_fraction: float
    power_peak_w: float
    power_mean_w: float
    stance_slip_m_s: float
    body_speed_m_s: float
    slip_ratio: float
    noslip_bound_m: float
    noslip_ratio: float
    pitch_peak_deg: float
    roll_peak_deg: float
    contact_force_peak_bw: float

    @property
    def provenance(self) -> dict[str, Any]:
        """Where the reward came from: ``{"kind": "sim", "config_hash": ...}`` (the hash covers the reward mode)."""
        return {"kind": "sim", "config_hash": self.config_hash}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field."""
        return asdict(self)


def episode_reward(dx: float, dy: float, mode: str, lateral_penalty: float) -> float:
    """Reward of a displacement (docs/algorithm.md §2).

    Args:
        dx: ``x_end - x_start``, m.
        dy: ``y_end - y_start``, m.
        mode: ``"forward"``: ``dx - k |dy|``; ``"paper_code"``: ``|(x_start - x_end) + k |dy||``.
        lateral_penalty: ``k``.

    Returns:
        The reward, m.
    """
    if mode == "forward":
        return dx - lateral_penalty * abs(dy)
    if mode == "paper_code":
        return abs(-dx + lateral_penalty * abs(dy))
    raise ValueError(f"unknown reward_mode {mode!r}; expected 'forward' or 'paper_code'")


class SimEvaluator:
    """Evaluates (morphology, controller) pairs on one reusable PyBullet DIRECT client.

    Implements the :class:`~sim.evaluator.Evaluator` protocol. Not thread-safe: use one evaluator per
    thread or process.

    Args:
        config: Physics and episode settings (``SimConfig()`` by default).
    """

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config if config is not None else SimConfig()
        self._hash = self.config.config_hash()
        self._world: World | None = World(self.config)

    @property
    def config_hash(self) -> str:
        """Hash of :attr:`config`, attached to every result."""
        return self._hash

    def evaluate(
        self, morphology: Morphology | Sequence[float], controller: CpgParams | Sequence[float]
    ) -> RolloutResult:
        """Simulate one episode.

        Args:
            morphology: :class:`Morphology` or 3 leg scales in ``MORPHOLOGY_PARAMS`` order.
            controller: :class:`CpgParams` or 8 values in ``CONTROLLER_PARAMS`` order.

        Returns:
            The episode's :class:`RolloutResult`.

        Raises:
            ValueError: A value count, a non-finite value or an out-of-bounds value (named, with bounds).
            RuntimeError: The evaluator was closed.
        """
        start = time.perf_counter()
        morph = morphology if isinstance(morphology, Morphology) else Morphology.from_sequence(morphology)
        ctrl = controller if isinstance(controller, CpgParams) else CpgParams.from_sequence(controller)
        trace = self.run_episode(morph, ctrl)
        wall_s = time.perf_counter() - start
        cfg = self.config
        dx, dy = trace.dx, trace.dy
        return RolloutResult(
            reward=float(episode_reward(dx, dy, cfg.reward_mode, cfg.lateral_penalty)),
            dx=dx,
            dy=dy,
            final_height_m=trace.final_height_m,
            fell_over=trace.min_up_z < math.cos(cfg.fall_tilt_rad),
            saturation_fraction=trace.saturation_fraction,
            wall_s=wall_s,
            config_hash=self._hash,
            n_steps=cfg.n_control_steps,
            reward_mode=cfg.reward_mode,
            **trace.credibility.figures_dict(),
        )

    def run_episode(
        self,
        morphology: Morphology,
        controller: CpgParams,
        *,
        visual: bool = False,
        frame_every: int = 0,
        on_frame: Callable[[Hexapod, int], None] | None = None,
        n_steps: int | None = None,
    ) -> EpisodeTrace:
        """Simulate one episode and return its raw trace (used by :meth:`evaluate` and the renderer).

        Args:
            morphology: The robot.
            controller: The CPG parameters.
            visual: Build visual shapes (for rendering).
            frame_every: Call ``on_frame(hexapod, step)`` every this many control steps (0 = never).
            on_frame: Callback for frames; receives the :class:`Hexapod` and the control-step index
                (called before that step's command, and once more after the last step).
            n_steps: Control steps to simulate (``config.n_control_steps`` if None; the renderer stops
                early).

        Returns:
            The :class:`EpisodeTrace`.
        """
        if self._world is None:
            raise RuntimeError("SimEvaluator is closed")
        cfg, world = self.config, self._world
        world.reset(ground_visual=visual)
        robot = Hexapod(world.client, morphology, cfg, visual=visual)
        cpg = Cpg(controller)

        def targets() -> tuple[FloatArray, FloatArray, BoolArray]:
            t_v, t_h = cpg.motor_targets()
            return stroke_to_angles(
                t_v,
                t_h,
                stroke_m=cfg.stroke_m,
                lift_max_rad=cfg.lift_max_rad,
                swing_max_rad=cfg.swing_max_rad,
                polarity=cfg.stroke_polarity,
            )

        lift, swing, _ = targets()
        robot.place(lift, swing)
        robot.command(lift, swing)
        step = p.stepSimulation
        cid = world.client
        for _ in range(cfg.settle_steps):
            step(physicsClientId=cid)
        start_xyz, min_up_z = robot.pose()
        steps = cfg.n_control_steps if n_steps is None else n_steps
        n_saturated = 0
        collector = CredibilityCollector.for_robot(robot, world.ground_id, cfg)
        collector.begin()
        sample = collector.sample
        for k in range(steps):
            if frame_every and k % frame_every == 0 and on_frame is not None:
                on_frame(robot, k)
            lift, swing, saturated = targets()
            n_saturated += int(saturated.sum())
            robot.command(lift, swing)
            for _ in range(cfg.substeps):
                step(physicsClientId=cid)
                sample()
            cpg.update()
            _, up_z = robot.pose()
            min_up_z = min(min_up_z, up_z)
        if frame_every and on_frame is not None:
            on_frame(robot, steps)
        end_xyz, _ = robot.pose()
        dx = float(end_xyz[0] - start_xyz[0])
        return EpisodeTrace(
            dx=dx,
            dy=float(end_xyz[1] - start_xyz[1]),
            final_height_m=float(end_xyz[2]),
            min_up_z=float(min_up_z),
            saturation_fraction=n_saturated / (12.0 * max(steps, 1)),
            credibility=collector.figures(dx),
        )

    def close(self) -> None:
        """Release the physics client (idempotent)."""
        if self._world is not None:
            self._world.close()
            self._world = None

    def __enter__(self) -> SimEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # best effort; close() is the contract
        try:
            self.close()
        except Exception:
            pass


@dataclass(frozen=True)
class EpisodeTrace:
    """Raw measurements of one episode (see :class:`RolloutResult` for the meanings)."""

    dx: float
    dy: float
    final_height_m: float
    min_up_z: float
    saturation_fraction: float
    credibility: CredibilityFigures


def evaluate(
    morphology: Morphology | Sequence[float],
    controller: CpgParams | Sequence[float],
    config: SimConfig | None = None,
) -> RolloutResult:
    """Simulate one episode on a fresh client (convenience; reuse a :class:`SimEvaluator` for many).

    Args:
        morphology: 3 leg scales (or a :class:`Morphology`).
        controller: 8 CPG parameters (or :class:`CpgParams`).
        config: Settings; ``SimConfig()`` if None.

    Returns:
        The episode's :class:`RolloutResult`.
    """
    with SimEvaluator(config) as evaluator:
        return evaluator.evaluate(morphology, controller)
