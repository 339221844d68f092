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
        moved[f"{src}->{dst}"] = [same, devices, bool(np.isfinite(np.asarray(m["loss/critic"])).all())]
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
