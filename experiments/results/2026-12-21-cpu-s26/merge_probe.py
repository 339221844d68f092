import os, sys, time
os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=true --xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"
import jax, jax.numpy as jnp, numpy as np
import envs
scene, mode = sys.argv[1], sys.argv[2]
env = envs.make(scene, noise="high", max_steps=3, image_height=12, image_width=16, num_range_rays=32)
w = envs.AutoReset(env)
B, T = 4, 5
keys = jax.random.split(jax.random.PRNGKey(0), B)
reg = jnp.broadcast_to(jnp.asarray(env.default_regime, jnp.int32), (B,))
acts = jnp.zeros((T, B, 2), jnp.float32)
t0 = time.time()
if mode == "apart":
    r = jax.jit(jax.vmap(w.reset)); s = jax.jit(jax.vmap(w.step))
    st = r(keys, reg); jax.block_until_ready(st); t1 = time.time()
    for a in acts: st = s(st, a, reg)
    jax.block_until_ready(st)
else:
    @jax.jit
    def run(keys, acts, reg):
        st = jax.vmap(w.reset)(keys, reg)
        def body(st, a):
            n = jax.vmap(w.step)(st, a, reg); return n, n
        return st, jax.lax.scan(body, st, acts)[1]
    out = run(keys, acts, reg); jax.block_until_ready(out); t1 = time.time()
print(f"{scene} {mode}: total {time.time()-t0:.1f} s")
