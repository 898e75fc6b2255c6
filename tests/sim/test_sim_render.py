"""Pictures: a PNG snapshot and a small animated GIF from the CPU renderer in DIRECT mode."""

import math

import numpy as np
import pytest
from PIL import Image

from sim.render import render_gif, render_snapshot

pytestmark = pytest.mark.slow

GAIT = (30.0, math.pi, 0.05, 0.05, 0.05, 0.05, 1.0, 1.0)


def test_snapshot_png(tmp_path):
    path = render_snapshot(
        (1.0, 1.0, 1.0), GAIT, tmp_path / "deep" / "snap.png", at_s=0.5, width=160, height=120
    )
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size == (160, 120)
        pixels = np.asarray(im.convert("RGB"), dtype=np.float64)
    assert pixels.std() > 10.0  # not a blank frame: floor, body and legs are drawn
    # the legs' tripod colours (orange, teal) are in the picture
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    assert np.any((r > 150) & (g < 140) & (b < 90))
    assert np.any((g > 110) & (b > 110) & (r < 90))


def test_gif_is_animated_small_and_follows_the_robot(tmp_path):
    path = render_gif((1.0, 1.0, 1.0), GAIT, tmp_path / "gait.gif", duration_s=1.0, fps=10.0)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == (320, 240)
        assert im.n_frames == 11  # frames at 0, 0.1, ..., 1.0 s
        assert im.info["duration"] == 100
        frames = []
        for i in (0, im.n_frames - 1):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB"), dtype=np.float64))
    assert np.abs(frames[0] - frames[1]).mean() > 1.0  # the legs moved (the camera keeps the body centred)
    assert path.stat().st_size < 2_000_000


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fps": 0.0}, "fps"),
        ({"fps": 30.0}, "fps"),
        ({"duration_s": 0.0}, "duration_s"),
        ({"duration_s": 25.0}, "duration_s"),
        ({"width": 4}, "image size"),
    ],
)
def test_bad_render_arguments(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        render_gif((1.0, 1.0, 1.0), GAIT, tmp_path / "x.gif", **kwargs)
    assert not (tmp_path / "x.gif").exists()


def test_bad_parameters_rejected_before_rendering(tmp_path):
    with pytest.raises(ValueError, match="leg_scale_front"):
        render_snapshot((2.0, 1.0, 1.0), GAIT, tmp_path / "x.png")
