"""Pixel noise alone: frames/s of adding Gaussian noise to float frames and quantising them to
uint8, by the env's counter-based generator (`envs.noise.add_pixel_noise`) against the threefry
Box-Muller sampler it replaced (`envs.noise.standard_normal_pairs`, the env's until session 16).

    python experiments/bench_noise.py --num-envs 16,256 --sizes 64x80,128x160
    python experiments/bench_noise.py --num-envs 1024,4096 --json $OUT/bench_noise.json  # GPU

Each row is the median of `--repeats` timed calls of one jitted function over N frames (each
env's own key, vmapped, as in the env step), after a warm-up call. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from envs import noise  # noqa: E402
from experiments.profiling import timed  # noqa: E402

STD = 3.0  # EnvConfig.pixel_noise_std's default


def threefry_noise(rng, frame):
    """The pixel noise as before session 16: threefry bits, Box-Muller, round half to even."""
    z = noise.standard_normal_pairs(rng, frame.shape)
    return jnp.clip(jnp.round(frame + STD * z), 0, 255).astype(jnp.uint8)


GENERATORS = {"hash": lambda rng, frame: noise.add_pixel_noise(rng, frame, STD),
              "threefry": threefry_noise}


def bench(generator: str, n: int, height: int, width: int, repeats: int) -> dict:
    fn = jax.jit(jax.vmap(GENERATORS[generator]))
    frames = jax.random.uniform(jax.random.PRNGKey(0), (n, height, width, 3), maxval=255.0)
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    t, _ = timed(fn, keys, frames, repeats=repeats)
    return dict(generator=generator, num_envs=n, height=height, width=width, seconds=t,
                frames_per_s=n / t, us_per_frame=1e6 * t / n,
                device=str(jax.devices()[0].device_kind), backend=jax.default_backend())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num-envs", default="16,256")
    p.add_argument("--sizes", default="64x80,128x160")
    p.add_argument("--generators", default="hash,threefry")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    gens = args.generators.split(",")
    unknown = [g for g in gens if g not in GENERATORS]
    if unknown:
        p.error(f"unknown generator {unknown[0]!r}; allowed: {', '.join(GENERATORS)}")
    rows = []
    for size in args.sizes.split(","):
        h, w = (int(x) for x in size.split("x"))
        for n in (int(x) for x in args.num_envs.split(",")):
            for g in gens:
                rows.append(bench(g, n, h, w, args.repeats))
                print(json.dumps(rows[-1]), flush=True)
                if args.json:
                    with open(args.json, "w") as f:
                        json.dump(rows, f, indent=1)
    print("\n| size | envs | generator | frames/s | us a frame | vs threefry |")
    print("|---|---|---|---|---|---|")
    base = {(r["height"], r["width"], r["num_envs"]): r["seconds"] for r in rows
            if r["generator"] == "threefry"}
    for r in rows:
        b = base.get((r["height"], r["width"], r["num_envs"]))
        ratio = f"{b / r['seconds']:.2f}x" if b else "-"
        print(f"| {r['height']}x{r['width']} | {r['num_envs']} | {r['generator']} | "
              f"{r['frames_per_s']:,.0f} | {r['us_per_frame']:.1f} | {ratio} |")
    print(f"device: {rows[0]['device']} ({rows[0]['backend']})")


if __name__ == "__main__":
    main()
