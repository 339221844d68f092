"""The fused Pallas camera (envs.fused_camera) against C MuJoCo's mj_ray and the reference camera
on every registered scene. On the CPU the kernel runs through Pallas's interpreter; on a CUDA GPU
(`pytest tests/test_fused_camera.py` there) the same test checks the compiled Triton kernel."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import noise
from envs.camera import BACKGROUND, FLOOR_TILE, FisheyeCamera, rotate_yaw
from envs.fused_camera import FusedCamera


def _poses(env, n, seed):
    """A data with the movers anywhere (two of them crowded together) and n random free camera
    poses at the mount height."""
    model, geo = env.mj_model, env.geometry
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    free = geo.free_points(0.47)
    if model.nmocap:
        data.mocap_pos[:, :2] = free[rng.integers(0, len(free), model.nmocap)]
        data.mocap_pos[1:2, :2] = data.mocap_pos[0, :2] + rng.uniform(-0.5, 0.5, 2)
    mujoco.mj_forward(model, data)
    xy = free[rng.integers(0, len(free), n)]
    yaw = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    origins = np.concatenate([xy, np.full((n, 1), float(env.camera_offset[2]))], 1)
    return data, origins.astype(np.float32), yaw


@pytest.mark.parametrize("scene", envs.registered())
def test_fused_camera_matches_mj_ray_and_the_reference(scene):
    """Per pixel: the same hit geom as mj_ray on >= 99.5 % of pixels (or both miss), the
    distance within 1e-3 m where it is the same; the colours within 0.5 of the reference
    camera's (RayCaster + FisheyeCamera._shade) on >= 99.5 % of pixels; on the maze, the
    colours `render` writes are `cast`'s."""
    env = envs.make(scene, image_height=48, image_width=64, camera_method="fused")
    assert env.camera.method == "fused" and env.camera.fused is not None
    assert env.camera.culled is None
    # blocks of 256 pixels (the GPU's default; the CPU's, 4,096, would make one block of this
    # small image, which culls nothing): twelve wedges of at most 30 degrees
    model = env.mj_model
    cam = FisheyeCamera(model, env.camera.caster.geom_ids, 48, 64, env.camera.fov_deg,
                        method="fused", fused_block=256)
    data, origins, yaw = _poses(env, 4, seed=7)
    xpos, xmat = data.geom_xpos.astype(np.float32), data.geom_xmat.astype(np.float32)
    rgb, t, geom = map(np.asarray, jax.jit(jax.vmap(
        lambda o, y: cam.fused.cast(xpos, xmat, o, y)))(origins, yaw))
    frames = rgb.reshape(4, cam.height, cam.width, 3)
    if scene == "maze":  # render (the kernel writing colours alone) is cast's colours; the
        # kernel's code is the same on every scene, so one scene (the cheapest) checks it
        rendered = np.asarray(jax.jit(jax.vmap(lambda o, y: cam.render(xpos, xmat, o, y)))(
            origins, yaw))
        np.testing.assert_array_equal(rendered, frames)
    reference = FisheyeCamera(model, cam.caster.geom_ids, cam.height, cam.width, cam.fov_deg)
    ref = np.asarray(jax.jit(jax.vmap(lambda o, y: reference.render(xpos, xmat, o, y)))(
        origins, yaw))
    assert ref.shape == (4, cam.height, cam.width, 3)
    nray = cam.directions.shape[0]
    agree = []
    for k in range(len(origins)):
        dirs = np.asarray(rotate_yaw(cam.directions, yaw[k]), np.float64)
        gid = np.zeros(nray, np.int32)
        dist = np.zeros(nray)
        mujoco.mj_multiRay(model, data, origins[k].astype(np.float64), dirs.reshape(-1), None,
                           1, env.geometry.robot_body, gid, dist, None, nray, mujoco.mjMAXVAL)
        missed = gid < 0
        same = (geom[k] == gid) & ~missed
        np.testing.assert_allclose(t[k][same], dist[same], atol=1e-3)
        agree.append(same | (missed & np.isinf(t[k])))
    assert np.mean(agree) >= 0.995, np.mean(agree)
    close = np.all(np.abs(frames - ref) <= 0.5, axis=-1)
    assert np.mean(close) >= 0.995, np.mean(close)
    assert frames.std() > 10  # not a blank frame: walls, furniture and the floor's tiles
    # the culling culls: a block tests fewer than half of the geoms, on average
    assert cam.fused.cull
    mask = np.asarray(cam.fused.cull_mask(xpos, xmat, origins[0], yaw[0])).view(np.uint32)
    tested = sum(bin(int(w)).count("1") for w in mask) / (mask.size / cam.fused.mask_words)
    assert tested < 0.5 * len(cam.fused._culled), (tested, len(cam.fused._culled))


