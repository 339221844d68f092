"""Shared test settings: CPU only, small images, few environments, few compilations."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Compiling dominates the suite. LLVM at -O1 compiles the programs about 20 % faster than the
# default -O2 with no slower execution here (measured on the learning test, session 4), and
# XLA:CPU's older loop emitters instead of its MLIR fusion emitters compile an env program
# about 40 % faster again and a training chunk about 18 %, with no slower execution (session
# 25, BENCHMARKS.md "The suite's XLA:CPU flags"). The subprocess tests that set their own
# XLA_FLAGS (test_sharding.py, test_multiprocess.py) write this flag into them too.
CHEAP_COMPILE = "--xla_cpu_use_fusion_emitters=false"
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true "
                      f"--xla_backend_optimization_level=1 {CHEAP_COMPILE}")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("EIRM_JAX_CACHE", "/tmp/eirm-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

SMALL = dict(image_height=12, image_width=16, num_range_rays=32)


@pytest.fixture(scope="session")
def small_overrides():
    return dict(SMALL)


# The files that take longest (BENCHMARKS.md, "The test suite on CPU") go first: with
# --dist loadfile each file runs on one worker, and a long file started last would keep the
# run going alone while the other worker idles.
LONGEST_FIRST = ("test_reproduce.py", "test_train.py", "test_multiprocess.py",
                 "test_multiscene.py", "test_seeds.py", "test_sharding.py", "test_notebooks.py",
                 "test_envs.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept within
