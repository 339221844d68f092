import os, subprocess, sys, time
sys.path.insert(0, "/work/main")
from tests.test_sharding import CAMERA_SCRIPT
for flags in sys.argv[1:]:
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2 " + flags,
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": "/work/main"}
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CAMERA_SCRIPT], capture_output=True, text=True, env=env, cwd="/work/main")
    print(f"{time.perf_counter() - t:6.1f} s rc {out.returncode} [{flags}] {out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr[-500:]}", flush=True)
