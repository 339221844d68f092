"""Training throughput: env steps/s and gradient updates/s of one jitted chunk, per algorithm and
number of environments, plus the per-step latency of acting (policy + monitor + shield) at batch 1.

    python experiments/bench_train.py --algos eirm,sac --num-envs 16,64,256 [--json out.json]

Paper-scale settings (128 x 160 images, Table II-III networks and batch sizes) with one
actor-critic update per env step (updates_per_iteration = num_envs). Learning runs from the first
iteration (warmup 0) so every timed iteration does its full work. Compile time is reported apart.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from eirm_jax.config import CONV_IMPLS, SEED_CONVS, TrainConfig, resolve  # noqa: E402
from eirm_jax.errors import names_type  # noqa: E402
from eirm_jax.trainer import Trainer  # noqa: E402


def _flops(cost):
    """The "flops" entry of a cost analysis (a dict, a list of one, or None), or None."""
    cost = cost[0] if isinstance(cost, (list, tuple)) and cost else cost
    value = cost.get("flops") if isinstance(cost, dict) else None
    return float(value) if value is not None and value >= 0 else None


def update_flops(trainer):
    """Arithmetic of one actor-critic update (`Trainer._update`: batch sampling, augmentation,
    target, critic and encoder gradients, actor, temperature, EMA), in floating-point operations:
    XLA's cost analysis of the lowered program, every op counted once (no execution; the count
    is the program's, whatever the backend). jax 0.11's CUDA backend answers None for a lowered
    program (session 14), so there the program is lowered for the host's CPU backend instead.
    Not the compiled program's analysis: on the H100 it left out the cuDNN convolutions (9.6
    GFLOP an update against the lowered count's ~340, and 4.2 for the same update with 3 seeds
    vmapped). None where no count can be had (the row then goes without it)."""
    import jax.numpy as jnp

    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)

    def count():
        return _flops(jax.jit(trainer._update).lower(state, key).cost_analysis())

    flops = count()
    if flops is None and jax.default_backend() != "cpu":
        try:
            cpu = jax.devices("cpu")[0]
        except RuntimeError:  # no CPU backend in this process (JAX_PLATFORMS=cuda)
            return None
        try:  # not run on a GPU yet: a failure costs the count, never the timed row
            with jax.default_device(cpu):
                flops = count()
        except Exception as e:  # noqa: BLE001
            print(f"update_flops: no FLOP count from the CPU lowering ({type(e).__name__}: "
                  f"{e}); the row goes without it", file=sys.stderr)
            return None
    return flops


def bench(algo, num_envs, iterations, chunks, height, width, scene, utd, devices=None,
          encoder_dtype="float32", batch_size=None, seeds=1, n_step=3, profile_dir=None,
          flat_optimizer=False, save=None, seed_conv="unrolled", conv_impl=None):
    """One configuration's row. `save(row)`, if given, is called with the timed row before its
    FLOP count (`update_flops` traces and lowers the update once more, up to twice on a GPU), so
    that a time box ending there keeps the timings."""
    cfg, _ = resolve(TrainConfig(
        scene=scene, algo=algo, noise="normal", num_envs=num_envs, image_height=height,
        image_width=width, iterations_per_chunk=iterations,
        updates_per_iteration=max(1, int(round(num_envs * utd))), warmup_steps=0,
        encoder_dtype=encoder_dtype, total_steps=iterations * num_envs * chunks,
        batch_size=batch_size, n_step=n_step, out="/tmp/bench_train",
        flat_optimizer=flat_optimizer, seed_conv=seed_conv, conv_impl=conv_impl,
        seeds=",".join(str(i) for i in range(seeds)) if seeds > 1 else None),
        jax.default_backend())
    trainer = Trainer(cfg)
    t0 = time.perf_counter()
    if devices or seeds > 1:  # sharded over a mesh (eirm_jax.trainer.build); seeds vmapped
        from eirm_jax.trainer import build

        init, chunk_fn, keys, _ = build(trainer, tuple(range(seeds)), devices)
        state = jax.block_until_ready(init(keys))
    else:
        chunk_fn = jax.jit(trainer.chunk, donate_argnums=0)
        state = jax.block_until_ready(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    chunk = chunk_fn.lower(state).compile()
    t_compile = time.perf_counter() - t0
    state, _ = chunk(state)  # warm-up
    jax.block_until_ready(state)
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, m = chunk(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    loss = float(np.asarray(m["loss/critic"]).mean())
    row = dict(algo=algo, num_envs=num_envs, height=height, width=width, seeds=seeds,
               batch_size=cfg.batch_size, n_step=cfg.n_step,
               updates_per_iteration=cfg.updates_per_iteration, iterations=iterations,
               chunk_seconds=t, env_steps_per_s=iterations * num_envs / t,
               updates_per_s=iterations * cfg.updates_per_iteration / t,
               gradient_samples_per_s=iterations * cfg.updates_per_iteration * cfg.batch_size
               * seeds / t,
               compile_chunk_s=t_compile, init_s=t_init, critic_loss_finite=bool(np.isfinite(loss)),
               devices=devices or 1, encoder_dtype=encoder_dtype, flat_optimizer=flat_optimizer,
               seed_conv=seed_conv if seeds > 1 else "none", conv_impl=cfg.conv_impl,
               device=jax.devices()[0].device_kind)
    # what the learner's rate means in arithmetic: FLOPs per update x updates/s, all seeds
    if save is not None:
        save(dict(row, update_gflop=None, gflop_per_gradient_sample=None,
                  learner_tflop_per_s=None))
    flops = update_flops(trainer)
    known = flops is not None
    row["update_gflop"] = flops / 1e9 if known else None
    row["gflop_per_gradient_sample"] = flops / 1e9 / cfg.batch_size if known else None
    row["learner_tflop_per_s"] = flops * row["updates_per_s"] * seeds / 1e12 if known else None
    # acting latency at batch 1: encoder, policy, monitor, shield (as deployed)
    one = (lambda x: x[0, :1]) if seeds > 1 else (lambda x: x[:1])  # noqa: E731
    first = (lambda x: x[0]) if seeds > 1 else (lambda x: x)  # noqa: E731
    obs = jax.tree.map(one, state.env.obs)
    nm = jax.tree.map(one, state.env.info["noise_model"])
    params = jax.tree.map(first, state.params)
    mp = jax.tree.map(first, state.model.params) if state.model is not None else None
    act = jax.jit(trainer.test_action)
    jax.block_until_ready(act(params, mp, obs, nm, jax.random.PRNGKey(0)))
    lat = []
    for i in range(200):
        t0 = time.perf_counter()
        jax.block_until_ready(act(params, mp, obs, nm, jax.random.PRNGKey(i)))
        lat.append(time.perf_counter() - t0)
    row["act_latency_ms"] = 1e3 * statistics.median(lat)
    row["ct_per_episode_s"] = 200 * statistics.median(lat)
    if profile_dir:
        from experiments.profiling import profile

        tag = f"{algo}_{num_envs}envs_b{cfg.batch_size}_s{seeds}"
        row["profile"], (state, _) = profile(chunk, (state,), os.path.join(profile_dir, tag),
                                             hlo_dir=os.path.join(profile_dir, "hlo"),
                                             module="jit_chunk")
    return row


def sharding_overhead(algo, num_envs, iterations, chunks, height, width, scene):
    """Issue 5: the same chunk jitted plainly and through eirm_jax.trainer.build(devices=1), timed
    alternately in one process; ratio > 1 means the sharded path is slower."""
    from eirm_jax.trainer import build

    cfg, _ = resolve(TrainConfig(
        scene=scene, algo=algo, noise="high", num_envs=num_envs, image_height=height,
        image_width=width, iterations_per_chunk=iterations, warmup_steps=0,
        total_steps=iterations * num_envs, out="/tmp/bench_train"), jax.default_backend())
    trainer = Trainer(cfg)
    plain_init = jax.jit(trainer.init)
    plain_chunk = jax.jit(trainer.chunk, donate_argnums=0)
    init, chunk, keys, _ = build(trainer, (0,), 1)
    states = {"plain": plain_init(jax.random.PRNGKey(0)), "sharded": init(keys)}
    fns = {"plain": plain_chunk, "sharded": chunk}
    for k in fns:  # compile and warm up
        states[k], _ = fns[k](states[k])
        jax.block_until_ready(states[k])
    times = {"plain": [], "sharded": []}
    for _ in range(chunks):
        for k in fns:
            t0 = time.perf_counter()
            states[k], _ = fns[k](states[k])
            jax.block_until_ready(states[k])
            times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    return dict(algo=algo, num_envs=num_envs, plain_s=med["plain"], sharded_1dev_s=med["sharded"],
                ratio=med["sharded"] / med["plain"], device=jax.devices()[0].device_kind)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algos", default="eirm,sac")
    p.add_argument("--num-envs", default="16,64,256")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--scene", default="office")
    p.add_argument("--utd", default="1", help="updates per env step (comma-separated list)")
    p.add_argument("--encoder-dtype", default="float32",
                   help="encoder compute dtype(s), comma-separated: float32, bfloat16")
    p.add_argument("--batch-size", default="256", help="comma-separated batch sizes")
    p.add_argument("--seeds", default="1", help="comma-separated seed counts (vmapped)")
    p.add_argument("--flat-optimizer", action="store_true",
                   help="each Adam over one flat parameter vector (TrainConfig.flat_optimizer)")
    p.add_argument("--seed-conv", default="unrolled", type=names_type("--seed-conv", SEED_CONVS),
                   help="how several vmapped seeds run their encoders' convolutions "
                        "(TrainConfig.seed_conv), comma-separated: unrolled, patches; rows of "
                        "one seed run plain convolutions and are timed once")
    p.add_argument("--conv-impl", default=None, choices=CONV_IMPLS,
                   help="how the encoder computes its convolutions (TrainConfig.conv_impl); "
                        "default the backend's preset")
    p.add_argument("--json", default=None)
    p.add_argument("--devices", type=int, default=None,
                   help="shard over this many devices (multi-GPU scaling); default: unsharded")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace one chunk per configuration under DIR and report its top "
                        "device ops (XLA profiler)")
    p.add_argument("--sharding-check", action="store_true",
                   help="only compare --devices 1 against the unsharded path (first algo/envs)")
    args = p.parse_args(argv)
    if args.profile:  # before the first computation of this process
        from experiments.profiling import dump_hlo

        dump_hlo(os.path.join(args.profile, "hlo"))
    if args.sharding_check:
        row = sharding_overhead(args.algos.split(",")[0], int(args.num_envs.split(",")[0]),
                                args.iterations, args.chunks, args.height, args.width, args.scene)
        print(json.dumps(row))
        if args.json:
            with open(args.json, "w") as f:
                json.dump(row, f, indent=1)
        return
    seed_convs = args.seed_conv
    rows = []

    def save(row):  # the finished rows and this one, rewritten whole
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows + [row], f, indent=1)

    for algo in args.algos.split(","):
        for n in [int(x) for x in args.num_envs.split(",")]:
            for dtype in args.encoder_dtype.split(","):
                for utd in [float(u) for u in args.utd.split(",")]:
                    for batch in [int(b) for b in args.batch_size.split(",")]:
                        for seeds in [int(k) for k in args.seeds.split(",")]:
                            for conv in (seed_convs if seeds > 1 else seed_convs[:1]):
                                row = bench(algo, n, args.iterations, args.chunks,
                                            args.height, args.width, args.scene, utd,
                                            args.devices, dtype, batch, seeds,
                                            profile_dir=args.profile,
                                            flat_optimizer=args.flat_optimizer, save=save,
                                            seed_conv=conv, conv_impl=args.conv_impl)
                                save(row)
                                rows.append(row)
                                print(json.dumps(row), flush=True)
    print("\n| algo | envs | HxW | encoder | flat opt | seeds | seed conv | batch | updates/iter "
          "| env steps/s | updates/s | gradient samples/s | learner TFLOP/s | compile (s) "
          "| act latency |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        tflops = "-" if r["learner_tflop_per_s"] is None else f"{r['learner_tflop_per_s']:.1f}"
        print(f"| {r['algo']} | {r['num_envs']} | {r['height']}x{r['width']} | "
              f"{r['encoder_dtype']} | {'yes' if r['flat_optimizer'] else 'no'} | "
              f"{r['seeds']} | {r.get('seed_conv', '-')} | {r['batch_size']} | "
              f"{r['updates_per_iteration']} | "
              f"{r['env_steps_per_s']:,.0f} | {r['updates_per_s']:,.0f} | "
              f"{r['gradient_samples_per_s']:,.0f} | {tflops} | "
              f"{r['compile_chunk_s']:.0f} | {r['act_latency_ms']:.2f} ms |")
    print(f"device: {rows[0]['device']}")
    from experiments.profiling import print_profile

    for r in rows:
        if "profile" in r:
            print_profile(r["profile"], f"{r['algo']} {r['num_envs']} envs, batch "
                          f"{r['batch_size']}, {r['seeds']} seed(s), one chunk (wall "
                          f"{1e3 * r['chunk_seconds']:.1f} ms)")


if __name__ == "__main__":
    main()
