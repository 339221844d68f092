"""The learner's image input alone: sampled images/s of drawing a batch from the real replay
(`RealBuffer.sample`, 3-step returns), DrQ's random shift of both stacked observations and the
encoder's cast to (B, H, W, 9) bfloat16, for several ways of writing the same function.

    python experiments/bench_augment.py --batch 32,1024 --json $OUT/bench_augment.json  # GPU
    python experiments/bench_augment.py --batch 8 --height 32 --width 40 --rows 16  # CPU smoke

Session 32's profile of an update on an H200 (BENCHMARKS.md) had this fusion at the top: 27 % of
the device time at batch 1,024, 17 % at batch 32, about 50 G pixels/s where the card moves
hundreds of G bytes/s. The variants (`VARIANTS`):

- `library`: the code as it is (`RealBuffer._stack`, `networks.random_shift`);
- `fused_indices`: `_stack` as before session 32, whose frame indices (from the episode-step
  and n-step gathers) XLA may fuse into the per-pixel gather and recompute for every pixel;
- `materialised`: the library's, with the gathered uint8 frames materialised before the shift;
- `take`, `fused_indices_take`: the shift as two clamped index gathers (`shift_take`) instead of
  an edge pad and a crop, after the library's `_stack` and the one before session 32.

Then the encoder alone (`bench_encoder`): forward and gradients in bfloat16 with its first
convolution's 9 input channels padded to 16 in the library's way, and not.

Every variant is checked equal to the first one named (`library` by default) on the same draw
before it is timed. Each row is the
median of `--repeats` timed calls after a warm-up call. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from eirm_jax import replay  # noqa: E402
from eirm_jax.networks import frames_as_channels, random_shift  # noqa: E402
from experiments.profiling import timed  # noqa: E402


def stack_fused_indices(self, row, env, episode_step):
    """`RealBuffer._stack` before session 32 (its indices not materialised)."""
    return self.frames[self._frame_rows(row, episode_step), env[:, None]]


def stack_materialised(self, row, env, episode_step):
    """The library's `_stack`, its gathered frames materialised (uint8) before the shift."""
    return jax.lax.optimization_barrier(LIBRARY_STACK(self, row, env, episode_step))


def shift_take(rng, images, pad: int):
    """`networks.random_shift` as two index gathers (rows, then columns) with clamped indices,
    where the library pads by edge values and crops: out[i, j] = img[clip(i + oy - pad),
    clip(j + ox - pad)], the same offsets from the same key."""
    b, f, h, w, c = images.shape
    offset = jax.lax.optimization_barrier(jax.random.randint(rng, (b, 2), 0, 2 * pad + 1))
    rows = jnp.clip(jnp.arange(h)[None] + offset[:, :1] - pad, 0, h - 1)  # (B, H)
    cols = jnp.clip(jnp.arange(w)[None] + offset[:, 1:] - pad, 0, w - 1)  # (B, W)
    images = jnp.take_along_axis(images, rows[:, None, :, None, None], axis=2)
    return jnp.take_along_axis(images, cols[:, None, None, :, None], axis=3)


LIBRARY_STACK = replay.RealBuffer._stack
# name: (RealBuffer._stack, random_shift)
VARIANTS = {"library": (LIBRARY_STACK, random_shift),
            "fused_indices": (stack_fused_indices, random_shift),
            "materialised": (stack_materialised, random_shift),
            "take": (LIBRARY_STACK, shift_take),
            "fused_indices_take": (stack_fused_indices, shift_take)}


def make_buffer(rows: int, envs: int, height: int, width: int, seed: int = 0):
    """A full ring of random frames, episodes of random lengths (episode_step, valid, terminal
    consistent with them) and random rewards."""
    rng = np.random.default_rng(seed)
    buf = replay.RealBuffer.create(rows, envs, height, width, state_size=8, action_size=2)
    length = rng.integers(5, 40, size=envs)
    start = rng.integers(0, 40, size=envs)
    ep = (np.arange(rows)[:, None] + start[None]) % length[None]  # (T, E)
    terminal = (ep == length[None] - 1).astype(np.float32)
    frames = jax.random.randint(jax.random.PRNGKey(seed), (rows, envs, height, width, 3), 0, 256,
                                jnp.int32).astype(jnp.uint8)
    return buf.replace(frames=frames, episode_step=jnp.asarray(ep, jnp.int32),
                       terminal=jnp.asarray(terminal), valid=jnp.ones((rows, envs)),
                       reward=jnp.asarray(rng.normal(size=(rows, envs)), jnp.float32),
                       cursor=jnp.int32(0), count=jnp.int32(rows))


