"""``fabloop sim ...`` and ``fabloop bench sim``: JSON output, bad input exits 2 with a one-line error."""

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from fabloop.cli import app

GAIT = "30,3.14159,0.05,0.05,0.05,0.05,1,1"


def run(*args: str):
    return CliRunner().invoke(app, list(args))


def test_params_json_lists_names_bounds_units():
    res = run("sim", "params", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert [p["name"] for p in data["morphology"]] == ["leg_scale_front", "leg_scale_mid", "leg_scale_rear"]
    assert data["controller"][0] == {"name": "cpg_freq", "low": 1.0, "high": 45.0, "unit": "rad/s"}
    assert len(data["controller"]) == 8
    assert "cpg_freq" in run("sim", "params").stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--morphology", "1.0,1.0,1.5", "--controller", GAIT],
            "leg_scale_rear=1.5 is out of bounds (leg_scale_rear in [0.7, 1.4]",
        ),
        (["--morphology", "1,1", "--controller", GAIT], "morphology needs 3 values"),
        (["--controller", "30,nan,0.05,0.05,0.05,0.05,1,1"], "phase_offset must be finite"),
        (["--controller", "30,0,0.05,0.05,0.05,0.05,1"], "controller needs 8 values"),
        (["--controller", "30,zero,0.05,0.05,0.05,0.05,1,1"], "value 2 ('zero') is not a number"),
        (["--controller", "30,,0.05,0.05,0.05,0.05,1,1"], "comma-separated numbers"),
        (["--controller", GAIT, "--reward-mode", "sideways"], "--reward-mode must be one of"),
    ],
)
def test_bad_input_exits_2_with_a_clear_message(args, message):
    res = run("sim", "evaluate", *args)
    assert res.exit_code == 2
    assert message in res.stderr
    assert "Traceback" not in res.output and res.stdout == ""


def test_render_rejects_unknown_format(tmp_path):
    res = run("sim", "render", "--controller", GAIT, "--out", str(tmp_path / "gait.mp4"))
    assert res.exit_code == 2 and "must end in .gif or .png" in res.stderr


@pytest.mark.slow
def test_evaluate_json_in_a_subprocess_prints_one_object():
    code = "import sys; from fabloop.cli import main; sys.argv[0] = 'fabloop'; main()"
    args = ["sim", "evaluate", "--morphology", "1.0,1.0,1.0", "--controller", GAIT, "--json"]
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)  # nothing else on stdout (no pybullet banner)
    assert {"reward", "dx", "dy", "wall_s", "config_hash"} <= set(data)
    assert data["reward"] > 1.0 and data["n_steps"] == 401


@pytest.mark.slow
def test_evaluate_paper_code_mode_and_text_output():
    res = run(
        "sim",
        "evaluate",
        "--controller",
        "12,-1.1,0.38,0.22,0,0,1,1",
        "--reward-mode",
        "paper_code",
        "--json",
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["reward_mode"] == "paper_code" and data["dx"] < 0 < data["reward"]
    text = run("sim", "evaluate", "--controller", GAIT)
    assert text.exit_code == 0 and "reward" in text.stdout and "config hash" in text.stdout


@pytest.mark.slow
def test_render_png_and_gif(tmp_path):
    res = run(
        "sim",
        "render",
        "--controller",
        GAIT,
        "--out",
        str(tmp_path / "s.png"),
        "--duration-s",
        "0.5",
        "--json",
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["format"] == "png" and (tmp_path / "s.png").stat().st_size > 1000
    res = run("sim", "render", "--controller", GAIT, "--out", str(tmp_path / "g.gif"), "--duration-s", "0.5")
    assert res.exit_code == 0 and "wrote" in res.stdout
    assert (tmp_path / "g.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")


@pytest.mark.slow
def test_bench_sim_json():
    res = run("bench", "sim", "--episodes", "2", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert {"episode_wall_s_p50", "episode_wall_s_p90", "real_time_factor", "n", "episode_cpu_s_p50"} <= set(
        data
    )
    assert data["n"] == 2 and data["real_time_factor"] > 1.0
