"""Integrity-monitor speed: `monitor` latency at batch 1, throughput at batch 4096, and one
ensemble train step at batch 64 x N = 5, with the training system's sizes (state 8, latent 256,
action 2, members 200-200-200).

    python experiments/bench_integrity.py [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from eirm_jax import integrity as im  # noqa: E402
from eirm_jax.world_model import EnsembleWorldModel, WorldModelBatch, WorldModelConfig  # noqa: E402

S, L, A = 8, 256, 2


def median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench(repeats=200, large_batch=4096, large_repeats=50) -> dict:
    """{"device", "monitor_batch1", f"monitor_batch{large_batch}", "model_train_step_64x5"}:
    each a {"seconds", "per_second"} median of `repeats` calls (`large_repeats` at the large
    batch); the train step's batch is the model config's (64 per member, 5 members)."""
    model = EnsembleWorldModel(S, L, A, WorldModelConfig())
    ts = model.init_train_state(jax.random.PRNGKey(0))
    bias = im.bias_variance(np.full(2, -2.0), np.full(2, 2.0))
    rows = {"device": jax.devices()[0].device_kind}
    for batch in (1, large_batch):
        shape = () if batch == 1 else (batch,)
        s = jnp.asarray(np.random.default_rng(0).normal(size=shape + (S,)), jnp.float32)
        z = jnp.zeros(shape + (L,))
        a = jnp.zeros(shape + (A,))
        def call():
            return im.monitor(model, ts.params, s, z, a, bias_var=bias, alert_limit=0.5)

        jax.block_until_ready(call())
        t = median_time(call, repeats if batch == 1 else large_repeats)
        rows[f"monitor_batch{batch}"] = {"seconds": t, "per_second": batch / t}
    n, b = model.config.ensemble_size, model.config.batch_size
    rng = np.random.default_rng(1)
    batch = WorldModelBatch(
        state=jnp.asarray(rng.normal(size=(n, b, S)), jnp.float32),
        latent=jnp.asarray(rng.normal(size=(n, b, L)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (n, b, A)), jnp.float32),
        delta=jnp.asarray(rng.normal(size=(n, b, S)), jnp.float32),
        cost=jnp.zeros((n, b)), termination=jnp.zeros((n, b)), mask=jnp.ones((n, b)))
    step = jax.jit(model.train_step)
    out = step(ts, batch)
    jax.block_until_ready(out)
    state = {"ts": out[0]}

    def one():
        state["ts"], m = step(state["ts"], batch)
        return m["model/loss"]

    t = median_time(one, repeats)
    rows[f"model_train_step_{b}x{n}"] = {"seconds": t, "per_second": 1 / t}
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", default=None)
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args(argv)
    rows = bench(args.repeats)
    rows.pop("device")
    device = jax.devices()[0].device_kind
    print(f"device: {device}")
    print("| measurement | time | rate |\n|---|---|---|")
    print(f"| monitor, batch 1 (latency) | {rows['monitor_batch1']['seconds'] * 1e6:.0f} us | "
          f"{rows['monitor_batch1']['per_second']:,.0f} calls/s |")
    print(f"| monitor, batch 4096 | {rows['monitor_batch4096']['seconds'] * 1e3:.2f} ms | "
          f"{rows['monitor_batch4096']['per_second']:,.0f} samples/s |")
    print(f"| ensemble train step, 64 x 5 | {rows['model_train_step_64x5']['seconds'] * 1e3:.2f} ms"
          f" | {rows['model_train_step_64x5']['per_second']:,.0f} steps/s |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device, **rows}, f, indent=1)


if __name__ == "__main__":
    main()
