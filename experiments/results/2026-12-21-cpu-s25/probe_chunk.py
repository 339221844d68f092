import os, sys, time, collections, re
os.environ["JAX_PLATFORMS"] = "cpu"
import jax, jax.numpy as jnp, numpy as np
from eirm_jax.config import TrainConfig, resolve
from eirm_jax.trainer import build, Trainer
CONFIG = dict(scene="office", algo=sys.argv[1] if len(sys.argv) > 1 else "eirm", noise="normal", inject="off", image_height=8,
              image_width=10, num_envs=4, iterations_per_chunk=6, updates_per_iteration=2,
              warmup_steps=8, buffer_size=200, batch_size=16, model_batch_size=8,
              rollout_batch=8, latent_size=8, hidden_sizes=(16,), model_hidden=(16,),
              channels=(4, 4, 4), total_steps=24, out="unused")
cfg, _ = resolve(TrainConfig(**CONFIG), "cpu")
tr = Trainer(cfg)
init, chunk, keys, _ = build(tr, (0,), 1)
t = time.time(); st = init(keys); jax.block_until_ready(st); print(f"init (trace+compile+run) {time.time()-t:.1f}")
t = time.time(); lo = chunk.lower(st); print(f"chunk trace+lower {time.time()-t:.1f}")
txt = lo.as_text()
ops = collections.Counter(re.findall(r"= (stablehlo\.[a-z_]+)", txt))
print("lines", txt.count("\n"), "ops", sum(ops.values()), ops.most_common(12))
opts = [dict(), dict(xla_cpu_use_fusion_emitters=False), dict(xla_backend_optimization_level=0, xla_cpu_use_fusion_emitters=False),
        dict(xla_llvm_disable_expensive_passes=True, xla_cpu_use_fusion_emitters=False)]
for o in opts[int(sys.argv[2]) if len(sys.argv) > 2 else 0:]:
    t = time.time(); c = lo.compile(compiler_options=o); tc = time.time() - t
    s2, m = c(jax.tree.map(jnp.copy, st)); jax.block_until_ready(s2)
    t = time.time(); s3, m = c(s2); jax.block_until_ready(s3); te = time.time() - t
    print(f"{o} compile {tc:.1f} run {te:.2f}", flush=True)
