"""Sharding on 2 simulated CPU devices, in a subprocess (the device count is fixed when JAX
starts): the fused camera's Pallas kernel renders each device's own frames. (That a sharded run
computes what an unsharded one computes, and that a checkpoint moves from 8 devices to one and
trains on, is tests/test_multiprocess.py's: 2 processes x 4 devices against 1 x 1, for eirm.)"""

import os
import pathlib
import subprocess
import sys
import textwrap

REPO = pathlib.Path(__file__).resolve().parent.parent

CAMERA_SCRIPT = textwrap.dedent('''
import json
import jax, jax.extend, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import envs
from eirm_jax.trainer import _in_mesh
assert len(jax.devices()) == 2, jax.devices()
mesh = Mesh(np.array(jax.devices()), ("data",))
# the maze: the fewest geoms, so the cheapest interpreted kernel on CPU (the scene does
# not matter here; tests/test_fused_camera.py checks every scene)
env = envs.make("maze", image_height=8, image_width=10, camera_method="fused")
data = jax.jit(env.reset)(jax.random.PRNGKey(0)).data
rng = np.random.default_rng(0)
pts = env.start_points[rng.integers(len(env.start_points), size=4)]
pos = jnp.asarray(np.column_stack([pts, np.full(4, 0.3)]), jnp.float32)
yaw = jnp.asarray(rng.uniform(-np.pi, np.pi, 4), jnp.float32)
keys = jax.random.split(jax.random.PRNGKey(1), 4)
def frames(pos, yaw, keys):
    observe = lambda p, y, k: env.camera.observe(data.geom_xpos, data.geom_xmat, p, y, k, 3.0)
    return jax.vmap(observe)(pos, yaw, keys)
one = np.asarray(jax.jit(frames)(pos, yaw, keys))
sh = NamedSharding(mesh, P("data"))
out = jax.jit(_in_mesh(frames, mesh), in_shardings=(sh, sh, sh), out_shardings=sh)(
    *(jax.device_put(x, sh) for x in (pos, yaw, keys)))
def kernels(jaxpr, in_shard=False):
    """(inside a shard_map?, leading dim of the first output) of every pallas_call."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "pallas_call":
            yield in_shard, eqn.outvars[0].aval.shape[0]
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from kernels(sub, in_shard or eqn.primitive.name == "shard_map")
inside = list(kernels(jax.make_jaxpr(_in_mesh(frames, mesh))(pos, yaw, keys).jaxpr))
outside = list(kernels(jax.make_jaxpr(frames)(pos, yaw, keys).jaxpr))
print(json.dumps({"same": bool(np.array_equal(one, np.asarray(out))),
                  "devices": len(out.sharding.device_set), "std": float(one.std()),
                  "inside": inside, "outside": outside}))
''')


def test_fused_camera_renders_each_devices_own_frames():
    """On 2 simulated CPU devices, traced in the mesh as `build` traces a multi-device program,
    the fused camera's kernel runs under `shard_map` on each device's 2 of the 4 frames (not on
    all 4 everywhere, as jit's partitioner would run a Pallas call it cannot split), and the
    frames equal the one-device program's; outside a mesh the kernel sees all 4 frames."""
    # XLA's backend optimisation off, as for the other subprocess tests: 4 tiny frames run as
    # fast, and the process took 35 s here against 54-60 s at the default -O2 (session 28)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2 "
                              "--xla_backend_optimization_level=0 "
                              "--xla_cpu_use_fusion_emitters=false",  # (conftest.py says why)
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", CAMERA_SCRIPT], capture_output=True, text=True,
                         env=env, cwd=str(REPO), timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    import json

    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["same"] and res["devices"] == 2 and res["std"] > 10, res
    assert res["inside"] == [[True, 2]], res  # one kernel, inside shard_map, 2 frames a device
    assert res["outside"] == [[False, 4]], res
