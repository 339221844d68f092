"""Seeds as a vmap axis: a program of two vmapped seeds gives each seed the metrics of its own
single-seed program. With several seeds the encoder's convolutions run as --seed-conv says: a
loop of plain convolutions under vmap (eirm_jax.networks.unrolled_under_vmap) or patches times
kernels batched over the seeds (eirm_jax.networks.PatchConv). The whole vmapped iteration is
compared once, with the GPU preset's "unrolled"; each --seed-conv's encoder, its z and its
parameter gradients, is compared with one seed's encoder on its own (an encoder-sized program:
the rest of the iteration does not depend on --seed-conv)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eirm_jax.config import SEED_CONVS, TrainConfig, resolve
from eirm_jax.trainer import build
from eirm_jax.trainer import Trainer

CONFIG = dict(scene="office", algo="eirm", noise="normal", inject="off", image_height=8,
              image_width=10, num_envs=4, iterations_per_chunk=6, updates_per_iteration=2,
              warmup_steps=8, buffer_size=200, batch_size=16, model_batch_size=8,
              rollout_batch=8, latent_size=8, hidden_sizes=(16,), model_hidden=(16,),
              channels=(4, 4, 4), total_steps=24, out="unused")


def _metrics(seeds, seed_conv):
    """Each seed's metrics of one chunk of the program of all `seeds`, vmapped, the encoders'
    convolutions run as `seed_conv` says."""
    cfg, _ = resolve(TrainConfig(seeds=",".join(map(str, seeds)), seed_conv=seed_conv,
                                 **CONFIG), "cpu")
    trainer = Trainer(cfg)
    assert trainer.nets.seed_conv == seed_conv
    init, chunk, keys, _ = build(trainer, seeds, 1)
    _, metrics = chunk(init(keys))
    return {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}


@functools.lru_cache(maxsize=None)
def _single_seed_metrics(seeds):
    """Each seed's metrics of one chunk of the single-seed program (the seed is its key)."""
    cfg, _ = resolve(TrainConfig(**CONFIG), "cpu")
    trainer = Trainer(cfg)
    assert trainer.nets.seed_conv == "none"
    init, chunk, _, _ = build(trainer, (0,), 1)  # one compilation serves every seed
    out = []
    for seed in seeds:
        _, metrics = chunk(init(jax.random.PRNGKey(seed)))
        out.append({k: np.asarray(v) for k, v in jax.device_get(metrics).items()})
    assert trainer.traces["chunk"] == 1
    return out


def test_vmapped_seeds_match_single_seed_programs():
    seed_conv = "unrolled"
    both = _metrics((0, 1), seed_conv)
    for seed, single in enumerate(_single_seed_metrics((0, 1))):
        for key, ref in single.items():
            got = both[key][seed]
            scale = np.abs(ref) + 1e-3
            worst = float(np.max(np.abs(got - ref) / scale))
            assert worst < 1e-3, (seed_conv, seed, key, worst)
    # the two seeds differ: the test compares distinct programs' results
    assert not np.allclose(both["loss/critic"][0], both["loss/critic"][1])


def test_each_seed_conv_encodes_as_one_seeds_encoder():
    """`Networks.encode` under a vmap over two parameter sets, for every --seed-conv: z and the
    encoder's parameter gradients of each seed are those of the single-seed encoder ("none")."""
    from eirm_jax.networks import make_networks

    def nets(seed_conv):
        return make_networks((4, 4, 4), 8, (16,), seed_conv=seed_conv)

    images = jax.random.randint(jax.random.PRNGKey(0), (2, 4, 3, 8, 10, 3), 0, 256
                                ).astype(np.uint8)  # (seed, batch, stack, H, W, RGB)
    params = jax.vmap(nets("none").encoder.init, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(1), 2), images[0])

    def encoded(n, p, x):
        return n.encode(p, x), jax.grad(lambda p: (n.encode(p, x) ** 2).sum())(p)

    single = jax.jit(functools.partial(encoded, nets("none")))  # one program for both seeds
    ref = [single(jax.tree.map(lambda v: v[i], params), images[i]) for i in range(2)]
    assert not np.allclose(ref[0][0], ref[1][0])  # two distinct parameter sets
    for seed_conv in SEED_CONVS:
        got = jax.jit(jax.vmap(functools.partial(encoded, nets(seed_conv))))(params, images)
        for i in range(2):
            for r, g in zip(jax.tree.leaves(ref[i]), jax.tree.leaves(got)):
                np.testing.assert_allclose(g[i], r, rtol=2e-4, atol=2e-5, err_msg=seed_conv)


