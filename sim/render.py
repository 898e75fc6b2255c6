"""Pictures of a gait: a PNG snapshot and an animated GIF, from PyBullet's CPU renderer.

Rendering uses the same episode as :meth:`SimEvaluator.evaluate <sim.rollout.SimEvaluator.evaluate>`
(same config, same physics; the coloured visual shapes do not touch the dynamics) with
``ER_TINY_RENDERER`` in DIRECT mode, so it needs no display or GPU. The camera follows the body.
Legs are coloured by tripod: {front-left, rear-left, mid-right} orange, the other three teal.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from sim.config import SimConfig
from sim.cpg import CpgParams
from sim.hexapod import Hexapod
from sim.morphology import Morphology
from sim.rollout import SimEvaluator
from sim.world import p


@dataclass(frozen=True)
class Camera:
    """A camera that follows the robot's body.

    Attributes:
        distance_m: Distance from the body centre, m.
        yaw_deg: Camera azimuth about the vertical, degrees (PyBullet's
            ``computeViewMatrixFromYawPitchRoll`` convention; 35 views the robot from its front right).
        pitch_deg: Elevation, degrees (negative looks down).
        fov_deg: Vertical field of view, degrees.
    """

    distance_m: float = 2.6
    yaw_deg: float = 35.0
    pitch_deg: float = -28.0
    fov_deg: float = 55.0

    def image(self, robot: Hexapod, width: int, height: int) -> Image.Image:
        """Render one RGB frame looking at the robot's body.

        Args:
            robot: The robot to look at (its client is used).
            width: Image width, px.
            height: Image height, px.
        """
        body, _ = robot.pose()
        target = [float(body[0]), float(body[1]), 0.15]
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=target,
            distance=self.distance_m,
            yaw=self.yaw_deg,
            pitch=self.pitch_deg,
            roll=0.0,
            upAxisIndex=2,
        )
        proj = p.computeProjectionMatrixFOV(
            fov=self.fov_deg, aspect=width / height, nearVal=0.05, farVal=30.0
        )
        _, _, rgba, _, _ = p.getCameraImage(
            width,
            height,
            viewMatrix=view,
            projectionMatrix=proj,
            renderer=p.ER_TINY_RENDERER,
            lightDirection=[0.4, -0.6, 1.0],
            shadow=1,
            physicsClientId=robot.client,
        )
        pixels = np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))
        return Image.fromarray(pixels[:, :, :3], mode="RGB")


def _parse(
    morphology: Morphology | Sequence[float], controller: CpgParams | Sequence[float]
) -> tuple[Morphology, CpgParams]:
    morph = morphology if isinstance(morphology, Morphology) else Morphology.from_sequence(morphology)
    ctrl = controller if isinstance(controller, CpgParams) else CpgParams.from_sequence(controller)
    return morph, ctrl


def _check_size(width: int, height: int) -> None:
    if not (16 <= width <= 1920 and 16 <= height <= 1080):
        raise ValueError(f"image size must be within 16x16 .. 1920x1080 px, got {width}x{height}")


def render_snapshot(
    morphology: Morphology | Sequence[float],
    controller: CpgParams | Sequence[float],
    path_png: str | os.PathLike[str],
    config: SimConfig | None = None,
    *,
    at_s: float = 2.0,
    width: int = 640,
    height: int = 480,
    camera: Camera | None = None,
) -> Path:
    """Write a PNG of the robot ``at_s`` seconds into its episode.

    Args:
        morphology: 3 leg scales (or a :class:`Morphology`).
        controller: 8 CPG parameters (or :class:`CpgParams`).
        path_png: Output file (parent directories are created).
        config: Simulation settings (``SimConfig()`` if None).
        at_s: Episode time of the snapshot, s, in [0, episode length].
        width: Image width, px.
        height: Image height, px.
        camera: Camera placement (:class:`Camera` defaults if None).

    Returns:
        The written path.

    Raises:
        ValueError: Bad morphology/controller values, image size or ``at_s``.
    """
    cfg = config if config is not None else SimConfig()
    morph, ctrl = _parse(morphology, controller)
    _check_size(width, height)
    if not 0.0 <= at_s <= cfg.episode_s:
        raise ValueError(f"at_s must be within [0, {cfg.episode_s}] s, got {at_s}")
    cam = camera if camera is not None else Camera()
    step = round(at_s / cfg.control_period_s)
    frames: list[Image.Image] = []

    def grab(robot: Hexapod, k: int) -> None:
        if k == step:
            frames.append(cam.image(robot, width, height))

    with SimEvaluator(cfg) as evaluator:
        evaluator.run_episode(morph, ctrl, visual=True, frame_every=1, on_frame=grab, n_steps=step)
    out = Path(path_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[-1].save(out, format="PNG", optimize=True)
    return out


def render_gif(
    morphology: Morphology | Sequence[float],
    controller: CpgParams | Sequence[float],
    path_gif: str | os.PathLike[str],
    config: SimConfig | None = None,
    *,
    duration_s: float = 4.0,
    fps: float = 10.0,
    width: int = 320,
    height: int = 240,
    camera: Camera | None = None,
) -> Path:
    """Write an animated GIF of the first ``duration_s`` seconds of the episode.

    Frames are taken every ``round(1 / (fps * control_period_s))`` control steps (every 2nd at 10 fps),
    so the GIF plays in real time. At the defaults (320×240, 10 fps, 4 s) it is a few hundred kB.

    Args:
        morphology: 3 leg scales (or a :class:`Morphology`).
        controller: 8 CPG parameters (or :class:`CpgParams`).
        path_gif: Output file (parent directories are created).
        config: Simulation settings (``SimConfig()`` if None).
        duration_s: Length of the clip, s, in (0, episode length].
        fps: Frames per second, in (0, 1 / control_period_s].
        width: Frame width, px.
        height: Frame height, px.
        camera: Camera placement (:class:`Camera` defaults if None).

    Returns:
        The written path.

    Raises:
        ValueError: Bad morphology/controller values, size, duration or frame rate.
    """
    cfg = config if config is not None else SimConfig()
    morph, ctrl = _parse(morphology, controller)
    _check_size(width, height)
    max_fps = 1.0 / cfg.control_period_s
    if not (math.isfinite(fps) and 0.0 < fps <= max_fps):
        raise ValueError(f"fps must be within (0, {max_fps:g}], got {fps}")
    if not (math.isfinite(duration_s) and 0.0 < duration_s <= cfg.episode_s):
        raise ValueError(f"duration_s must be within (0, {cfg.episode_s}] s, got {duration_s}")
    cam = camera if camera is not None else Camera()
    every = max(1, round(max_fps / fps))
    n_steps = round(duration_s / cfg.control_period_s)
    frames: list[Image.Image] = []

    def grab(robot: Hexapod, _k: int) -> None:
        frames.append(cam.image(robot, width, height))

    with SimEvaluator(cfg) as evaluator:
        evaluator.run_episode(morph, ctrl, visual=True, frame_every=every, on_frame=grab, n_steps=n_steps)
    # One shared palette keeps the file small and the colours steady between frames.
    palette = frames[len(frames) // 2].quantize(colors=64, method=Image.Quantize.MEDIANCUT)
    quantized = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    out = Path(path_gif)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame_ms = round(1000.0 * every * cfg.control_period_s)
    quantized[0].save(
        out,
        format="GIF",
        save_all=True,
        append_images=quantized[1:],
        duration=frame_ms,
        loop=0,
        optimize=True,
    )
    return out
