"""The JAX ray caster against C MuJoCo's mj_ray on every registered scene."""

import jax
import jax.numpy as jnp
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
    hit = jax.jit(caster.cast)(data.geom_xpos, data.geom_xmat, origins.astype(np.float32),
                               dirs.astype(np.float32))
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


def test_rejects_unsupported_geoms():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="cylinder" size="0.1 0.2"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="CYLINDER"):
        RayCaster(model, [0])