@pytest.mark.parametrize("kernel_size", (3, 5))
def test_patch_conv_encoder_is_the_conv_encoder(kernel_size):
    """PatchConv (patches times kernel) against nn.Conv: the same parameters, z and parameter
    gradients, vmapped over two parameter sets as seeds are, at an odd image size."""
    from eirm_jax.networks import Encoder

    images = jax.random.randint(jax.random.PRNGKey(0), (2, 3, 3, 11, 14, 3), 0, 256
                                ).astype(np.uint8)
    conv = Encoder((4, 6, 5), 7, kernel_size=kernel_size)
    patches = conv.clone(conv_impl="patches")
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    params = jax.vmap(conv.init, in_axes=(0, None))(keys, images[0])
    same_init = jax.vmap(patches.init, in_axes=(0, None))(keys, images[0])
    assert jax.tree.all(jax.tree.map(np.array_equal, params, same_init))

    def loss(enc, p, x):
        return (enc.apply(p, x) ** 2).sum()

    for fn in (lambda e, p, x: e.apply(p, x), jax.grad(loss, argnums=1)):
        ref = jax.vmap(functools.partial(fn, conv))(params, images)
        got = jax.vmap(functools.partial(fn, patches))(params, images)
        for r, g in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
            np.testing.assert_allclose(g, r, rtol=2e-4, atol=2e-5)
    z = jax.vmap(conv.apply)(params, images)
    assert not np.allclose(z[0], z[1])  # two distinct parameter sets


def test_channel_padded_first_conv_is_the_conv_encoder(monkeypatch):
    """In bfloat16 the encoder's first convolution pads its 9 input channels to 16
    (`ChannelPaddedConv`): against nn.Conv (the padding turned off) the same parameters, z and
    parameter gradients, vmapped over two parameter sets and under the unrolled seed conv."""
    from eirm_jax import networks

    images = jax.random.randint(jax.random.PRNGKey(0), (2, 3, 3, 11, 14, 3), 0, 256
                                ).astype(np.uint8)
    enc = networks.Encoder((8, 6, 5), 7, dtype=jnp.bfloat16, kernel_size=5)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)

    def loss(p, x):
        return (enc.apply(p, x).astype(jnp.float32) ** 2).sum()

    def run(multiple):
        monkeypatch.setattr(networks, "HALF_PRECISION_CHANNEL_MULTIPLE", multiple)
        params = jax.vmap(enc.init, in_axes=(0, None))(keys, images[0])
        hlo = jax.jit(enc.apply).lower(jax.tree.map(lambda v: v[0], params), images[0]).as_text()
        return params, jax.vmap(enc.apply)(params, images), jax.vmap(jax.grad(loss))(params,
                                                                                   images), hlo

    plain, padded = run(1), run(8)
    assert jax.tree.all(jax.tree.map(np.array_equal, plain[0], padded[0]))  # same init
    assert "tensor<5x5x16x8xbf16>" in padded[3]  # the first kernel padded to 16 channels
    assert "tensor<5x5x16x8xbf16>" not in plain[3]
    for r, g in zip(jax.tree.leaves(plain[1:3]), jax.tree.leaves(padded[1:3])):
        np.testing.assert_allclose(np.asarray(g, np.float32), np.asarray(r, np.float32),
                                   rtol=2e-2, atol=2e-2)
    assert not np.allclose(np.asarray(padded[1][0], np.float32),
                           np.asarray(padded[1][1], np.float32))
    # the GPU preset's three seeds: one padded encoder per seed (seed_conv="unrolled")
    unrolled = networks.make_networks((8, 6, 5), 7, (16,), encoder_dtype="bfloat16",
                                      seed_conv="unrolled")
    got = jax.jit(jax.vmap(unrolled.encode))(padded[0], images)
    for i in range(2):
        np.testing.assert_allclose(np.asarray(got[i], np.float32),
                                   np.asarray(padded[1][i], np.float32), rtol=2e-2, atol=2e-2)


def test_bad_conv_impl_is_refused():
    from eirm_jax.networks import Encoder

    image = np.zeros((1, 3, 8, 10, 3), np.uint8)
    with pytest.raises(ValueError, match="conv_impl='im2col'.*allowed: conv, patches"):
        Encoder((4,), 3, conv_impl="im2col").init(jax.random.PRNGKey(0), image)
