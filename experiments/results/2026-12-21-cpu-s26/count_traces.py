import os, sys, time
os.environ["JAX_PLATFORMS"] = "cpu"
import jax
from eirm_jax.config import TrainConfig, resolve
from eirm_jax.trainer import build, Trainer
CONFIG = dict(scene="office", algo="eirm", noise="normal", inject="off", image_height=8,
              image_width=10, num_envs=4, iterations_per_chunk=6, updates_per_iteration=2,
              warmup_steps=8, buffer_size=200, batch_size=16, model_batch_size=8,
              rollout_batch=8, latent_size=8, hidden_sizes=(16,), model_hidden=(16,),
              channels=(4, 4, 4), total_steps=24, out="unused")
cfg, _ = resolve(TrainConfig(**CONFIG), "cpu")
n = [0]
orig = Trainer._update
def counted(self, *a, **k):
    n[0] += 1
    return orig(self, *a, **k)
Trainer._update = counted
tr = Trainer(cfg)
init, chunk, keys, _ = build(tr, (0,), 1)
st = jax.eval_shape(init, keys)
ts = []
for _ in range(3):
    t = time.time(); chunk.trace(st); ts.append(time.time() - t); chunk = jax.jit(tr.chunk)
print("update traces", n[0], "chunk trace s", [round(x, 1) for x in ts])