def test_fused_camera_block_sizes_agree_and_bad_input_is_refused():
    """Every block size, with and without the culling, renders the same frame (the padding of
    the last block is cut off), and the same uint8 frame with the pixel noise added in the
    kernel; an unknown block size, an unknown method, a negative noise std and a tilted geom
    are refused by name."""
    env = envs.make("maze", image_height=20, image_width=24, camera_method="reference")
    model, cam = env.mj_model, env.camera
    data, origins, yaw = _poses(env, 2, seed=3)
    xpos, xmat = data.geom_xpos.astype(np.float32), data.geom_xmat.astype(np.float32)
    out, quantised = [], []
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    # 480 pixels: one partial block of 512, eight blocks of 64 less 32
    for block, cull in ((64, True), (512, True), (64, False)):
        fused = FusedCamera(model, cam.caster.geom_ids, cam.directions, cam.colours, BACKGROUND,
                            FLOOR_TILE, block=block, cull=cull)
        out.append(np.asarray(jax.jit(jax.vmap(lambda o, y: fused.render(xpos, xmat, o, y)))(
            origins, yaw)))
        quantised.append(np.asarray(jax.jit(jax.vmap(
            lambda o, y, k: fused.render_uint8(xpos, xmat, o, y, k, 3.0)))(origins, yaw, keys)))
    assert out[0].shape == (2, 480, 3)
    for other in out[1:]:
        np.testing.assert_allclose(out[0], other, atol=1e-3)
    # the kernel's noise is add_pixel_noise's, pixel for pixel, in every block layout
    want = np.stack([np.asarray(noise.add_pixel_noise(k, jnp.asarray(f), 3.0))
                     for k, f in zip(keys, out[0])]).astype(np.int16)
    for got in quantised:
        assert got.dtype == np.uint8 and got.shape == (2, 480, 3)
        diff = np.abs(got.astype(np.int16) - want)
        assert diff.max() <= 1 and np.mean(diff == 0) >= 0.99
    assert np.abs(quantised[0].astype(np.int16) - np.round(out[0])).std() > 1.5  # noisy
    with pytest.raises(ValueError, match="noise_std=-1.0 is invalid; allowed: >= 0"):
        fused.render_uint8(xpos, xmat, origins[0], yaw[0], keys[0], -1.0)
    with pytest.raises(ValueError, match="block=100 is invalid; allowed: 64, 128"):
        FusedCamera(model, cam.caster.geom_ids, cam.directions, cam.colours, BACKGROUND,
                    FLOOR_TILE, block=100)
    with pytest.raises(ValueError, match="method='raster' is invalid; allowed: reference, "
                                         "culled, fused"):
        FisheyeCamera(model, cam.caster.geom_ids, 8, 8, 210.0, method="raster")
    with pytest.raises(ValueError, match="method='culled' needs mount_height"):
        FisheyeCamera(model, cam.caster.geom_ids, 8, 8, 210.0, method="culled")
    tilted = mujoco.MjModel.from_xml_string("""
    <mujoco><worldbody>
      <geom type="plane" size="0 0 1"/>
      <geom name="leaning" type="box" pos="1 0 1" size="0.3 0.2 0.4" euler="0.4 0 0"/>
    </worldbody></mujoco>""")
    with pytest.raises(ValueError, match="geom 'leaning' can tilt"):
        FusedCamera(tilted, [0, 1], cam.directions, np.zeros((2, 3), np.float32), BACKGROUND,
                    FLOOR_TILE)


def test_env_observations_with_the_fused_camera():
    """An env built with camera_method="fused" (its default block on this backend) observes
    what the reference camera's env observes: the same uint8 stacks after reset and a step, the
    pixel noise included, but for rounding at a quantisation boundary."""
    images = {}
    for method in ("fused", "reference"):
        env = envs.AutoReset(envs.make("canteen", image_height=16, image_width=20,
                                       camera_method=method))

        @jax.jit
        def reset_and_step(keys, action):  # one compilation a method
            return jax.vmap(env.step)(jax.vmap(env.reset)(keys), action)

        state = reset_and_step(jax.random.split(jax.random.PRNGKey(0), 4),
                               np.full((4, 2), 0.5, np.float32))
        images[method] = np.asarray(state.obs["image"]).astype(np.int16)
    assert images["fused"].shape == (4, 3, 16, 20, 3)
    diff = np.abs(images["fused"] - images["reference"])
    assert diff.max() <= 1 and np.mean(diff == 0) >= 0.99
    assert images["fused"].std() > 10


@pytest.mark.parametrize("scene", envs.registered())
def test_fused_kernel_lowers_to_triton_for_cuda(scene, monkeypatch):
    """The kernel as a CUDA GPU compiles it (Pallas's Triton lowering), lowered here on the CPU
    through jax.export for the "cuda" platform: every op of every geom test, the culling's
    branches and the shading must have a Triton lowering (session 9's first GPU call failed at
    a division that the interpreter accepts). Compiling the Triton IR to PTX is left to the GPU;
    `gpu_calls.sh fused` runs this file's other tests there, compiled."""
    from jax import export

    env = envs.make(scene, image_height=16, image_width=20, camera_method="reference")
    cam = env.camera
    data, origins, yaw = _poses(env, 2, seed=1)
    xpos, xmat = data.geom_xpos.astype(np.float32), data.geom_xmat.astype(np.float32)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    key = jax.random.PRNGKey(0)
    for cull, out, seeds in ((True, "hits", False), (False, "colours", False),
                             (True, "colours", True), (True, "uint8", False)):
        fused = FusedCamera(env.mj_model, cam.caster.geom_ids, cam.directions, cam.colours,
                            BACKGROUND, FLOOR_TILE, block=64, cull=cull, interpret=False)
        fn = {"hits": fused.cast, "colours": fused.render,  # the last: in-kernel pixel noise
              "uint8": lambda *a: fused.render_uint8(*a, key, 3.0)}[out]
        batched = jax.vmap(lambda o, y: fn(xpos, xmat, o, y))
        args = (origins, yaw)
        if seeds:  # vmapped seeds around vmapped envs, as training with --seeds runs it
            batched, args = jax.vmap(batched), (np.stack([origins] * 3), np.stack([yaw] * 3))
        exported = export.export(
            jax.jit(batched), platforms=["cuda"],
            disabled_checks=[export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(
            *args)
        module = exported.mlir_module()
        assert "__gpu$xla.gpu.triton" in module and 'name = "fused_fisheye"' in module
