"""The JAX ray caster against C MuJoCo's mj_ray on every registered scene."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.raycast import CulledCaster, RayCaster


@pytest.mark.parametrize("scene", envs.registered())
def test_matches_mj_ray(scene):
    spec = envs.scene_spec(scene)
    model = mujoco.MjModel.from_xml_path(str(spec.xml_path()))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    geo = envs.scene.SceneGeometry(spec, model)
    caster = RayCaster(model, geo.camera_geoms)
    assert caster.all_upright  # the normals below take the yaw-only path (`_normal_upright`)
    rng = np.random.default_rng(0)
    n = 400
    x0, x1, y0, y1 = geo.bounds
    origins = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n),
                        rng.uniform(0.05, 1.8, n)], 1)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    def one_ray(o, d):
        return jax.tree.map(lambda x: x[0], caster.cast(data.geom_xpos, data.geom_xmat, o,
                                                         d[None]))

    hit = jax.jit(jax.vmap(one_ray))(origins.astype(np.float32), dirs.astype(np.float32))
    ref_d, ref_id, ref_n = [], [], []
    for o, d in zip(origins, dirs):
        gid = np.zeros(1, np.int32)
        nrm = np.zeros(3)
        ref_d.append(mujoco.mj_ray(model, data, o, d, None, 1, geo.robot_body, gid, nrm))
        ref_id.append(gid[0])
        ref_n.append(nrm.copy())
    ref_d, ref_id, ref_n = np.array(ref_d), np.array(ref_id), np.array(ref_n)
    ours = np.asarray(hit.distance)
    missed = ref_d < 0
    assert np.all(np.isinf(ours[missed]))
    assert (~missed).sum() > n // 2
    np.testing.assert_allclose(ours[~missed], ref_d[~missed], rtol=1e-4, atol=1e-4)
    same = np.asarray(hit.geom)[~missed] == ref_id[~missed]
    assert same.mean() > 0.99  # ties on shared faces may pick either geom
    cos = np.sum(np.asarray(hit.normal)[~missed][same] * ref_n[~missed][same], axis=1)
    assert np.all(cos > 0.999)


def test_tilted_geoms_take_the_general_path():
    """A tilted box, a tilted capsule and a free sphere: the general test against mj_ray."""
    model = mujoco.MjModel.from_xml_string("""
    <mujoco><worldbody>
      <geom type="box" pos="1 0 1" size="0.3 0.2 0.4" euler="0.4 0.3 0.2"/>
      <geom type="capsule" pos="-1 0 1" size="0.2 0.4" euler="0.8 0 0.1"/>
      <body pos="0 1.2 1"><freejoint/><geom type="sphere" size="0.3"/></body>
      <geom type="box" pos="0 -1.2 1" size="0.3 0.3 0.3" euler="0 0 0.7"/>
    </worldbody></mujoco>""")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    caster = RayCaster(model, range(model.ngeom))
    assert not caster.all_upright  # normals from the full geom frames
    assert sorted(up for _, up, _ in caster.groups) == [False, False, False, True]
    rng = np.random.default_rng(1)
    origin = np.zeros(3)
    targets = data.geom_xpos[rng.integers(0, 4, 300)] + rng.normal(scale=0.25, size=(300, 3))
    dirs = targets / np.linalg.norm(targets, axis=1, keepdims=True)
    t, _ = jax.jit(caster.distance)(data.geom_xpos, data.geom_xmat, origin, dirs.astype(np.float32))
    ref = np.array([mujoco.mj_ray(model, data, origin, d, None, 1, -1, np.zeros(1, np.int32))
                    for d in dirs])
    t = np.asarray(t)
    assert np.all(np.isinf(t[ref < 0])) and (ref >= 0).sum() > 150
    np.testing.assert_allclose(t[ref >= 0], ref[ref >= 0], rtol=1e-4, atol=1e-4)


def test_rejects_unsupported_geoms():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="cylinder" size="0.1 0.2"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="CYLINDER"):
        RayCaster(model, [0])


@pytest.mark.parametrize("scene", envs.registered())
def test_culled_camera_matches_mj_ray(scene):
    """The camera's culling caster (envs.raycast.CulledCaster) at 64 x 80 from random free
    poses at the mount height against C MuJoCo's mj_ray: >= 99.5 % of pixels hit the same geom
    (or both miss), and where the geom is the same the distance is within 1e-3 m."""
    from envs.camera import rotate_yaw

    env = envs.make(scene, image_height=64, image_width=80, camera_method="culled")
    cam, geo, model = env.camera, env.geometry, env.mj_model
    assert cam.culled is not None and cam.culled.culled_ids.size > 0
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    free = geo.free_points(0.47)
    if model.nmocap:  # the movers (capsules, culled in their own pool) anywhere, even in a crowd
        data.mocap_pos[:, :2] = free[rng.integers(0, len(free), model.nmocap)]
        data.mocap_pos[: model.nmocap // 2, :2] = data.mocap_pos[0, :2] + rng.uniform(
            -0.6, 0.6, (model.nmocap // 2, 2))
    mujoco.mj_forward(model, data)
    n = 12
    xy = free[rng.integers(0, len(free), n)]
    yaw = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    z = float(env.camera_offset[2])
    origins = np.concatenate([xy, np.full((n, 1), z)], 1).astype(np.float32)
    xpos, xmat = data.geom_xpos.astype(np.float32), data.geom_xmat.astype(np.float32)
    ours_t, ours_id = map(np.asarray, jax.jit(jax.vmap(
        lambda o, y: cam.culled.distance(xpos, xmat, o, y)))(origins, yaw))
    ref_t, ref_id = map(np.asarray, jax.jit(jax.vmap(lambda o, y: cam.caster.distance(
        xpos, xmat, o, rotate_yaw(jnp.asarray(cam.directions), y))))(origins, yaw))
    nray = cam.directions.shape[0]
    agree = []
    for k in range(n):
        dirs = np.asarray(rotate_yaw(jnp.asarray(cam.directions), yaw[k]), np.float64)
        gid = np.zeros(nray, np.int32)
        dist = np.zeros(nray)
        mujoco.mj_multiRay(model, data, origins[k].astype(np.float64), dirs.reshape(-1), None, 1,
                           geo.robot_body, gid, dist, None, nray, mujoco.mjMAXVAL)
        missed = gid < 0
        same = (ours_id[k] == gid) & ~missed
        # where the hit geom is the same, the distance is; a miss is a miss
        np.testing.assert_allclose(ours_t[k][same], dist[same], atol=1e-3)
        agree.append(same | (missed & np.isinf(ours_t[k])))
    assert np.mean(agree) >= 0.995, np.mean(agree)
    # against the brute-force reference path (which drops nothing): ties on shared faces and
    # the cells whose candidate lists overflowed are all that differ
    assert np.mean(ours_id == ref_id) >= 0.995
    same = ours_id == ref_id
    np.testing.assert_allclose(ours_t[same & np.isfinite(ref_t)], ref_t[same & np.isfinite(ref_t)],
                               atol=1e-3)
    # the rendered frames (the culled camera shades in its cell order and permutes the colours
    # back to pixels) against the reference camera's, pixel by pixel
    from envs.camera import FisheyeCamera

    reference = FisheyeCamera(model, cam.caster.geom_ids, cam.height, cam.width, cam.fov_deg)
    assert reference.culled is None

    def frames(camera):
        return np.asarray(jax.jit(jax.vmap(lambda o, y: camera.render(xpos, xmat, o, y)))(
            origins[:4], yaw[:4]))

    ours, theirs = frames(cam), frames(reference)
    assert ours.shape == theirs.shape == (4, cam.height, cam.width, 3)
    close = np.all(np.abs(ours - theirs) <= 0.5, axis=-1)
    assert np.mean(close) >= 0.995, np.mean(close)


def test_k_smallest_matches_a_sort_and_the_selection_is_checked():
    """`_k_smallest` (CulledCaster's selection="min_passes") against NumPy's sort: the k smallest
    of each row ascending, their columns, and inf (column 0) where a row has fewer finite."""
    from envs.raycast import INF, _k_smallest

    rng = np.random.default_rng(3)
    key = rng.uniform(0, 10, (7, 40)).astype(np.float32)
    key[rng.uniform(size=key.shape) < 0.5] = np.inf
    key[0, :] = np.inf  # nothing
    key[1, 3:] = np.inf  # three finite
    values, idx = map(np.asarray, jax.jit(lambda k: _k_smallest(k, 5))(jnp.asarray(key)))
    want = np.sort(key, axis=1)[:, :5]
    np.testing.assert_array_equal(values, want)
    finite = np.isfinite(want)
    np.testing.assert_array_equal(np.take_along_axis(key, idx, 1)[finite], want[finite])
    assert np.all(idx[~finite] == 0) and np.isinf(INF)
    assert len(set(idx[2][finite[2]])) == finite[2].sum()  # each column taken once
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="box" size="0.1 0.1 0.1"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="selection='sort' is invalid; allowed: top_k, min_passes"):
        CulledCaster(model, [0], np.asarray([[1.0, 0.0, 0.0]], np.float32), 0.3,
                     selection="sort")


def test_culled_capsule_pool_matches_the_reference_in_a_crowd():
    """`CulledCaster(capsule_candidates=2)` (the pedestrians culled per cell, off by default)
    against the brute-force caster in the canteen with its movers crowded together: the same
    geom on >= 99.5 % of rays and the same distance there; a negative count is refused."""
    from envs.camera import rotate_yaw

    env = envs.make("canteen", image_height=64, image_width=80, camera_method="culled")
    cam, model = env.camera, env.mj_model
    pooled = CulledCaster(model, cam.caster.geom_ids, cam.directions,
                          float(env.camera_offset[2]), capsule_candidates=2)
    assert pooled.capsule_ids.size == 7 and cam.culled.capsule_ids.size == 0
    data = mujoco.MjData(model)
    rng = np.random.default_rng(5)
    free = env.geometry.free_points(0.47)
    centre = free[rng.integers(0, len(free))]
    data.mocap_pos[:, :2] = centre + rng.uniform(-0.8, 0.8, (model.nmocap, 2))
    mujoco.mj_forward(model, data)
    xy = centre + rng.uniform(-1.5, 1.5, (6, 2))
    origins = np.concatenate([xy, np.full((6, 1), float(env.camera_offset[2]))], 1)
    origins = origins.astype(np.float32)
    yaw = np.arctan2(centre[1] - xy[:, 1], centre[0] - xy[:, 0]).astype(np.float32)  # facing it
    xpos, xmat = data.geom_xpos.astype(np.float32), data.geom_xmat.astype(np.float32)
    t, g = map(np.asarray, jax.jit(jax.vmap(lambda o, y: pooled.distance(xpos, xmat, o, y)))(
        origins, yaw))
    rt, rg = map(np.asarray, jax.jit(jax.vmap(lambda o, y: cam.caster.distance(
        xpos, xmat, o, rotate_yaw(jnp.asarray(cam.directions), y))))(origins, yaw))
    capsules = np.isin(rg, pooled.capsule_ids)
    assert capsules.mean() > 0.05  # the crowd is in view
    assert np.mean(g == rg) >= 0.995
    same = (g == rg) & np.isfinite(rt)
    np.testing.assert_allclose(t[same], rt[same], atol=1e-3)
    with pytest.raises(ValueError, match="capsule_candidates=-1"):
        CulledCaster(model, cam.caster.geom_ids, cam.directions, 0.3, capsule_candidates=-1)
