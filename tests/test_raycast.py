"""The JAX ray caster against C MuJoCo's mj_ray on every registered scene."""

import jax
import mujoco
import numpy as np
import pytest

import envs
from envs.raycast import RayCaster


@pytest.mark.parametrize("scene", envs.registered())
def test_matches_mj_ray(scene):
    spec = envs.scene_spec(scene)
    model = mujoco.MjModel.from_xml_path(str(spec.xml_path()))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    geo = envs.scene.SceneGeometry(spec, model)
    caster = RayCaster(model, geo.camera_geoms)
    rng = np.random.default_rng(0)
    n = 400
    x0, x1, y0, y1 = geo.bounds
    origins = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(0.05, 1.8, n)], 1)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    one_ray = lambda o, d: jax.tree.map(lambda x: x[0], caster.cast(
        data.geom_xpos, data.geom_xmat, o, d[None]))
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
