"""The deployed step (issue 12): the act function at batch 1, compiled ahead of time.

    python experiments/bench_act.py [--algos eirm,sac] [--height 128 --width 160]
        [--encoder-dtype float32,bfloat16] [--calls 500] [--json out.json] [--profile DIR]

One observation (the three stacked frames and the noisy state) goes through the encoder, the
actor and, for the eirm family, the world-model ensemble's monitor over the shield's K
candidates and the shield's choice: `Trainer.act` with `deterministic=True`, as the test command
and a robot run it. The networks are the paper's (Table II: the GPU preset's sizes), freshly
initialised: latency does not depend on the weights. `jax.jit(...).lower(...).compile()` first,
then the median of `--calls` timed calls, each blocked until its action is ready. The paper's
figure is 2.85 ms per step on its robot computer.

Each configuration is timed three ways, each a call of a program compiled ahead of time:
"pytree" (`eirm_jax.deploy.DeployedPolicy`, the library's deployed step: the parameters held as
their pytrees, dozens of arrays, on the device; its call's shape check is timed too), "flat"
(the same with `ravel=True`: the agent's and the world model's parameters raveled into one
vector each at construction and unraveled inside the compiled function; a robot passes two
arrays) and "dispatch" (the flat signature with a trivial body: what calling a compiled
function costs on this host, with no device work).

With `--profile DIR` the default ("pytree") step is also traced over 10 calls
(experiments.profiling): the device busy time and kernel launches per call and its top kernels,
each named back to the source lines it was fused from, so that a step above its target shows
where its time goes.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time

import jax

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from eirm_jax.config import CONV_IMPLS, GPU_PRESET, TrainConfig, resolve  # noqa: E402
from eirm_jax.deploy import DeployedPolicy  # noqa: E402
from eirm_jax.errors import names_type  # noqa: E402
from eirm_jax.trainer import Trainer  # noqa: E402


PROFILED_CALLS = 10


def bench(algo: str, height: int, width: int, encoder_dtype: str, calls: int,
          scene: str = "office", profile_dir: str | None = None,
          conv_impl: str | None = None) -> list[dict]:
    net = {k: GPU_PRESET[k] for k in ("channels", "latent_size", "hidden_sizes", "model_hidden",
                                      "kernel_size")}
    cfg, _ = resolve(TrainConfig(scene=scene, algo=algo, num_envs=1, image_height=height,
                                 image_width=width, encoder_dtype=encoder_dtype,
                                 conv_impl=conv_impl or GPU_PRESET["conv_impl"],
                                 buffer_size=64, batch_size=8, out="/tmp/bench_act", **net),
                     jax.default_backend())
    trainer = Trainer(cfg)
    k_env, k_net, k_model = jax.random.split(jax.random.PRNGKey(0), 3)
    state = jax.jit(trainer.reset_envs)(jax.random.split(k_env, 1))
    obs, noise_model = state.obs, state.info["noise_model"]
    params = trainer.nets.init(k_net, obs["image"], obs["state"], cfg.init_alpha)
    model = (trainer.model.init_train_state(k_model).params if trainer.model is not None
             else None)

    def dispatch_only(fp, fm, o, n, k):
        return fp[:2] + fm[:1].sum() + k[:1].astype(fp.dtype)  # sac: no model, fm empty

    keys = [jax.random.PRNGKey(i) for i in range(calls)]
    base = dict(algo=algo, height=height, width=width, encoder_dtype=encoder_dtype,
                conv_impl=cfg.conv_impl,
                shield=bool(cfg.shield), shield_candidates=cfg.shield_candidates if cfg.shield
                else 0, calls=calls, device=str(jax.devices()[0].device_kind),
                backend=jax.default_backend(),
                param_arrays=len(jax.tree.leaves((params, model))))
    rows = []
    policies, compile_times = {}, {}
    for name, ravel in (("pytree", False), ("flat", True)):  # the library's deployed step
        t0 = time.perf_counter()
        policies[name] = DeployedPolicy(trainer, params, model, obs, noise_model, ravel=ravel)
        compile_times[name] = time.perf_counter() - t0
    flat = policies["flat"].arguments
    for name in ("pytree", "flat", "dispatch"):
        t0 = time.perf_counter()
        if name in policies:  # its call, its shape check included
            call = functools.partial(policies[name], obs, noise_model)
        else:
            compiled = jax.jit(dispatch_only).lower(*flat, obs, noise_model, keys[0]).compile()
            call = functools.partial(compiled, *flat, obs, noise_model)
        compile_s = compile_times.get(name, time.perf_counter() - t0)
        jax.block_until_ready(call(keys[0]))
        lat = []
        for k in keys:
            t0 = time.perf_counter()
            jax.block_until_ready(call(k))
            lat.append(time.perf_counter() - t0)
        rows.append(dict(base, variant=name, act_ms_median=1e3 * statistics.median(lat),
                         act_ms_p90=1e3 * sorted(lat)[int(0.9 * len(lat))],
                         compile_s=compile_s))
        if profile_dir and name == "pytree":  # the default deployed step
            from experiments.profiling import profile

            def repeated(k):
                return [call(k) for _ in range(PROFILED_CALLS)]

            tag = f"{algo}_{encoder_dtype}_{height}x{width}"
            summary, _ = profile(repeated, (keys[0],), os.path.join(profile_dir, tag),
                                 hlo_dir=os.path.join(profile_dir, "hlo"), module="jit_step")
            summary.update(calls=PROFILED_CALLS,
                           busy_ms_per_call=summary["busy_ms"] / PROFILED_CALLS,
                           launches_per_call=summary["launches"] / PROFILED_CALLS)
            rows[-1]["profile"] = summary
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algos", default="eirm,sac")
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--encoder-dtype", default="float32,bfloat16")
    p.add_argument("--conv-impl", default=None, type=names_type("--conv-impl", CONV_IMPLS),
                   help="the encoder's convolutions (TrainConfig.conv_impl), comma-separated: "
                        "conv, patches; default the GPU preset's (conv), as a GPU-trained "
                        "agent deploys")
    p.add_argument("--calls", type=int, default=500)
    p.add_argument("--json", default=None)
    p.add_argument("--profile", default=None, metavar="DIR",
                   help=f"also trace {PROFILED_CALLS} calls of the default step under DIR and "
                        "report its top device kernels (XLA profiler)")
    args = p.parse_args(argv)
    if args.profile:  # before the first computation of this process
        from experiments.profiling import dump_hlo

        dump_hlo(os.path.join(args.profile, "hlo"))
    impls = args.conv_impl or [None]
    rows = []
    for algo in args.algos.split(","):
        for dtype in args.encoder_dtype.split(","):
            for conv in impls:
                for row in bench(algo, args.height, args.width, dtype, args.calls,
                                 profile_dir=args.profile, conv_impl=conv):
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                if args.json:
                    with open(args.json, "w") as f:
                        json.dump(rows, f, indent=1)
    print("\n| algo | image | encoder | convs | shield (K) | parameters passed | act median "
          "| act p90 | paper |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['algo']} | {r['height']}x{r['width']} | {r['encoder_dtype']} | "
              f"{r['conv_impl']} | "
              f"{r['shield_candidates'] or 'off'} | {r['variant']} | {r['act_ms_median']:.2f} ms | "
              f"{r['act_ms_p90']:.2f} ms | 2.85 ms |")
    print(f"device: {rows[0]['device']} ({rows[0]['backend']})")
    from experiments.profiling import print_profile

    for r in rows:
        if "profile" in r:
            pr = r["profile"]
            print_profile(pr, f"{r['algo']} {r['encoder_dtype']} act step ({pr['calls']} calls: "
                              f"{pr['busy_ms_per_call']:.3f} ms busy and "
                              f"{pr['launches_per_call']:.0f} launches a call)")


if __name__ == "__main__":
    main()
