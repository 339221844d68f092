"""Environment throughput: env steps/s with and without the camera, compile times, render share.

    python experiments/bench_env.py --scene office --num-envs 1,16 --steps 50
    python experiments/bench_env.py --scene office --num-envs 1,256,1024,4096   # on a GPU
        [--cameras auto,reference,fused]   # the camera methods timed (default: auto)
        [--cameras fused,fused_xla_noise]  # the fused camera's pixel noise in its kernel
                                           # (the env's) against after it, in XLA (before)

Each measurement runs `--steps` auto-reset steps of N environments inside one jitted
`lax.scan` (random actions), after a warm-up call, and reports the median of `--repeats` timed
calls. "render share" is the time of rendering N frames alone (the same camera on the same
states) over the time of a full step. Prints a Markdown table and writes JSON to `--json`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402
from envs.nav_env import mount_position  # noqa: E402
from envs.noise import add_pixel_noise  # noqa: E402
from experiments.profiling import timed  # noqa: E402


def bench(scene: str, n: int, steps: int, render: bool, height: int, width: int, repeats: int,
          noise: str, camera: str = "auto"):
    xla_noise = camera == "fused_xla_noise"
    env = envs.AutoReset(envs.make(scene, render=render, image_height=height,
                                   image_width=width, noise=noise,
                                   camera_method="fused" if xla_noise else camera))
    if xla_noise:  # the env step as before the noise moved into the kernel: float frames out
        cam = env.env.camera  # of the kernel, then add_pixel_noise's XLA ops
        cam.observe = lambda xpos, xmat, pos, yaw, rng, std: add_pixel_noise(
            rng, cam.render(xpos, xmat, pos, yaw), std)
    reset = jax.jit(jax.vmap(env.reset))

    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (n, 2), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward
        s, r = jax.lax.scan(body, state, jax.random.split(key, steps))
        return s, r.sum()

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(keys))
    t_reset_compile = time.perf_counter() - t0
    roll = jax.jit(rollout)
    t0 = time.perf_counter()
    compiled = roll.lower(state, jax.random.PRNGKey(1)).compile()
    t_compile = time.perf_counter() - t0
    t_run, (state, _) = timed(compiled, state, jax.random.PRNGKey(1), repeats=repeats)
    method = (camera if xla_noise else env.env.camera.method) if render else None
    row = dict(scene=scene, num_envs=n, render=render, camera=method,
               culled=method == "culled", height=height, width=width,
               steps=steps, seconds=t_run, steps_per_s=n * steps / t_run,
               compile_rollout_s=t_compile, compile_reset_s=t_reset_compile,
               device=str(jax.devices()[0].device_kind), backend=jax.default_backend())
    if render:
        cam = env.env.camera
        off = env.env.camera_offset

        def frames(data, turn):
            def one(d):
                x, y, yaw = d.qpos[0], d.qpos[1], d.qpos[2] + turn  # new view every iteration
                pos = mount_position(x, y, yaw, off)
                return cam.render(d.geom_xpos, d.geom_xmat, pos, yaw)
            return jax.vmap(one)(data).sum()

        def render_steps(data):
            return jax.lax.fori_loop(0, steps, lambda i, acc: acc + frames(data, 0.01 * i), 0.0)

        t_render, _ = timed(jax.jit(render_steps), state.data, repeats=repeats)
        row["render_share"] = t_render / t_run
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default="office")
    p.add_argument("--num-envs", default="1,16")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--noise", default="high")
    p.add_argument("--no-render-only", action="store_true", help="skip the rendering runs")
    p.add_argument("--cameras", default="auto",
                   help="comma-separated camera methods to time with rendering on: auto or any "
                        "of envs.camera.CAMERA_METHODS (reference, culled, fused), or "
                        "fused_xla_noise (the fused camera with the pixel noise after its "
                        "kernel, in XLA)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    for n in [int(x) for x in args.num_envs.split(",")]:
        cases = [] if args.no_render_only else [(True, c) for c in args.cameras.split(",")]
        for render, camera in cases + [(False, "auto")]:
            row = bench(args.scene, n, args.steps, render, args.height, args.width,
                        args.repeats, args.noise, camera)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if args.json:  # after every row: a later one may not finish in its time box
                with open(args.json, "w") as f:
                    json.dump(rows, f, indent=1)
    print("\n| scene | envs | camera | env steps/s | compile rollout (s) | render share |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        method = r.get("camera") or ("culled" if r.get("culled") else "reference")
        cam = f"{r['height']}x{r['width']} {method}" if r["render"] else "off"
        share = f"{r['render_share']:.0%}" if "render_share" in r else "-"
        print(f"| {r['scene']} | {r['num_envs']} | {cam} | {r['steps_per_s']:,.0f} | "
              f"{r['compile_rollout_s']:.1f} | {share} |")
    print(f"device: {rows[0]['device']} ({rows[0]['backend']})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
