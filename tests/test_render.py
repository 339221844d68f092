"""The README picture command (`python -m envs.render`): its `--pose` refusals, the automatic
pose (it must see the goal post and not face a wall), and a smoke run that writes a PNG."""

import jax
import numpy as np
import pytest

import envs
from envs import render


@pytest.fixture(scope="module")
def office():
    env = envs.make("office", image_height=8, image_width=10, noise="none", pixel_noise_std=0.0)
    return env, jax.jit(env.reset)(jax.random.PRNGKey(0))


@pytest.mark.parametrize("value", ["1,2", "a,b,c", "1,2,3,4", "1,2,nan", "99,0,0", "0,-3.5,0"])
def test_bad_pose_is_refused_naming_it(value, office):
    env, _ = office  # (99, 0) is outside the office; (0, -3.5) touches the partition
    with pytest.raises(ValueError, match=f"--pose='{value}'"):
        render.parse_pose(value, env)


def test_bad_pose_cli_is_one_line(capsys, tmp_path):
    out = tmp_path / "x.png"
    assert render.main(["--scene", "office", "--out", str(out), "--pose=1,2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: --pose='1,2' is invalid"), err
    assert not out.exists()


def test_parse_pose_takes_degrees(office):
    env, _ = office
    x, y, yaw = render.parse_pose("-1.5,2,90", env)
    assert (x, y) == (-1.5, 2.0) and yaw == pytest.approx(np.pi / 2)


def test_auto_pose_sees_the_goal_and_the_room(office):
    env, state = office
    chosen = render.choose_pose(env, state)
    assert chosen.goal_in_view
    assert chosen.mean_depth > 2.0  # not a wall at 20 cm (that scores about 0.2)
    # a pose right in front of the outer wall scores what the docstring says
    x1 = env.geometry.bounds[1]
    points = np.array([[x1 - 0.6, 0.0]], np.float32)
    depth, *_ = render.view_scores(env, state, points, np.zeros(1, np.float32))
    assert depth[0, 0] < 0.5


def test_pose_smoke_writes_png(tmp_path, capsys):
    out = tmp_path / "office.png"
    assert render.main(["--scene", "office", "--out", str(out), "--pose=-1.4,1.8,-90",
                        "--height", "8", "--width", "10"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
