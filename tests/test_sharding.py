"""Data-parallel sharding on 8 simulated CPU devices (issue 5): one chunk on 8 devices gives the
metrics of one device for the same global batch and seed, and checkpoints move between device
counts. Runs in a subprocess, since the device count is fixed when JAX starts."""

import os
import pathlib
import subprocess
import sys
import textwrap

REPO = pathlib.Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    assert len(jax.devices()) == 8, jax.devices()
    from eirm_jax.checkpoint import Checkpointer
    from eirm_jax.config import TrainConfig, resolve
    from eirm_jax.trainer import build
    from eirm_jax.trainer import Trainer

    cfg, _ = resolve(TrainConfig(
        scene="office", algo="eirm", noise="high", image_height=8, image_width=10, num_envs=8,
        iterations_per_chunk=4, updates_per_iteration=2, warmup_steps=8, buffer_size=400,
        virtual_buffer_size=160, batch_size=32, model_batch_size=16, rollout_batch=16,
        latent_size=16, hidden_sizes=(32, 32), model_hidden=(32, 32), channels=(4, 4, 4),
        real_ratio=0.5, total_steps=64, out="unused"), "cpu")  # virtual batches sharded too
    trainer = Trainer(cfg)
    results, states = {}, {}
    for n in (8, 1):
        init, chunk, keys, mesh = build(trainer, (0,), n)
        state = init(keys)
        state, metrics = chunk(state)
        assert len(state.env.reward.sharding.device_set) == n
        assert len(state.params.log_alpha.sharding.device_set) == n  # replicated everywhere
        results[n] = {k: np.asarray(v).tolist() for k, v in jax.device_get(metrics).items()}
        states[n] = (state, init, chunk, keys)
    worst = {}
    for k in results[8]:
        a, b = np.asarray(results[8][k]), np.asarray(results[1][k])
        worst[k] = float(np.max(np.abs(a - b) / (np.abs(b) + 1e-3)))
    # checkpoints: 8 -> 1 and 1 -> 8
    moved = {}
    for src, dst in ((8, 1), (1, 8)):
        ck = Checkpointer(sys.argv[1] + f"/from{src}")
        ck.save(1, states[src][0], {"chunk": 1})
        _, init, chunk, keys = states[dst]
        restored, _ = ck.restore(1, init(keys))
        same = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                   zip(jax.tree.leaves(states[src][0]), jax.tree.leaves(restored)))
        devices = len(restored.env.reward.sharding.device_set)
        _, m = chunk(restored)  # and it trains on
        finite = bool(np.isfinite(np.asarray(m["loss/critic"])).all())
        moved[f"{src}->{dst}"] = [same, devices, finite]
    print(json.dumps({"worst": worst, "moved": moved}))
""")


def test_eight_devices_match_one_and_checkpoints_move(tmp_path):
    # one chunk of a tiny program runs: compiling dominates, so XLA's backend optimises little
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=8 "
           "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], capture_output=True,
                         text=True, env=env, cwd=str(REPO), timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    import json

    res = json.loads(out.stdout.strip().splitlines()[-1])
    bad = {k: v for k, v in res["worst"].items() if v > 1e-3}
    assert not bad, bad
    assert res["moved"]["8->1"] == [True, 1, True]
    assert res["moved"]["1->8"] == [True, 8, True]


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
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", CAMERA_SCRIPT], capture_output=True, text=True,
                         env=env, cwd=str(REPO), timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    import json

    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["same"] and res["devices"] == 2 and res["std"] > 10, res
    assert res["inside"] == [[True, 2]], res  # one kernel, inside shard_map, 2 frames a device
    assert res["outside"] == [[False, 4]], res
