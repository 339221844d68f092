"""Session 28: tests/test_sharding.py's subprocess script timed under each XLA_FLAGS argument
(`python shard_probe.py FLAGS...`, from anywhere)."""
import os
import pathlib
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO))
from tests.test_sharding import CAMERA_SCRIPT  # noqa: E402

for flags in sys.argv[1:]:
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2 " + flags,
           "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CAMERA_SCRIPT], capture_output=True, text=True,
                         env=env, cwd=str(REPO))
    last = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr[-500:]
    print(f"{time.perf_counter() - t:6.1f} s rc {out.returncode} [{flags}] {last}", flush=True)
