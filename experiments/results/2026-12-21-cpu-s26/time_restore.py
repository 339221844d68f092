import os, sys, time, shutil, tempfile
os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=true --xla_backend_optimization_level=1 --xla_cpu_use_fusion_emitters=false"
import jax
jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp())
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
t0 = time.time()
import envs
from envs.scene import SceneSpec, xml_dir
d = tempfile.mkdtemp(); shutil.copy(xml_dir() / "ugv.xml", d + "/ugv.xml"); shutil.copy(sys.argv[2] + "/tests/assets/open.xml", d + "/open.xml")
envs.register(SceneSpec(name="open", xml=d + "/open.xml", description="open", alert_limit=0.5, min_start_goal_distance=1.0), overwrite=True)
from eirm_jax.evaluate import load_run_config, restore_run
run = sys.argv[1]
config = load_run_config(run)
t = time.time()
trainer, state, number, meta = restore_run(run, config)
jax.block_until_ready(state.params)
print(f"restore_run {time.time()-t:.1f} s (checkpoint {number})", flush=True)
