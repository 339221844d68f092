import os, sys, time
os.environ["JAX_PLATFORMS"] = "cpu"
import jax, jax.numpy as jnp
import envs
scene = sys.argv[1] if len(sys.argv) > 1 else "office"
env = envs.make(scene, noise="high", max_steps=3, image_height=12, image_width=16, num_range_rays=32)
w = envs.AutoReset(env)
B = 4
keys = jax.random.split(jax.random.PRNGKey(0), B)
reg = jnp.broadcast_to(jnp.asarray(env.default_regime, jnp.int32), (B,))
reset = jax.jit(jax.vmap(w.reset)); step = jax.jit(jax.vmap(w.step))
t = time.time(); lr = reset.lower(keys, reg); tl = time.time() - t
t = time.time(); cr = lr.compile(); tr = time.time() - t
s = cr(keys, reg)
a = jnp.zeros((B, 2))
t = time.time(); ls = step.lower(s, a, reg); tl2 = time.time() - t
t = time.time(); cs = ls.compile(); ts = time.time() - t
s2 = cs(s, a, reg); jax.block_until_ready(s2)
t = time.time()
for _ in range(50): s2 = cs(s2, a, reg)
jax.block_until_ready(s2); te = (time.time() - t) / 50
print(f"FLAGS={os.environ.get('XLA_FLAGS','')!r} reset lower {tl:.1f} compile {tr:.1f} | step lower {tl2:.1f} compile {ts:.1f} run {te*1e3:.1f} ms", flush=True)
