"""Fisheye geometry against the equidistant model, and a rendered wall at a known distance."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.camera import FisheyeCamera, fisheye_directions, focal_length


@pytest.mark.parametrize("hw", [(128, 160), (12, 16), (7, 9)])
def test_equidistant_projection(hw):
    h, w = hw
    fov = 210.0
    d = fisheye_directions(h, w, fov).reshape(h, w, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    r = np.hypot(u + 0.5 - w / 2, v + 0.5 - h / 2)
    theta = np.arccos(np.clip(d[..., 0], -1, 1))
    np.testing.assert_allclose(theta, r / focal_length(w, fov), atol=2e-4)
    # the image width spans the field of view edge to edge
    assert np.isclose(np.degrees((w / 2) / focal_length(w, fov)) * 2, fov)
    # left half looks left (+y), top half looks up (+z)
    assert np.all(d[:, : w // 2, 1] > 0) and np.all(d[:, w - w // 2:, 1] < 0)
    assert np.all(d[: h // 2, :, 2] > 0) and np.all(d[h - h // 2:, :, 2] < 0)


def test_edge_pixel_angle():
    h, w, fov = 128, 160, 210.0
    d = fisheye_directions(h, w, fov).reshape(h, w, 3)
    # the centre of the leftmost pixel, half a pixel above the centre row
    expected = np.hypot(w / 2 - 0.5, 0.5) / focal_length(w, fov)
    assert np.isclose(np.arccos(d[h // 2 - 1, 0, 0]), expected, atol=1e-5)
    assert np.degrees(expected) > 103.5  # beyond 90 deg: the fisheye sees behind its axis


def test_wall_distance_and_shading():
    """Camera at a known pose in the office, facing the east wall at x = 4.95 (inner face)."""
    spec = envs.scene_spec("office")
    model = mujoco.MjModel.from_xml_path(str(spec.xml_path()))
    geo = envs.scene.SceneGeometry(spec, model)
    h, w = 32, 40
    cam = FisheyeCamera(model, geo.camera_geoms, h, w, 210.0)
    position = np.array([0.3, 0.0, 0.2225], np.float32)
    xpos, xmat = geo.geom_xpos, geo.geom_xmat
    dirs = cam.directions
    t, gid = jax.jit(cam.caster.distance)(xpos, xmat, position, dirs)
    angle = np.degrees(np.arccos(dirs[:, 0]))
    near_axis = angle < 5.0
    assert near_axis.sum() >= 4
    expected = (4.95 - position[0]) / dirs[near_axis, 0]
    np.testing.assert_allclose(np.asarray(t)[near_axis], expected, rtol=1e-5)
    wall_ids = set(np.asarray(gid)[near_axis].tolist())
    assert len(wall_ids) == 1
    wall = wall_ids.pop()
    assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, wall).startswith("wall")
    image = np.asarray(jax.jit(cam.render)(xpos, xmat, position, jnp.float32(0.0)))
    flat = image.reshape(-1, 3)[near_axis]
    light = (0.35 + 0.65 * dirs[near_axis, 0]) / (1 + (expected / 8.0) ** 2)
    np.testing.assert_allclose(flat, model.geom_rgba[wall, :3] * 255 * light[:, None], rtol=1e-4)
    # rays steeply down hit the floor plane at z = 0, where the floor shows two tile shades
    down = dirs[:, 2] < -0.9
    assert down.sum() >= 4
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert np.all(np.asarray(gid)[down] == floor)
    np.testing.assert_allclose(np.asarray(t)[down], position[2] / -dirs[down, 2], rtol=1e-5)
    big = np.asarray(jax.jit(FisheyeCamera(model, geo.camera_geoms, 64, 80, 210.0).render)(
        xpos, xmat, position, jnp.float32(0.0)))
    floor_pixels = big[-6:].reshape(-1, 3)
    ratio = floor_pixels[:, 0] / floor_pixels[:, 1]  # shading cancels, the tile factor does not
    assert np.all(np.isclose(ratio, ratio[0], rtol=1e-3))  # one floor colour ...
    assert big[-6:].std() > 5  # ... in light and dark tiles