def pipeline(variant: str, batch: int, pad: int):
    stack, shift = VARIANTS[variant]

    def encoder_input(images):  # the encoder's input, at the GPU preset's dtype
        return frames_as_channels(images, jnp.bfloat16)

    def run(buf, rng):
        k_batch, k_aug, k_aug_next = jax.random.split(rng, 3)
        original = replay.RealBuffer._stack
        replay.RealBuffer._stack = stack  # traced under this variant only
        try:
            tr = buf.sample(k_batch, batch, 1, n_step=3, gamma=0.99, cost_gamma=0.99)
        finally:
            replay.RealBuffer._stack = original
        return (encoder_input(shift(k_aug, tr.image, pad)),
                encoder_input(shift(k_aug_next, tr.next_image, pad)), tr.reward)

    return jax.jit(run)


def bench(variants, batch: int, rows: int, envs: int, height: int, width: int, pad: int,
          repeats: int) -> list[dict]:
    buf = make_buffer(rows, envs, height, width)
    rng = jax.random.PRNGKey(1)
    out, reference = [], None
    for v in variants:
        fn = pipeline(v, batch, pad)
        result = jax.block_until_ready(fn(buf, rng))
        if reference is None:
            reference = result
        equal = all(bool(jnp.array_equal(a, b)) for a, b in zip(result, reference))
        if not equal:
            raise AssertionError(f"variant {v!r} differs from {variants[0]!r}")
        t, _ = timed(fn, buf, rng, repeats=repeats)
        pixels = 2 * batch * 3 * height * width  # two stacked observations of 3 frames
        out.append(dict(variant=v, batch=batch, rows=rows, envs=envs, height=height, width=width,
                        pad=pad, seconds=t, ms=1e3 * t, samples_per_s=batch / t,
                        gpixels_per_s=pixels / t / 1e9, equal_to_first=equal,
                        device=str(jax.devices()[0].device_kind),
                        backend=jax.default_backend()))
        print(json.dumps(out[-1]), flush=True)
    return out


def bench_encoder(batch: int, height: int, width: int, repeats: int) -> list[dict]:
    """The paper's encoder in bfloat16, forward and parameter gradients, with its first
    convolution's 9 input channels padded to 16 (`networks.ChannelPaddedConv`, the library's)
    and not (nn.Conv; cuDNN pads them itself)."""
    from eirm_jax import networks

    images = jax.random.randint(jax.random.PRNGKey(0), (batch, 3, height, width, 3), 0, 256,
                                jnp.int32).astype(jnp.uint8)
    enc = networks.Encoder((32, 64, 128), 256, dtype=jnp.bfloat16, kernel_size=5)
    params = enc.init(jax.random.PRNGKey(1), images[:1])
    out, ref = [], None
    default = networks.HALF_PRECISION_CHANNEL_MULTIPLE
    for multiple in (default, 1):
        networks.HALF_PRECISION_CHANNEL_MULTIPLE = multiple
        try:
            fn = jax.jit(jax.value_and_grad(lambda p, x: jnp.sum(enc.apply(p, x) ** 2)))
            result = jax.block_until_ready(fn(params, images))
        finally:
            networks.HALF_PRECISION_CHANNEL_MULTIPLE = default
        ref = result[0] if ref is None else ref
        t, _ = timed(fn, params, images, repeats=repeats)
        out.append(dict(variant=f"encoder_channels_to_{multiple}", batch=batch, height=height,
                        width=width, seconds=t, ms=1e3 * t, samples_per_s=batch / t,
                        gpixels_per_s=batch * 3 * height * width / t / 1e9,
                        loss_rel_diff=float(abs(result[0] - ref) / abs(ref)),
                        device=str(jax.devices()[0].device_kind),
                        backend=jax.default_backend()))
        print(json.dumps(out[-1]), flush=True)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", default="32,1024")
    p.add_argument("--rows", type=int, default=256, help="replay rows per env")
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--pad", type=int, default=6, help="the shift's pad (6 at 128 x 160)")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--no-encoder", action="store_true",
                   help="skip the encoder rows (its first conv's channels padded or not)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variant {unknown[0]!r}; allowed: {', '.join(VARIANTS)}")
    rows = []
    for b in (int(x) for x in args.batch.split(",")):
        rows += bench(variants, b, args.rows, args.envs, args.height, args.width, args.pad,
                      args.repeats)
    if not args.no_encoder:
        for b in (int(x) for x in args.batch.split(",")):
            rows += bench_encoder(b, args.height, args.width, args.repeats)
    print("\n| batch | variant | ms | samples/s | G pixels/s |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['batch']} | {r['variant']} | {r['ms']:.3f} | {r['samples_per_s']:,.0f} | "
              f"{r['gpixels_per_s']:.1f} |")
    print(f"device: {rows[0]['device']} ({rows[0]['backend']})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
